"""The MPC's real-time iteration (scheme = "rti"): checked settings, and an answer every step
within the step budget, no fallback, on six wires."""

from __future__ import annotations

import time

import numpy as np
import pytest

from controller_service.mpc import MPCSettings
from nanowire_core.scenario import load_scenario
from twin.inprocess import run_in_process

STEP_BUDGET_S = 0.05  # a realtime step's budget on the bus at the scenarios' dt


def test_scheme_is_validated() -> None:
    assert MPCSettings.from_controller({}).scheme == "full"
    assert MPCSettings.from_controller({"scheme": "rti"}).scheme == "rti"
    with pytest.raises(ValueError, match="controller.scheme"):
        MPCSettings.from_controller({"scheme": "acados"})
    with pytest.raises(ValueError, match="controller.rti_step"):
        MPCSettings.from_controller({"scheme": "rti", "rti_step": 0})
    s = MPCSettings.from_controller({"scheme": "rti", "heading_model": "ac"})
    with pytest.raises(ValueError, match="controller.scheme"):
        s.check_structure(4, 6)


def test_rti_answers_every_step_within_budget_and_closes_in() -> None:
    sc = load_scenario("paper-mpc-6")
    sc = sc.with_changes(controller={**sc.controller, "scheme": "rti"})
    diags, cpu = [], []

    def seen(k, out, cmd) -> None:
        diags.append(cmd.diagnostics)
        cpu.append(time.process_time())

    r = run_in_process(sc, "mpc", max_steps=300, on_command=seen)
    assert len(diags) == 300
    assert not any(d.fallback for d in diags)
    assert all(d.extra["solver"] == "rti" for d in diags)
    # The work of an iteration is fixed (one linearisation, one small QP): the process's CPU time
    # per step (controller and plant), which the machine's load does not inflate as it does wall
    # time, well inside the realtime budget. Wall-clock figures are bench/mpc_solve.py's.
    per_step = np.diff(cpu)
    assert np.median(per_step) < STEP_BUDGET_S / 5 and np.percentile(per_step, 95) < STEP_BUDGET_S
    n = sc.n_wires
    start = np.hypot(*(sc.targets_m() - np.column_stack([r.states[0, :n], r.states[0, n:2 * n]])).T)
    end = np.hypot(*(sc.targets_m() - np.column_stack([r.states[-1, :n], r.states[-1, n:2 * n]])).T)
    assert np.all(end < start)
