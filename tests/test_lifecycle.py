"""Lifecycle over real processes: start with a selection, crash while waiting, restart under a
running controller, stuck workers, signals during a solve, and the README's live swap."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

from busutil import (
    ENV, cli, client_session, finish, start_controller, start_twin, StateWatcher, stop_all, stop_twin, summary_of,
    wait_on_disk,
)  # fmt: skip
from test_bus import write_scenario
from twin.recording import read_recording

# The README's "within 2 s" is a latency, for a benchmark to measure; a test on a loaded machine
# holds the behaviour: the service ends on its own, with its workers, well within this.
STOP_BOUND_S = 20.0


def _switch(ep: str, name: str) -> dict:
    res = subprocess.run(cli("switch", name, "--connect", ep, "--json"), capture_output=True, text=True, env=ENV,
                         timeout=120)  # fmt: skip
    return json.loads(res.stdout)


def _status(ep: str) -> dict:
    res = subprocess.run(cli("status", "--connect", ep, "--json"), capture_output=True, text=True, env=ENV,
                         timeout=120)  # fmt: skip
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def _wait_alive(ep: str, name: str, timeout_s: float = 120) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        st = _status(ep)
        if name in st["alive"]:
            return st
        assert time.monotonic() < deadline, f"{name} did not come alive: {st}"
        time.sleep(0.2)


def _workers(pid: int) -> list[int]:
    """The controller service's supervised worker processes."""
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()
    found = []
    for p in out:
        try:
            if "spawn_main" in Path(f"/proc/{p}/cmdline").read_text():
                found.append(int(p))
        except OSError:  # it ended between the two looks
            pass
    return found


def test_a_selection_before_the_start_starts_the_run_with_it():
    twin, ep = start_twin("one-wire", "--controller", "zero", "--controller", "independent", "--start-timeout", "120")
    ctrl = start_controller("independent", ep)
    try:
        st = _wait_alive(ep, "independent")
        assert st["phase"] == "starting" and st["active"] is None
        ack = _switch(ep, "independent")
        assert ack["ok"] is True and ack["active"] == "independent" and ack["step"] == 0
        out, err = finish(twin, timeout_s=60)
    finally:
        stop_all(twin, ctrl)
    assert twin.returncode == 0, err
    s = summary_of(out)
    assert s["success"] is True and s["controller"] == "independent"


def test_sigkill_while_the_twin_waits_loses_at_most_the_last_second(tmp_path):
    rec = tmp_path / "waiting.mcap"
    twin, ep = start_twin("one-wire", "--controller", "zero", "--max-steps", "10000000", record=rec)
    ctrl = start_controller("zero", ep)
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session, n_wires=1)
            watcher.wait_step(50)
            ctrl.send_signal(signal.SIGKILL)
            ctrl.wait()
            deadline = time.monotonic() + 30
            while not any(e["kind"] == "waiting" for e in watcher.events):
                assert time.monotonic() < deadline, "the twin did not announce it waits"
                time.sleep(0.05)
            last_step = watcher.last_step
            # waiting: nothing new is written, but what was must reach the disk
            assert wait_on_disk(rec.with_name(rec.name + ".part"), last_step) == last_step
            assert _status(ep)["phase"] == "running"
            twin.send_signal(signal.SIGKILL)
            twin.wait()
            watcher.close()
    finally:
        stop_all(twin, ctrl)
    r = read_recording(rec.with_name(rec.name + ".part"))
    assert not r.complete
    kinds = [e["kind"] for e in r.events()]
    assert {"controller_lost", "safe", "waiting"} <= set(kinds), kinds
    assert r.states()[-1]["step"] == last_step, "every step before the wait is on disk"
    assert r.commands()[-1]["controller"] == "safe"


def test_a_controller_serves_one_twin_after_another(tmp_path):
    twin, ep = start_twin("one-wire", "--controller", "independent")
    ctrl = start_controller("independent", ep)
    try:
        out, err = finish(twin, timeout_s=120)
        assert twin.returncode == 0, err
        assert summary_of(out)["success"] is True
        assert ctrl.poll() is None, "the controller waits for the next twin"
        port = ep.rsplit(":", 1)[1]
        twin = subprocess.Popen(cli("serve", "one-wire", "--controller", "independent", "--listen", ep, "--json",
                                    "--no-record", "--start-timeout", "60"),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
        out, err = finish(twin, timeout_s=120)
        assert twin.returncode == 0, err
        assert summary_of(out)["success"] is True, f"the restarted twin on port {port} was served"
        assert ctrl.poll() is None
        ctrl.send_signal(signal.SIGTERM)
        ctrl.wait(timeout=STOP_BOUND_S)
        assert ctrl.returncode == 0
    finally:
        stop_all(twin, ctrl)


def test_a_stuck_worker_is_answered_for_replaced_and_sigterm_still_ends_the_service(tmp_path):
    rec = tmp_path / "stuck.mcap"
    endless = write_scenario(tmp_path, "one-wire", name="endless", run={"tolerance_um": 1e-9, "noise": True})
    twin, ep = start_twin(str(endless), "--controller", "independent", "--max-steps", "10000000", record=rec)
    ctrl = subprocess.Popen(cli("controller", "--controller", "independent", "--connect", ep, "--step-budget", "0.2"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session, n_wires=1)
            watcher.wait_step(20, timeout_s=120)
            (worker,) = _workers(ctrl.pid)
            os.kill(worker, signal.SIGSTOP)  # as deaf as a solver stuck in native code
            step = watcher.last_step
            watcher.wait_step(step + 10, timeout_s=10)  # fallbacks keep the run going
            deadline = time.monotonic() + 30
            while _workers(ctrl.pid) in ([], [worker]):
                assert time.monotonic() < deadline, "the stuck worker was not replaced"
                time.sleep(0.2)
            (fresh,) = _workers(ctrl.pid)
            os.kill(fresh, signal.SIGSTOP)
            time.sleep(0.5)
            ctrl.send_signal(signal.SIGTERM)
            # SIGTERM ends the service whatever its worker does (a stopped worker never would)
            ctrl.wait(timeout=STOP_BOUND_S)
            assert ctrl.returncode == 0 and not _workers(ctrl.pid)
            stop_twin(twin, watcher)
    finally:
        stop_all(twin, ctrl)
    for pid in (worker, fresh):
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text()
    diags = read_recording(rec).diagnostics()
    fallbacks = [d for d in diags if d.get("fallback")]
    assert fallbacks and all(d["status"].startswith("fallback:") for d in fallbacks)
    assert any("replaced" in d["status"] for d in fallbacks)
    assert max(d["worker_restarts"] for d in diags) >= 1


def test_the_readme_swap_example_in_realtime(tmp_path):
    """As in the README, typed by a person: a realtime twin with a standby, a switch mid-run."""
    scenario = write_scenario(tmp_path, "one-wire", name="one-wire-realtime", run={"mode": "realtime", "dt_s": 0.05})
    rec = tmp_path / "swap.mcap"
    twin, ep = start_twin(str(scenario), "--controller", "two-stage", "--controller", "mpc", record=rec)
    procs = [start_controller("two-stage", ep), start_controller("mpc", ep)]
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session, n_wires=1)
            _wait_alive(ep, "mpc", timeout_s=180)
            watcher.wait_step(20, timeout_s=120)
            ack = _switch(ep, "mpc")
            assert ack["ok"] is True and ack["previous"] == "two-stage"
            out, err = finish(twin, timeout_s=180)
            watcher.close()
    finally:
        stop_all(twin, *procs)
    assert twin.returncode == 0, err
    s = summary_of(out)
    assert s["success"] is True and s["controller"] == "mpc"
    cmds = read_recording(rec).commands()
    assert min(c["step"] for c in cmds if c["controller"] == "mpc") >= ack["step"]


def _silent_for_two_timeouts(ep: str, ctrl: subprocess.Popen, watcher: StateWatcher, kinds: set[str]) -> None:
    """SIGSTOP the controller (alive for Zenoh, silent for the twin) until the twin has shown kinds."""
    ctrl.send_signal(signal.SIGSTOP)
    try:
        deadline = time.monotonic() + 60
        while not kinds <= {e["kind"] for e in watcher.events}:
            assert time.monotonic() < deadline, f"no {kinds} from the watchdog: {watcher.events[-5:]}"
            time.sleep(0.05)
    finally:
        ctrl.send_signal(signal.SIGCONT)


def test_the_lockstep_watchdog_gives_a_silent_controller_safe_steps_and_keeps_it_active(tmp_path):
    rec = tmp_path / "watchdog.mcap"
    endless = write_scenario(tmp_path, "one-wire", name="endless", run={"tolerance_um": 1e-9, "noise": True})
    twin, ep = start_twin(str(endless), "--controller", "independent", "--max-steps", "10000000",
                          "--command-timeout", "1", record=rec)  # fmt: skip
    ctrl = start_controller("independent", ep)
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session, n_wires=1)
            watcher.wait_step(20, timeout_s=120)
            _silent_for_two_timeouts(ep, ctrl, watcher, {"timeout", "safe"})
            resumed = watcher.last_step
            watcher.wait_step(resumed + 20, timeout_s=30)  # it answers again, and is obeyed
            assert _status(ep)["active"] == "independent"
            stop_twin(twin, watcher)
    finally:
        stop_all(twin, ctrl)
    r = read_recording(rec)
    timeouts = [e for e in r.events() if e["kind"] == "timeout"]
    assert timeouts and all(e["detail"]["controller"] == "independent" for e in timeouts)
    assert not [e for e in r.events() if e["kind"] in ("controller_lost", "failover", "waiting")]
    cmds = sorted(r.commands(), key=lambda c: c["step"])
    safe = [c for c in cmds if c["controller"] == "safe"]
    assert len(safe) == len(timeouts), "one step of safe voltages for each timeout"
    assert all(c["u_V"] == [0.0] * 6 for c in safe)
    assert {e["step"] for e in timeouts} == {c["step"] for c in safe}
    assert cmds[-1]["controller"] == "independent" and cmds[-1]["step"] > max(c["step"] for c in safe)


def test_the_lockstep_watchdog_fails_over_from_a_silent_controller(tmp_path):
    rec = tmp_path / "watchdog-failover.mcap"
    twin, ep = start_twin("one-wire", "--controller", "zero", "--controller", "independent", "--failover",
                          "--max-steps", "200000", "--command-timeout", "1", record=rec)  # fmt: skip
    zero = start_controller("zero", ep)
    standby = start_controller("independent", ep)
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session, n_wires=1)
            _wait_alive(ep, "independent")
            watcher.wait_step(20, timeout_s=120)
            _silent_for_two_timeouts(ep, zero, watcher, {"timeout", "failover"})
            out, err = finish(twin, timeout_s=120)
            watcher.close()
    finally:
        stop_all(twin, zero, standby)
    assert twin.returncode == 0, err
    assert summary_of(out)["success"] is True and summary_of(out)["controller"] == "independent"
    r = read_recording(rec)
    kinds = [e["kind"] for e in r.events()]
    assert kinds.index("timeout") < kinds.index("controller_lost") < kinds.index("failover"), kinds
    lost = next(e for e in r.events() if e["kind"] == "controller_lost")
    assert lost["detail"]["controller"] == "zero" and "no command within 1 s" in lost["detail"]["reason"]
    cmds = sorted(r.commands(), key=lambda c: c["step"])
    k = lost["step"]
    assert cmds[k]["controller"] == "safe" and cmds[k]["u_V"] == [0.0] * 6
    assert {c["controller"] for c in cmds[:k]} == {"zero"} and {c["controller"] for c in cmds[k + 1:]} == {"independent"}
