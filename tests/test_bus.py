"""Co-simulation over Zenoh: real twin and controller processes on loopback, real MCAP files."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from busutil import (
    StateWatcher, cli, client_session, finish, start_controller, start_twin, stop_all, summary_of, wait_listening,
    wait_on_disk, ENV,
)  # fmt: skip
from twin.recording import read_recording
from nanowire_core.scenario import load_scenario


def write_scenario(tmp_path: Path, base: str, **changes) -> Path:
    """A scenario file derived from a bundled one."""
    sc = load_scenario(base).with_changes(**changes)
    path = tmp_path / f"{sc.name}.toml"
    path.write_text(sc.to_toml())
    return path


def test_run_across_processes_records_one_state_per_step(tmp_path):
    rec = tmp_path / "run.mcap"
    proc = subprocess.run(cli("run", "one-wire", "--controller", "independent", "--record", str(rec), "--json"),
                          capture_output=True, text=True, timeout=120, env=ENV)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    summary = summary_of(proc.stdout)
    assert summary["success"] is True and summary["max_final_error_um"] <= 5.0
    assert summary["recording"] == str(rec), "over the bus the summary names its recording"
    r = read_recording(rec)
    assert r.complete
    steps = [s["step"] for s in r.states()]
    assert steps == list(range(summary["steps"] + 1)), "exactly one state per step"
    cmds = r.commands()
    assert [c["step"] for c in cmds] == list(range(summary["steps"])), "one accepted command per applied step"
    assert {c["controller"] for c in cmds} == {"independent"}
    assert r.summary["success"] is True
    assert any(name.endswith(".fmu") for name in r.attachments)
    assert r.scenario["name"] == "one-wire"


def test_sigkill_of_active_controller_gives_safe_voltages_and_failover(tmp_path):
    rec = tmp_path / "failover.mcap"
    twin, ep = start_twin("one-wire", "--controller", "zero", "--controller", "independent", "--failover",
                          "--max-steps", "200000", "--command-timeout", "2", record=rec)  # fmt: skip
    zero = start_controller("zero", ep)
    standby = start_controller("independent", ep)
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session)
            watcher.wait_step(50)
            zero.send_signal(signal.SIGKILL)
            out, err = finish(twin, timeout_s=90)
            watcher.close()
        assert twin.returncode == 0, err
        summary = summary_of(out)
        assert summary["success"] is True, summary
    finally:
        stop_all(twin, zero, standby)
    r = read_recording(rec)
    kinds = [e["kind"] for e in r.events()]
    assert "controller_lost" in kinds and "failover" in kinds, kinds
    lost = next(e for e in r.events() if e["kind"] == "controller_lost")
    assert lost["detail"]["controller"] == "zero"
    failover = next(e for e in r.events() if e["kind"] == "failover")
    assert failover["detail"]["active"] == "independent"
    cmds = r.commands()
    k = lost["step"]
    by_step = {c["step"]: c for c in cmds}
    assert by_step[k]["controller"] == "safe" and by_step[k]["u_V"] == [0.0] * 6, "safe voltages at once"
    assert all(c["controller"] == "zero" for c in cmds if c["step"] < k)
    assert all(c["controller"] == "independent" for c in cmds if c["step"] > k)
    assert [s["step"] for s in r.states()] == list(range(summary["steps"] + 1))


def test_switch_refused_for_a_controller_that_is_not_alive_and_status_lists_live_ones(tmp_path):
    twin, ep = start_twin("one-wire", "--controller", "zero", "--max-steps", "200000")
    ctrl = start_controller("zero", ep)
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session)
            watcher.wait_step(5)
            watcher.close()
        # --wait 0: refused at once (by default a switch waits for a controller that is starting)
        res = subprocess.run(cli("switch", "mpc", "--connect", ep, "--wait", "0"), capture_output=True, text=True,
                             env=ENV, timeout=120)  # fmt: skip
        assert res.returncode == 1 and "'mpc' is not alive" in res.stderr and "alive: zero" in res.stderr
        res = subprocess.run(cli("status", "--connect", ep, "--json"), capture_output=True, text=True, env=ENV,
                             timeout=120)  # fmt: skip
        status = json.loads(res.stdout)
        assert status["active"] == "zero" and status["alive"] == ["zero"] and status["running"] is True
    finally:
        stop_all(twin, ctrl)


def test_plain_zenoh_client_reads_states_and_drives_the_twin(tmp_path):
    """Only zenoh and json: a program outside this project joins through the documented keys."""
    import zenoh

    rec = tmp_path / "plain.mcap"
    twin, ep = start_twin("one-wire", "--controller", "plain", "--max-steps", "30", record=rec)
    try:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([ep]))
        with zenoh.open(conf) as session:
            scenario = None
            deadline = time.monotonic() + 30
            while scenario is None and time.monotonic() < deadline:
                for reply in session.get("nanowire/twin0/scenario", timeout=2):
                    if reply.ok is not None:
                        scenario = json.loads(reply.ok.payload.to_string())
                        assert str(reply.ok.encoding) == "application/json", "generic tools must see JSON"
            assert scenario["name"] == "one-wire"
            n_el = scenario["device"]["rows"] * scenario["device"]["cols"]
            states = []
            pub = session.declare_publisher("nanowire/twin0/command/plain")

            encodings = set()

            def on_state(sample):
                st = json.loads(sample.payload.to_string())
                encodings.add(str(sample.encoding))
                states.append(st)
                pub.put(json.dumps({"controller": "plain", "step": st["step"], "u_V": [150.0] + [0.0] * (n_el - 1),
                                    "ac_scale": 1.0}))  # fmt: skip

            sub = session.declare_subscriber("nanowire/twin0/state", on_state)
            token = session.liveliness().declare_token("nanowire/twin0/alive/controller/plain")
            out, err = finish(twin, timeout_s=60)
            token.undeclare()
            sub.undeclare()
        assert twin.returncode == 0, err
        assert summary_of(out)["steps"] == 30
        assert [s["step"] for s in states][:31] == list(range(31))
        assert states[-1]["x_m"] != states[0]["x_m"], "150 V on electrode 1 moves the wire"
        assert len(states[0]["field_V_per_m"]) == len(states[0]["x_m"]) == 1
        assert encodings == {"application/json"}
    finally:
        stop_all(twin)
    assert {c["controller"] for c in read_recording(rec).commands()} == {"plain"}


def test_sigkill_of_twin_then_recover_keeps_every_flushed_step(tmp_path):
    rec = tmp_path / "crash.mcap"
    part = rec.with_name(rec.name + ".part")
    twin, ep = start_twin("one-wire", "--controller", "zero", "--max-steps", "10000000", record=rec)
    ctrl = start_controller("zero", ep)
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session)
            watcher.wait_step(100)
            seen = watcher.last_step
            # flushed while the run goes on (at least once a second; 10 s before this fails)
            on_disk = wait_on_disk(part, seen)
            twin.send_signal(signal.SIGKILL)
            twin.wait()
            watcher.close()
    finally:
        stop_all(twin, ctrl)
    assert part.exists() and not rec.exists()
    info = subprocess.run(cli("info", str(part), "--json"), capture_output=True, text=True, env=ENV, timeout=60)
    assert info.returncode == 0, info.stderr
    assert json.loads(info.stdout)["complete"] is False
    res = subprocess.run(cli("recover", str(part)), capture_output=True, text=True, env=ENV, timeout=120)
    assert res.returncode == 0, res.stderr
    r = read_recording(rec)
    assert r.complete
    steps = [s["step"] for s in r.states()]
    assert steps == list(range(len(steps))), "recovered states are consecutive from step 0"
    assert steps[-1] >= on_disk >= seen, f"lost what was on disk: {steps[-1]} < {on_disk}"


def test_resimulate_noise_on_run_reports_zero_deviation(tmp_path):
    scenario = write_scenario(tmp_path, "one-wire", run={"noise": True, "seed": 7}, name="one-wire-noisy")
    rec = tmp_path / "noisy.mcap"
    proc = subprocess.run(cli("run", str(scenario), "--controller", "independent", "--record", str(rec), "--json"),
                          capture_output=True, text=True, timeout=120, env=ENV)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    res = subprocess.run(cli("replay", str(rec), "--resimulate", "--json"), capture_output=True, text=True,
                         env=ENV, timeout=120)  # fmt: skip
    assert res.returncode == 0, res.stderr
    d = json.loads(res.stdout)
    assert d["steps"] == summary_of(proc.stdout)["steps"] > 0
    assert d["identical"] is True and d["max_position_deviation_um"] == 0.0, d
    assert read_recording(rec).scenario["run"]["noise"] is True


@pytest.fixture(scope="module")
def paced_recording(tmp_path_factory) -> Path:
    """40 steps of 20 ms on the clock: a recording whose timing a replay can be held to."""
    tmp = tmp_path_factory.mktemp("paced")
    scenario = write_scenario(tmp, "one-wire", name="one-wire-paced", run={"mode": "realtime", "dt_s": 0.02})
    rec = tmp / "paced.mcap"
    proc = subprocess.run(cli("run", str(scenario), "--controller", "zero", "--max-steps", "40", "--record", str(rec),
                              "--json"), capture_output=True, text=True, timeout=120, env=ENV)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return rec


def _player(rec: Path, *args: str) -> tuple[subprocess.Popen, str]:
    from nanowire_core.bus import free_port, loopback_endpoint

    port = free_port()
    player = subprocess.Popen(cli("replay", str(rec), "--listen", loopback_endpoint(port), "--topics", "state",
                                  "--wait", "3", *args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=ENV)  # fmt: skip
    wait_listening(port, player)
    return player, loopback_endpoint(port)


def test_replay_publishes_recorded_states_with_their_timing(paced_recording):
    player, ep = _player(paced_recording, "--rate", "0.5")
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session)
            out, _ = finish(player, timeout_s=60)
            watcher.close()
    finally:
        stop_all(player)
    assert "replayed 41 messages" in out
    assert [s for s, _ in watcher.seen] == list(range(41))
    recorded = read_recording(paced_recording).messages["nanowire/twin0/state"]
    span_rec = (recorded[-1][0] - recorded[0][0]) / 1e9
    assert span_rec >= 0.7, "the recording itself took 40 ticks of 20 ms"
    span_replay = watcher.seen[-1][1] - watcher.seen[0][1]
    # at rate 0.5 twice the recorded span; rate 1 or 0.25 would be off by a whole span or more
    assert span_replay == pytest.approx(span_rec / 0.5, abs=0.45 * span_rec), (span_replay, span_rec)


def test_replay_from_a_start_time_in_a_loop_until_interrupted(paced_recording):
    recorded = read_recording(paced_recording).messages["nanowire/twin0/state"]
    start_s = (recorded[20][0] - recorded[0][0]) / 1e9  # from State 20 on (ticks may come late on a busy machine)
    skipped = 20
    player, ep = _player(paced_recording, "--rate", "4", "--loop", "--start", repr(start_s - 1e-6))
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session)
            deadline = time.monotonic() + 60
            while sum(1 for s, _ in watcher.seen if s == 40) < 3:  # the end reached three times
                assert time.monotonic() < deadline and player.poll() is None, watcher.seen[-5:]
                time.sleep(0.01)
            player.send_signal(signal.SIGINT)
            out, err = finish(player, timeout_s=30)
            watcher.close()
    finally:
        stop_all(player)
    assert player.returncode == 0, err
    steps = [s for s, _ in watcher.seen]
    assert min(steps) == skipped, "the first start_s seconds are left out"
    one_pass = list(range(skipped, 41))
    first = steps.index(skipped)
    assert steps[first:first + 2 * len(one_pass)] == one_pass * 2, "then from the start time again"
    assert out.startswith("replayed ") and int(out.split()[1]) >= 3 * len(one_pass), out


def test_realtime_holds_the_last_command_then_goes_safe_when_it_is_stale(tmp_path):
    rec = tmp_path / "realtime.mcap"
    dt_s, timeout_s = 0.1, 0.6
    twin, ep = start_twin("one-wire", "--mode", "realtime", "--controller", "independent", "--max-steps", "40",
                          "--command-timeout", str(timeout_s), record=rec)  # fmt: skip
    ctrl = start_controller("independent", ep)
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session)
            sent: list[int] = []  # the steps the controller itself answered
            sub = session.declare_subscriber("nanowire/twin0/command/independent",
                                             lambda sample: sent.append(json.loads(sample.payload.to_bytes())["step"]))
            watcher.wait_step(12)
            ctrl.send_signal(signal.SIGSTOP)  # alive for Zenoh, but silent: its last command goes stale
            frozen_at = watcher.last_step
            deadline = time.monotonic() + 60
            while not any(e["kind"] == "timeout" for e in watcher.events):
                assert time.monotonic() < deadline, "the stale command was never noticed"
                time.sleep(0.01)
            watcher.wait_step(watcher.last_step + 2)
            ctrl.send_signal(signal.SIGKILL)  # then gone: liveliness lost
            out, err = finish(twin, timeout_s=60)
            watcher.close()
            sub.undeclare()
        assert twin.returncode == 0, err
    finally:
        ctrl.send_signal(signal.SIGCONT)
        stop_all(twin, ctrl)
    r = read_recording(rec)
    cmds = sorted(r.commands(), key=lambda c: c["step"])
    assert [c["step"] for c in cmds] == list(range(40)), "realtime steps on the clock, one command per step"
    t = [t for t, _ in r.messages["nanowire/twin0/state"]]
    assert (t[-1] - t[0]) / 1e9 >= 39 * dt_s * 0.95, "never faster than the clock"
    first_safe = next(i for i, c in enumerate(cmds) if c["controller"] == "safe")
    assert first_safe > frozen_at, "nothing safe while the controller answered"
    assert all(c["controller"] == "independent" for c in cmds[:first_safe])
    assert all(c["controller"] == "safe" and c["u_V"] == [0.0] * 6 for c in cmds[first_safe:])
    # its last command answered State max(sent) and was first applied at that step or the next;
    # every later step of "independent" is that command held while it was fresh
    held = first_safe - (max(sent) + 2)
    assert 1 <= held <= timeout_s / dt_s + 1, f"the last command held for {held} steps ({max(sent)}, {first_safe})"
    kinds = [e["kind"] for e in r.events()]
    assert "timeout" in kinds and "controller_lost" in kinds


def test_zenoh_config_file_sets_the_endpoints(tmp_path):
    from nanowire_core.bus import free_port

    port = free_port()
    conf = tmp_path / "twin.json5"
    conf.write_text(f'// a Zenoh configuration as users write it\n{{ mode: "peer", listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }} }}\n')
    twin = subprocess.Popen(cli("serve", "one-wire", "--zenoh-config", str(conf), "--controller", "independent",
                                "--no-record", "--json"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=ENV)  # fmt: skip
    ctrl = start_controller("independent", f"tcp/127.0.0.1:{port}")
    try:
        out, err = finish(twin, timeout_s=90)
        assert twin.returncode == 0, err
        assert summary_of(out)["success"] is True
    finally:
        stop_all(twin, ctrl)
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    work = tmp_path / "work"
    work.mkdir()
    res = subprocess.run(cli("serve", "one-wire", "--zenoh-config", str(bad)), capture_output=True, text=True,
                         env=ENV, timeout=60, cwd=work)  # fmt: skip
    assert res.returncode == 2 and "not a valid Zenoh JSON5 configuration" in res.stderr
    assert list(work.rglob("*.mcap*")) == [], "a refused configuration leaves no recording behind"


def test_swap_from_two_stage_to_mpc_mid_run(tmp_path):
    rec = tmp_path / "swap.mcap"
    # one wire: two-stage plans over max_steps (its default k), so it is far from done at step 30
    twin, ep = start_twin("one-wire", "--controller", "two-stage", "--controller", "mpc", record=rec)
    mpc = start_controller("mpc", ep)
    two_stage = None
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session)
            # the standby first: the run starts when the active one (two-stage) comes alive
            deadline = time.monotonic() + 300
            while time.monotonic() < deadline:
                st = subprocess.run(cli("status", "--connect", ep, "--json"), capture_output=True, text=True,
                                    env=ENV, timeout=120)  # fmt: skip
                if st.returncode == 0 and "mpc" in json.loads(st.stdout)["alive"]:
                    break
                time.sleep(0.5)
            assert watcher.last_step == -1, "the run must wait for its first controller"
            two_stage = start_controller("two-stage", ep)
            watcher.wait_step(30, timeout_s=120)
            res = subprocess.run(cli("switch", "mpc", "--connect", ep, "--json"), capture_output=True, text=True,
                                 env=ENV, timeout=120)  # fmt: skip
            assert res.returncode == 0, res.stderr
            ack = json.loads(res.stdout)
            assert ack["ok"] is True and ack["active"] == "mpc" and ack["previous"] == "two-stage"
            out, err = finish(twin, timeout_s=180)
            watcher.close()
        assert twin.returncode == 0, err
        summary = summary_of(out)
    finally:
        stop_all(*(p for p in (twin, two_stage, mpc) if p is not None))
    assert summary["success"] is True, summary
    assert summary["controller"] == "mpc"
    r = read_recording(rec)
    switch = [e for e in r.events() if e["kind"] == "switch" and e["detail"].get("reason") == "request"]
    assert len(switch) == 1 and switch[0]["detail"]["active"] == "mpc"
    k = switch[0]["step"]
    cmds = sorted(r.commands(), key=lambda c: c["step"])
    assert {c["controller"] for c in cmds if c["step"] < k} == {"two-stage"}
    assert {c["controller"] for c in cmds if c["step"] >= k} == {"mpc"}, "mpc from the next step on"
    assert ack["step"] == k == min(c["step"] for c in cmds if c["controller"] == "mpc"), "the reply names mpc's first step"
    assert [s["step"] for s in r.states()] == list(range(summary["steps"] + 1)), "one state per step after a swap"


def close_pair(tmp_path: Path) -> Path:
    """Two wires 10 um apart with noise and no field: they come closer within a few steps."""
    base = load_scenario("paper-mpc-4")
    wires = base.to_dict()["wires"][:2]
    wires[1] = {**wires[1], "x_um": wires[0]["x_um"] + 10.0, "y_um": wires[0]["y_um"]}
    return write_scenario(tmp_path, "paper-mpc-4", name="close-pair", wires=wires,
                          run={"noise": True, "seed": 1, "max_steps": 400})  # fmt: skip


def test_a_real_run_announces_a_collision_once_per_approach(tmp_path):
    rec = tmp_path / "close.mcap"
    twin, ep = start_twin(str(close_pair(tmp_path)), "--controller", "zero", "--max-steps", "30", record=rec)
    ctrl = start_controller("zero", ep)
    try:
        out, err = finish(twin, timeout_s=120)
    finally:
        stop_all(twin, ctrl)
    assert twin.returncode == 0, err
    r = read_recording(rec)
    collisions = [e for e in r.events() if e["kind"] == "collision"]
    assert collisions and collisions[0]["detail"]["wires"] == [0, 1], collisions
    first = collisions[0]
    state = next(s for s in r.states() if s["step"] == first["step"])
    d_um = math.hypot(state["x_m"][0] - state["x_m"][1], state["y_m"][0] - state["y_m"][1]) * 1e6
    assert d_um < 10.0 and first["detail"]["distance_um"] == pytest.approx(d_um, abs=1e-3)
    steps_below = [s["step"] for s in r.states()
                   if math.hypot(s["x_m"][0] - s["x_m"][1], s["y_m"][0] - s["y_m"][1]) < 10e-6]
    approaches = sum(1 for a, b in zip([-2] + steps_below, steps_below) if b != a + 1)
    assert len(collisions) == approaches, "one event each time the pair comes closer than 10 um"
    logs = [m for _, m in r.messages["nanowire/twin0/log"] if "collision" in m["message"]]
    assert len(logs) == len(collisions), "and a warning in the Foxglove log"


def test_plain_twin_run_records_where_it_says(tmp_path):
    """The README's first command as typed: the default scenario, over the bus, to its end."""
    proc = subprocess.run(cli("run"), capture_output=True, text=True, timeout=600, env=ENV, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    rows = dict(line.split(None, 1) for line in proc.stdout.strip().splitlines() if len(line.split(None, 1)) == 2)
    recorded = list((tmp_path / "recordings").glob("paper-mpc-4-*.mcap"))
    assert len(recorded) == 1 and not list((tmp_path / "recordings").glob("*.part"))
    assert (tmp_path / rows["recording"].strip()).resolve() == recorded[0].resolve(), proc.stdout
    r = read_recording(recorded[0])
    assert r.complete and r.scenario["name"] == "paper-mpc-4" and r.summary["success"] is True
    assert {c["controller"] for c in r.commands()} == {"mpc"}
    assert [s["step"] for s in r.states()] == list(range(r.summary["steps"] + 1))


def test_a_third_party_controller_drives_the_twin_over_the_bus(tmp_path):
    from test_registry_cli import PLUGIN

    plugin = tmp_path / "plugin"
    plugin.mkdir()
    (plugin / "nanowire_plugin_demo.py").write_text(PLUGIN)
    info = plugin / "nanowire_plugin_demo-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: nanowire-plugin-demo\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[nanowire_twin.controllers]\ndemo = nanowire_plugin_demo:DemoController\n")
    env = dict(ENV, PYTHONPATH=os.pathsep.join(p for p in (str(plugin), ENV.get("PYTHONPATH")) if p))
    rec = tmp_path / "demo.mcap"
    proc = subprocess.run(cli("run", "one-wire", "--controller", "demo", "--max-steps", "20", "--record", str(rec),
                              "--json"), capture_output=True, text=True, timeout=120, env=env)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    summary = summary_of(proc.stdout)
    assert summary["controller"] == "demo" and summary["steps"] == 20 and summary["recording"] == str(rec)
    cmds = read_recording(rec).commands()
    assert [c["step"] for c in cmds] == list(range(20))
    assert all(c["controller"] == "demo" and c["u_V"] == [42.0] + [0.0] * 5 for c in cmds)


def test_ctrl_c_on_twin_run_finishes_its_recording(tmp_path):
    rec = tmp_path / "interrupted.mcap"
    endless = write_scenario(tmp_path, "one-wire", name="endless", run={"tolerance_um": 1e-9, "noise": True,
                                                                      "max_steps": 10**7})
    # its own process group, as a terminal's Ctrl-C reaches every process of the job
    proc = subprocess.Popen(cli("run", str(endless), "--controller", "independent", "--record", str(rec), "--json"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
                            start_new_session=True)  # fmt: skip
    try:
        wait_on_disk(rec.with_name(rec.name + ".part"), 50, timeout_s=120)
        os.killpg(proc.pid, signal.SIGINT)
        out, err = finish(proc, timeout_s=60)
    finally:
        stop_all(proc)
    assert proc.returncode == 0, err
    summary = summary_of(out)
    assert summary["success"] is False and summary["steps"] >= 50 and summary["recording"] == str(rec)
    r = read_recording(rec)
    assert r.complete and not rec.with_name(rec.name + ".part").exists()
    assert r.summary["steps"] == summary["steps"] == len(r.states()) - 1
    finish_event = [e for e in r.events() if e["kind"] == "finish"]
    assert len(finish_event) == 1 and finish_event[0]["detail"]["stopped"] is True


def test_no_scene_leaves_the_scene_channels_out(tmp_path):
    channels = {}
    for flag in ((), ("--no-scene",)):
        rec = tmp_path / f"scene{len(flag)}.mcap"
        twin, ep = start_twin("one-wire", "--controller", "zero", "--max-steps", "5", *flag, record=rec)
        ctrl = start_controller("zero", ep)
        try:
            out, err = finish(twin, timeout_s=60)
        finally:
            stop_all(twin, ctrl)
        assert twin.returncode == 0, err
        channels[flag] = set(read_recording(rec).messages)
    scene = {f"nanowire/twin0/{c}" for c in ("scene", "log", "errors")}
    assert scene <= channels[()]
    assert channels[("--no-scene",)] == channels[()] - scene
