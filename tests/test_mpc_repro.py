"""Regression: the MPC step returns on the states of a run where it once hung, each with a safe
command, answered by the solver or by the fallback its killed solve reports.

``tests/data/mpc_hang_states.json`` holds the states of a run where the MPC once hung at step
1461: the bundled scenario paper-two-stage-3-k2500 run with two-stage, switched to mpc at step
1441. Fed those states in order, fatrop never returned from step 1461 (its inertia correction
looped forever inside one iteration, beyond max_iter and deaf to SIGINT and SIGTERM). The steps
run in a subprocess with a timeout, so that a regression fails instead of hanging the suite: a hang
never ends, so the timeout is generous and only a hang reaches it. How long each step takes is
bench/mpc_repro.py's to measure, over several runs.
"""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
STATES = Path(__file__).resolve().parent / "data" / "mpc_hang_states.json"
# The solver's process is killed beyond this (max_solve_time_s, 1 s by default): here ten times the
# default, so that only a solve that never returns reaches it, not a slow one on a loaded machine.
SOLVE_LIMIT_S = 10.0
# Bounds that only a hang reaches: the build (which may wait for the compiled-NLP cache's lock while
# tests beside it compile theirs, and took over ten minutes at a load of 20), then the 25 steps
# (were each of them killed at the limit, 250 s).
BUILD_TIMEOUT_S = 1200.0
STEPS_TIMEOUT_S = 600.0

# After the build, one line of JSON with the problem's sizes; then one per step: the elapsed time,
# the voltages, the status and whether it fell back. argv[2], if given: max_solve_time_s.
SCRIPT = r"""
import dataclasses, json, sys, time
import numpy as np
from controller_service.base import Observation
from controller_service.mpc import MPCController
from nanowire_core.scenario import load_scenario

data = json.load(open(sys.argv[1]))
scenario = load_scenario(data["scenario"])
if len(sys.argv) > 2:  # the MPC's defaults, as when it was switched in from two-stage, but this limit
    scenario = dataclasses.replace(scenario, controller={"name": "mpc", "max_solve_time_s": float(sys.argv[2])})
ctrl = MPCController()
ctrl.reset(scenario)
print(json.dumps({"u_bound_V": scenario.device.u_bound_V, "n_electrodes": scenario.n_electrodes,
                  "max_solve_time_s": ctrl.settings.max_solve_time_s}), flush=True)
for s in data["states"]:
    obs = Observation(s["step"], s["t_s"], np.array(s["x_m"]), np.array(s["y_m"]),
                      np.array(s["theta_rad"]))
    t0 = time.perf_counter()
    cmd = ctrl.step(obs)
    print(json.dumps({"step": s["step"], "elapsed_s": time.perf_counter() - t0,
                      "u_V": [float(u) for u in cmd.u_V],
                      "status": cmd.diagnostics.status, "fallback": cmd.diagnostics.fallback}), flush=True)
"""


def run_steps(tmp_path: Path) -> tuple[dict, list[dict]]:
    """The build's line and the steps' lines, each phase waited for within its bound."""
    err = tmp_path / "stderr.txt"
    with open(err, "w") as stderr:
        proc = subprocess.Popen([sys.executable, "-c", SCRIPT, str(STATES), str(SOLVE_LIMIT_S)], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=stderr, text=True)  # fmt: skip
    lines: queue.SimpleQueue = queue.SimpleQueue()

    def read() -> None:
        for line in proc.stdout:
            if line.startswith("{"):
                lines.put(line)
        lines.put(None)  # the script ended

    threading.Thread(target=read, daemon=True).start()

    def next_line(deadline: float, what: str) -> str | None:
        try:
            return lines.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            pytest.fail(f"{what} did not finish in time; stderr:\n{err.read_text()[-2000:]}")

    try:
        head = next_line(time.monotonic() + BUILD_TIMEOUT_S, f"the MPC's build ({BUILD_TIMEOUT_S:g} s)")
        assert head is not None, f"the script ended before its first step: {err.read_text()[-3000:]}"
        steps: list[dict] = []
        deadline = time.monotonic() + STEPS_TIMEOUT_S
        while (line := next_line(deadline, f"the MPC steps after {len(steps)} answered ({STEPS_TIMEOUT_S:g} s)")):
            steps.append(json.loads(line))
        assert proc.wait(timeout=60) == 0, err.read_text()[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return json.loads(head), steps


def test_every_recorded_step_returns_with_a_safe_command_solved_or_a_reported_fallback(tmp_path):
    data = json.loads(STATES.read_text())
    expected = [s["step"] for s in data["states"]]
    assert expected == list(range(1441, 1466)) and data["hung_at_step"] == 1461

    head, steps = run_steps(tmp_path)
    assert [r["step"] for r in steps] == expected
    ub, m = head["u_bound_V"], head["n_electrodes"]
    assert head["max_solve_time_s"] == SOLVE_LIMIT_S
    for r in steps:
        u = np.asarray(r["u_V"], dtype=float)
        where = f"step {r['step']} ({r['status']}, {r['elapsed_s']:.2f} s)"
        # the solver answered (within its limit: beyond it, its process is killed), or the step says
        # which fallback it took and why; how long the steps take is bench/mpc_repro.py's
        if r["fallback"]:
            assert r["status"].startswith("fallback: failed: "), where
        else:
            assert r["status"] == "ok" or r["status"].startswith("not converged ("), where
        assert u.shape == (m,), where
        assert np.all(np.isfinite(u)), f"{where}: non-finite command {u}"
        assert np.max(np.abs(u)) <= ub, f"{where}: |u| = {np.max(np.abs(u))} V > {ub} V"
    # At most one step may fall back to the previous plan: the solver's hang is rare and where it
    # strikes depends on the last bits of the problem's data (step 1461 when recorded; now 1459
    # with the array solved together, 1465 with the superposed field); the solver answers every
    # other step, also those after it, whose solver process had to be replaced.
    failed = {r["step"]: r["status"] for r in steps if r["fallback"]}
    assert len(failed) <= 1, failed
    for step, status in failed.items():
        # the hang's fallback: its solve was ended at the limit (or its process found dead)
        killed = f"fatrop did not return within {SOLVE_LIMIT_S:g} s: its process was killed"
        assert killed in status or "ChildDied" in status, status
        assert status.endswith("; previous plan"), status
        assert step < expected[-1], "a step after the fallback must show the solver answering again"
