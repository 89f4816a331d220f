"""Co-simulation over Zenoh: real twin and controller processes on loopback, real MCAP files."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import pytest

from busutil import (
    StateWatcher, cli, client_session, finish, start_controller, start_twin, stop_all, summary_of, ENV,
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
                             env=ENV, timeout=30)  # fmt: skip
        assert res.returncode == 1 and "'mpc' is not alive" in res.stderr and "alive: zero" in res.stderr
        res = subprocess.run(cli("status", "--connect", ep, "--json"), capture_output=True, text=True, env=ENV,
                             timeout=30)  # fmt: skip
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
    twin, ep = start_twin("one-wire", "--controller", "zero", "--max-steps", "10000000", record=rec)
    ctrl = start_controller("zero", ep)
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session)
            watcher.wait_step(100)
            time.sleep(2.5)
            t_kill = time.monotonic()
            twin.send_signal(signal.SIGKILL)
            twin.wait()
            watcher.close()
    finally:
        stop_all(twin, ctrl)
    part = rec.with_name(rec.name + ".part")
    assert part.exists() and not rec.exists()
    flushed_before = max(step for step, t in watcher.seen if t <= t_kill - 1.1)
    info = subprocess.run(cli("info", str(part), "--json"), capture_output=True, text=True, env=ENV, timeout=60)
    assert info.returncode == 0, info.stderr
    assert json.loads(info.stdout)["complete"] is False
    res = subprocess.run(cli("recover", str(part)), capture_output=True, text=True, env=ENV, timeout=120)
    assert res.returncode == 0, res.stderr
    r = read_recording(rec)
    assert r.complete
    steps = [s["step"] for s in r.states()]
    assert steps == list(range(len(steps))), "recovered states are consecutive from step 0"
    assert steps[-1] >= flushed_before, f"lost more than the last second: {steps[-1]} < {flushed_before}"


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


def test_replay_publishes_recorded_states_with_their_timing(tmp_path):
    rec = tmp_path / "short.mcap"
    proc = subprocess.run(cli("run", "one-wire", "--controller", "zero", "--max-steps", "40", "--record", str(rec),
                              "--json"), capture_output=True, text=True, timeout=120, env=ENV)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    from nanowire_core.bus import free_port, loopback_endpoint

    ep = loopback_endpoint(free_port())
    player = subprocess.Popen(cli("replay", str(rec), "--listen", ep, "--topics", "state", "--rate", "0.5",
                                  "--wait", "1.5"), stdout=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session)
            out, _ = finish(player, timeout_s=60)
            watcher.close()
    finally:
        stop_all(player)
    assert "replayed 41 messages" in out
    assert [s for s, _ in watcher.seen] == list(range(41))
    recorded = read_recording(rec).messages["nanowire/twin0/state"]
    span_rec = (recorded[-1][0] - recorded[0][0]) / 1e9
    span_replay = watcher.seen[-1][1] - watcher.seen[0][1]
    assert span_replay == pytest.approx(span_rec / 0.5, abs=0.05 + 0.2 * span_rec / 0.5)


def test_realtime_holds_the_last_command_then_goes_safe_when_it_is_stale(tmp_path):
    rec = tmp_path / "realtime.mcap"
    twin, ep = start_twin("one-wire", "--mode", "realtime", "--controller", "independent", "--max-steps", "40",
                          "--command-timeout", "0.35", record=rec)  # fmt: skip
    ctrl = start_controller("independent", ep)
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session)
            watcher.wait_step(12)
            ctrl.send_signal(signal.SIGSTOP)  # alive for Zenoh, but silent: its last command goes stale
            frozen_at = watcher.last_step
            watcher.wait_step(frozen_at + 10)
            ctrl.send_signal(signal.SIGKILL)  # then gone: liveliness lost
            out, err = finish(twin, timeout_s=60)
            watcher.close()
        assert twin.returncode == 0, err
    finally:
        ctrl.send_signal(signal.SIGCONT)
        stop_all(twin, ctrl)
    r = read_recording(rec)
    cmds = sorted(r.commands(), key=lambda c: c["step"])
    assert [c["step"] for c in cmds] == list(range(40)), "realtime steps on the clock, one command per step"
    t = [t for t, _ in r.messages["nanowire/twin0/state"]]
    assert 3.5 < (t[-1] - t[0]) / 1e9 < 6.0, "40 steps of 0.1 s take about 4 s of wall time"
    after = cmds[frozen_at:]
    first_safe = next(i for i, c in enumerate(after) if c["controller"] == "safe")
    assert first_safe >= 1, "the last valid command is held while it is fresh"
    assert all(c["controller"] == "independent" for c in after[:first_safe])
    assert all(c["controller"] == "safe" and c["u_V"] == [0.0] * 6 for c in after[first_safe:])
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
                                    env=ENV, timeout=30)  # fmt: skip
                if st.returncode == 0 and "mpc" in json.loads(st.stdout)["alive"]:
                    break
                time.sleep(0.5)
            assert watcher.last_step == -1, "the run must wait for its first controller"
            two_stage = start_controller("two-stage", ep)
            watcher.wait_step(30, timeout_s=120)
            res = subprocess.run(cli("switch", "mpc", "--connect", ep, "--json"), capture_output=True, text=True,
                                 env=ENV, timeout=30)  # fmt: skip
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
