"""Regression: the MPC step returns in bounded time on the states of a run where it once hung.

``tests/data/mpc_hang_states.json`` holds the states of a run where the MPC once hung at step
1461: the bundled scenario paper-two-stage-3-k2500 run with two-stage, switched to mpc at step
1441. Fed those states in order, fatrop never returned from step 1461 (its inertia correction
looped forever inside one iteration, beyond max_iter and deaf to SIGINT and SIGTERM). The steps
run in a subprocess with a timeout, so that a regression fails instead of hanging the suite.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
STATES = Path(__file__).resolve().parent / "data" / "mpc_hang_states.json"
STEP_BOUND_S = 2.0  # the service's lockstep step budget; the MPC's own solve limit is 1 s
# solver build and 25 steps, even if each of them met the solve limit (~27 s), with room for the
# build to wait for the compiled-NLP cache's lock while tests beside it compile theirs
RUN_TIMEOUT_S = 180.0

# One line of JSON per step: the elapsed time, the voltages and the status.
SCRIPT = r"""
import json, sys, time
import numpy as np
from controller_service.base import Observation
from controller_service.mpc import MPCController
from nanowire_core.scenario import load_scenario

data = json.load(open(sys.argv[1]))
scenario = load_scenario(data["scenario"])
ctrl = MPCController()
ctrl.reset(scenario)
print(json.dumps({"u_bound_V": scenario.device.u_bound_V,
                  "n_electrodes": scenario.n_electrodes}), flush=True)
for s in data["states"]:
    obs = Observation(s["step"], s["t_s"], np.array(s["x_m"]), np.array(s["y_m"]),
                      np.array(s["theta_rad"]))
    t0 = time.perf_counter()
    cmd = ctrl.step(obs)
    print(json.dumps({"step": s["step"], "elapsed_s": time.perf_counter() - t0,
                      "u_V": [float(u) for u in cmd.u_V],
                      "status": cmd.diagnostics.status}), flush=True)
"""


def run_steps() -> tuple[dict, list[dict]]:
    try:
        done = subprocess.run([sys.executable, "-c", SCRIPT, str(STATES)], cwd=ROOT,
                              capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired as exc:
        out = exc.stdout.decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        lines = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
        last = lines[-1].get("step", "none (still building)") if lines else "none"
        pytest.fail(f"the MPC steps did not finish within {RUN_TIMEOUT_S:g} s; last step "
                    f"answered: {last}")
    assert done.returncode == 0, done.stderr[-3000:]
    lines = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    return lines[0], lines[1:]


def test_every_recorded_step_returns_in_bounded_time_with_a_safe_command():
    data = json.loads(STATES.read_text())
    expected = [s["step"] for s in data["states"]]
    assert expected == list(range(1441, 1466)) and data["hung_at_step"] == 1461

    head, steps = run_steps()
    assert [r["step"] for r in steps] == expected
    ub, m = head["u_bound_V"], head["n_electrodes"]
    for r in steps:
        u = np.asarray(r["u_V"], dtype=float)
        where = f"step {r['step']} ({r['status']})"
        assert r["elapsed_s"] <= STEP_BOUND_S, f"{where}: took {r['elapsed_s']:.2f} s"
        assert u.shape == (m,), where
        assert np.all(np.isfinite(u)), f"{where}: non-finite command {u}"
        assert np.max(np.abs(u)) <= ub, f"{where}: |u| = {np.max(np.abs(u))} V > {ub} V"
    # At most one step may fall back to the previous plan: the solver's hang is rare and where it
    # strikes depends on the last bits of the problem's data (step 1461 when recorded; now 1459
    # with the array solved together, 1465 with the superposed field); the solver answers every
    # other step, also those after it, whose solver process had to be replaced.
    failed = {r["step"]: r["status"] for r in steps if "failed" in r["status"]}
    assert len(failed) <= 1, failed
    for step, status in failed.items():
        assert "previous plan" in status, status
        assert step < expected[-1], "a step after the fallback must show the solver answering again"
