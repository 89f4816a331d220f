"""A lockstep run over real processes whose controller's worker is stopped or killed: after the
replacement the run waits for the fresh worker and goes on under control, never on zero volts."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from busutil import ENV, cli, client_session, start_twin, StateWatcher, stop_all, stop_twin
from test_bus import write_scenario
from twin.recording import read_recording

BUDGET_S = 0.2  # the worker is replaced after four budgets, at least 2 s


def _workers(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()
    found = []
    for p in out:
        try:
            if "spawn_main" in Path(f"/proc/{p}/cmdline").read_text():
                found.append(int(p))
        except OSError:  # it ended between the two looks
            pass
    return found


@pytest.mark.parametrize("controller, fault", [("independent", signal.SIGSTOP), ("mpc", signal.SIGKILL)],
                         ids=["stopped", "killed-mpc"])  # fmt: skip
def test_after_a_replacement_a_lockstep_run_waits_for_the_fresh_worker(tmp_path, controller, fault):
    rec = tmp_path / "replaced.mcap"
    endless = write_scenario(tmp_path, "one-wire", name="endless", run={"tolerance_um": 1e-9, "noise": True})
    twin, ep = start_twin(str(endless), "--controller", controller, "--max-steps", "1000000", record=rec)
    ctrl = subprocess.Popen(cli("controller", "--controller", controller, "--connect", ep,
                                "--step-budget", str(BUDGET_S)),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session, n_wires=1)
            watcher.wait_step(20, timeout_s=180)
            (worker,) = _workers(ctrl.pid)
            faulted_at = watcher.last_step
            os.kill(worker, fault)
            deadline = time.monotonic() + 60
            while _workers(ctrl.pid) in ([], [worker]):
                assert time.monotonic() < deadline, "the worker was not replaced"
                time.sleep(0.1)
            replaced_at = watcher.last_step
            watcher.wait_step(replaced_at + 50, timeout_s=120)  # the fresh worker drives the run
            stop_twin(twin, watcher)
    finally:
        stop_all(twin, ctrl)
    r = read_recording(rec)
    diags = {d["step"]: d for d in r.diagnostics()}
    applied = [c for c in r.commands() if c["controller"] == controller]
    assert applied[-1]["step"] > replaced_at + 40
    fallbacks = {k: d["status"] for k, d in diags.items() if d["fallback"]}
    assert all(s.startswith("fallback:") for s in fallbacks.values()), fallbacks
    assert not [s for s in fallbacks.values() if "resetting" in s], "no step raced ahead on a resetting worker"
    (replaced,) = [k for k, s in fallbacks.items() if "replaced" in s]
    # Before the replacement one fallback per budget while the worker is stopped (none if it was
    # killed); after it, every applied step is the fresh worker's answer (on a loaded machine, a
    # rare step over its budget aside: a fallback within budget, not a race).
    overrun = ("over the step budget", "still solving")
    assert all(any(o in s for o in overrun) for k, s in fallbacks.items() if k != replaced), fallbacks
    assert len([k for k in fallbacks if faulted_at <= k < replaced]) <= 2.0 / BUDGET_S + 2, fallbacks
    assert len([k for k in fallbacks if k > replaced]) <= 3, fallbacks
    answered = [c["step"] for c in applied if c["step"] > replaced and c["step"] in diags]
    assert len(answered) >= 40
    assert {diags[k]["worker_restarts"] for k in answered} == {1}


def test_a_dead_solver_process_is_recorded_as_a_fallback(tmp_path):
    """The MPC's forked solver process killed during a run: that step's diagnostics say fallback."""
    rec = tmp_path / "solver.mcap"
    endless = write_scenario(tmp_path, "one-wire", name="endless", run={"tolerance_um": 1e-9})
    twin, ep = start_twin(str(endless), "--controller", "mpc", "--max-steps", "1000000", record=rec)
    ctrl = subprocess.Popen(cli("controller", "--controller", "mpc", "--connect", ep),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session, n_wires=1)
            watcher.wait_step(20, timeout_s=180)
            (worker,) = _workers(ctrl.pid)
            out = subprocess.run(["pgrep", "-P", str(worker)], capture_output=True, text=True).stdout.split()
            (solver,) = [int(p) for p in out]
            os.kill(solver, signal.SIGKILL)
            watcher.wait_step(watcher.last_step + 30, timeout_s=60)
            stop_twin(twin, watcher)
    finally:
        stop_all(twin, ctrl)
    diags = read_recording(rec).diagnostics()
    died = [d for d in diags if "died" in d["status"]]
    assert len(died) == 1 and died[0]["fallback"] is True, died
    assert died[0]["status"].startswith("fallback:")
    assert not any(d["fallback"] for d in diags if d["step"] > died[0]["step"]), "a fresh solver process answers"
