"""The supervised worker with real processes: what crosses its pipe, what a replacement costs a
lockstep run, and the fallback flag when a controller's own solver process dies."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from controller_service.base import Observation
from controller_service.mpc import MPCController
from controller_service.worker import SupervisedController
from nanowire_core.scenario import load_scenario


def first_observation(s, step: int = 0) -> Observation:
    x0 = s.initial_state()
    n = s.n_wires
    return Observation(step, step * s.run.dt_s, x0[:n], x0[n : 2 * n], x0[2 * n :])


def children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()
    return [int(p) for p in out]


@pytest.fixture
def supervised():
    made = []

    def make(name: str, scenario, **kwargs) -> SupervisedController:
        w = SupervisedController(name, **kwargs)
        made.append(w)
        w.reset(scenario)
        return w

    yield make
    for w in made:
        w.close()


def test_the_whole_command_crosses_the_pipe_its_diagnostics_extra_included(supervised):
    s = load_scenario("one-wire")
    obs = first_observation(s)
    inline = MPCController()
    inline.reset(s)
    expected = inline.step(obs)
    result = supervised("mpc", s).step(obs, 30.0)
    assert not result.fallback
    cmd = result.command
    assert np.array_equal(cmd.u_V, expected.u_V) and cmd.ac_scale == expected.ac_scale
    assert np.array_equal(cmd.plan_u_V, expected.plan_u_V)
    assert cmd.diagnostics.status == expected.diagnostics.status
    assert cmd.diagnostics.extra == expected.diagnostics.extra
    assert {"solver", "compiled", "apart", "iterations"} <= set(cmd.diagnostics.extra)


@pytest.mark.parametrize("fault", ["SIGKILL", "SIGSTOP"])
def test_in_lockstep_the_steps_after_a_replacement_wait_for_the_fresh_worker(supervised, fault):
    """The step that finds the worker dead or stuck falls back within its budget; the next waits
    for the fresh worker's reset and is the controller's answer, never "resetting; zero volts"."""
    s = load_scenario("one-wire")
    w = supervised("independent", s)
    budget = 0.5
    assert not w.step(first_observation(s, 0), budget).fallback
    worker = w._proc.pid
    os.kill(worker, getattr(signal, fault))
    results, t0 = [], time.monotonic()
    for k in range(1, 40):
        results.append(w.step(first_observation(s, k), budget))
        if w.restarts and not results[-1].fallback:
            break
    assert w.restarts == 1 and w._proc.pid != worker
    statuses = [r.command.diagnostics.status for r in results]
    (replaced,) = [i for i, s in enumerate(statuses) if "replaced" in s]
    assert all(r.fallback and r.command.diagnostics.status.startswith("fallback:") for r in results[: replaced + 1])
    # before the replacement: one fallback per budget, at most four budgets (2 s) of them
    assert replaced <= (0 if fault == "SIGKILL" else 2.0 / budget + 1), statuses
    # after it: the fresh worker's answer (on a loaded machine a rare overrun of its budget first)
    after = results[replaced + 1 :]
    assert not any("resetting" in s for s in statuses), statuses
    assert len(after) <= 2 and not after[-1].fallback and after[-1].command.diagnostics.status == "ok", statuses
    assert time.monotonic() - t0 < 60


def test_a_replacement_that_cannot_reset_is_a_fallback_that_says_so(supervised):
    s = load_scenario("one-wire")
    w = supervised("independent", s)
    w.step(first_observation(s, 0), 0.5)
    w._scenario = {"device": "not a table"}  # what the fresh worker will be reset with
    os.kill(w._proc.pid, signal.SIGKILL)
    assert "replaced" in w.step(first_observation(s, 1), 0.5).command.diagnostics.status
    r = w.step(first_observation(s, 2), 0.5)
    assert r.fallback and "could not reset" in r.command.diagnostics.status, r.command.diagnostics.status


def test_in_realtime_the_steps_after_a_replacement_fall_back_at_once(supervised):
    s = load_scenario("one-wire").with_changes(run={"mode": "realtime"})
    w = supervised("independent", s)
    w.step(first_observation(s, 0), 0.5)
    os.kill(w._proc.pid, signal.SIGKILL)
    replaced = w.step(first_observation(s, 1), 0.5)
    assert replaced.fallback and "replaced" in replaced.command.diagnostics.status
    # a budget far longer than a fresh worker's reset: a step that waited for the reset would be
    # answered, one that waited for its budget would take a minute
    t = time.monotonic()
    resetting = w.step(first_observation(s, 2), 60.0)
    assert resetting.fallback and "resetting" in resetting.command.diagnostics.status, "it waited for the reset"
    assert time.monotonic() - t < 30, "the realtime clock does not wait out the step's budget"


def _kill(pid: int) -> None:
    os.kill(pid, signal.SIGKILL)
    time.sleep(0.2)  # until it is gone and its end of the pipe closed


IN_PROCESS_SOLVER_KILLED = """
import os, signal, sys, time
from controller_service.mpc import MPCController
from nanowire_core.scenario import load_scenario
sys.path.insert(0, "tests")
from test_worker import first_observation
s = load_scenario("one-wire")
ctrl = MPCController()
ctrl.reset(s)
assert not ctrl.step(first_observation(s, 0)).diagnostics.fallback
os.kill(ctrl.problem._child.pid, signal.SIGKILL)  # the forked process that runs the solver
time.sleep(0.2)
d = ctrl.step(first_observation(s, 1)).diagnostics
assert d.fallback and d.status.startswith("fallback:") and "died" in d.status, d.status
again = ctrl.step(first_observation(s, 2)).diagnostics
assert not again.fallback and again.status == "ok", "a fresh solver process answers the next step"
print("fallback, then a fresh solver")
"""


def test_a_dead_solver_process_is_a_fallback_in_process_and_through_the_worker(supervised):
    # In process, in an interpreter of its own: a child forked from a test worker and killed from
    # outside took the worker down with it in some runs of the parallel suite (as in test_worker_forked).
    res = subprocess.run([sys.executable, "-c", IN_PROCESS_SOLVER_KILLED], capture_output=True, text=True,
                         timeout=300, cwd=Path(__file__).resolve().parent.parent)  # fmt: skip
    assert res.returncode == 0 and "fallback, then a fresh solver" in res.stdout, res.stdout + res.stderr
    s = load_scenario("one-wire")

    w = supervised("mpc", s)
    assert not w.step(first_observation(s, 0), 30.0).fallback
    (solver,) = children(w._proc.pid)
    _kill(solver)
    r = w.step(first_observation(s, 1), 30.0)
    assert r.fallback and "died" in r.command.diagnostics.status, r.command.diagnostics.status
    assert not w.step(first_observation(s, 2), 30.0).fallback


def test_a_controllers_own_fallback_is_a_fallback_in_its_diagnostics_message():
    """What the service puts on the bus and an in-process run records, from the same command."""
    import json

    from controller_service.base import Command, Diagnostics
    from controller_service.diagnostics import diagnostics_payload

    own = Command(np.zeros(6), 1.0, Diagnostics(status="fallback: failed: the solver died; zero volts", fallback=True))
    assert json.loads(diagnostics_payload("mpc", 3, own))["fallback"] is True
    answer = Command(np.zeros(6), 1.0, Diagnostics(status="ok"))
    assert json.loads(diagnostics_payload("mpc", 3, answer))["fallback"] is False
