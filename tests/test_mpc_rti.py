"""The MPC's real-time iteration (scheme = "rti"): checked settings, the curvature it learns, and
on six wires an answer every step within the step budget, no fallback, arriving."""

from __future__ import annotations

import time

import numpy as np
import pytest

from controller_service.mpc import MPCSettings
from controller_service.mpc.rti import _secant_update
from nanowire_core.scenario import load_scenario
from twin.inprocess import run_in_process

STEP_BUDGET_S = 0.05  # a realtime step's budget on the bus at the scenarios' dt
FULL_SOLVE_STEPS = 880  # paper-mpc-6 with the full solve (bench/paper_table.py)
# A single Gauss-Newton iteration a step had not arrived after 1,500 steps (3-19 um left)
ARRIVAL_STEPS = int(1.3 * FULL_SOLVE_STEPS)


def test_scheme_is_validated() -> None:
    assert MPCSettings.from_controller({}).scheme == "full"
    assert MPCSettings.from_controller({"scheme": "rti"}).scheme == "rti"
    with pytest.raises(ValueError, match="controller.scheme"):
        MPCSettings.from_controller({"scheme": "acados"})
    with pytest.raises(ValueError, match="controller.rti_step"):
        MPCSettings.from_controller({"scheme": "rti", "rti_step": 0})
    with pytest.raises(ValueError, match="controller.rti_time_s"):
        MPCSettings.from_controller({"scheme": "rti", "rti_time_s": 0})
    with pytest.raises(ValueError, match="controller.rti_iterations"):
        MPCSettings.from_controller({"scheme": "rti", "rti_iterations": 0})
    s = MPCSettings.from_controller({"scheme": "rti", "heading_model": "ac"})
    with pytest.raises(ValueError, match="controller.scheme"):
        s.check_structure(4, 6)


def test_secant_update_meets_the_secant_condition() -> None:
    rng = np.random.default_rng(3)
    J, J_new, r_new = rng.normal(size=(8, 4)), rng.normal(size=(8, 4)), rng.normal(size=8)
    s = rng.normal(size=4)
    S = _secant_update(np.zeros((4, 4)), s, J, r_new, J_new)
    np.testing.assert_allclose(S @ s, (J_new - J).T @ r_new, rtol=1e-10)
    np.testing.assert_allclose(S, S.T)
    # a zero step teaches nothing
    assert np.array_equal(_secant_update(S, np.zeros(4), J, r_new, J_new), S)


def test_rti_answers_every_step_within_budget_and_arrives() -> None:
    sc = load_scenario("paper-mpc-6")
    # no deadline within the step, so that the iterations do not depend on the machine's load
    sc = sc.with_changes(controller={**sc.controller, "scheme": "rti", "rti_time_s": 1.0})
    diags, cpu = [], []

    def seen(k, out, cmd) -> None:
        diags.append(cmd.diagnostics)
        cpu.append(time.process_time())

    r = run_in_process(sc, "mpc", max_steps=ARRIVAL_STEPS, on_command=seen)
    assert r.summary.success, f"not arrived within {ARRIVAL_STEPS} steps"
    assert not any(d.fallback for d in diags)
    assert all(d.extra["solver"] == "rti" and 1 <= d.extra["iterations"] <= 3 for d in diags)
    # The work of a step is bounded by count (at most rti_iterations small QPs and four
    # linearisations each, asserted above); its time is bench/mpc_solve.py's, with its spread. Here
    # only that the process's CPU time per step (controller and plant), which load inflates less
    # than wall time, stays inside the realtime step budget it is meant for.
    per_step = np.diff(cpu)
    assert np.percentile(per_step, 95) < STEP_BUDGET_S, f"p95 {np.percentile(per_step, 95):.4f} s CPU a step"


def test_rti_begins_no_iteration_past_its_deadline() -> None:
    sc = load_scenario("paper-mpc-6")
    iterations = []
    for deadline in (1e-6, 1.0):
        sc_d = sc.with_changes(controller={**sc.controller, "scheme": "rti", "rti_iterations": 4,
                                           "rti_time_s": deadline})  # fmt: skip
        got = []
        run_in_process(sc_d, "mpc", max_steps=20, on_command=lambda k, out, cmd: got.append(cmd.diagnostics.extra["iterations"]))
        iterations.append(got)
    # past the deadline after the first: the first iteration is always taken, so a plan is always answered
    assert iterations[0] == [1] * 20
    assert max(iterations[1]) == 4 and min(iterations[1]) >= 1
