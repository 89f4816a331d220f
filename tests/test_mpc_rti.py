"""The MPC's real-time iteration (scheme = "rti"): checked settings, its exact Hessian against
finite differences, and on six wires an answer every step within the step budget, no fallback,
arriving."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from controller_service.mpc import MPCController, MPCSettings, RTIProblem, separation_parameters
from controller_service.mpc.problem import DETOUR_SMOOTHING_UM, UM, detour
from controller_service.nominal import NominalModel
from nanowire_core.scenario import load_scenario
from test_mpc import first_observation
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
    with pytest.raises(ValueError, match="controller.rti_tol"):
        MPCSettings.from_controller({"scheme": "rti", "rti_tol": 0})
    with pytest.raises(ValueError, match="controller.rti_moves"):
        MPCSettings.from_controller({"scheme": "rti", "rti_moves": 6})
    s = MPCSettings.from_controller({"scheme": "rti", "heading_model": "ac"})
    with pytest.raises(ValueError, match="controller.scheme"):
        s.check_structure(4, 6)


def _kept_apart_problem(settings: dict, monkeypatch) -> tuple[RTIProblem, np.ndarray]:
    """paper-mpc-4's RTI problem with its pairs kept apart (interpreted) and its parameters at the
    third step of a run with these settings."""
    sc = load_scenario("paper-mpc-4")
    sc = sc.with_changes(controller={**sc.controller, **settings})
    seen = []
    solve = RTIProblem.solve
    monkeypatch.setattr(RTIProblem, "solve", lambda pr, w0, p, *rest: seen.append(np.array(p)) or solve(pr, w0, p, *rest))
    run_in_process(sc, "mpc", max_steps=3)
    pr = RTIProblem(NominalModel(sc), MPCSettings.from_controller(settings), separation=True)
    p = seen[-1]
    x0 = p[: 2 * pr.n].reshape(2, pr.n).T  # the observed positions, um
    Ax, Ay, R = separation_parameters(x0, sc.targets_m() / UM, np.array([w.length_um for w in sc.wires]), 1.5, pr.P)
    return pr, np.concatenate([p, Ax.ravel(order="F"), Ay.ravel(order="F"), R])


@pytest.mark.parametrize("heading_model, moves", [("full", 0), ("ac", 0), ("full", 3)])
def test_exact_hessian_is_the_lagrangians(heading_model: str, moves: int, monkeypatch) -> None:
    """J'J plus the curvature put together from the wires' small Hessians is the Hessian of half
    the cost plus the pair rows' multipliers times the rows (alignment weighed, pairs kept apart),
    by central differences of its gradient, in the QP's voltages (a block's with move blocking);
    Gauss-Newton's J'J alone is far from it."""
    settings = {"scheme": "rti", "compile": False, "heading_model": heading_model, "w_alignment": 10.0,
                "alignment": "soft", "rti_iterations": 1, "rti_moves": moves}  # fmt: skip
    pr, p = _kept_apart_problem(settings, monkeypatch)
    rng = np.random.default_rng(5)
    U = rng.uniform(-0.8, 0.8, pr.blocks.count * pr.m)
    pr._nu = -rng.uniform(0.0, 50.0, pr.N * pr.P)  # CasADi's sign for rows at their lower bound

    def gradient(V: np.ndarray) -> np.ndarray:
        r, J, c, C = pr._linearised(V, p)[:4]
        return J.T @ r + C.T @ pr._nu

    h = 1e-6
    fd = np.array([(gradient(U + h * e) - gradient(U - h * e)) / (2 * h) for e in np.eye(U.size)])
    fd = 0.5 * (fd + fd.T)
    here = pr._linearised(U, p)
    J = here[1]
    assert np.linalg.norm(J.T @ J + pr._exact_curvature(*here[6:]) - fd) <= 1e-5 * np.linalg.norm(fd)
    assert np.linalg.norm(J.T @ J - fd) >= 0.1 * np.linalg.norm(fd)


def test_move_blocks_share_their_stages_columns(monkeypatch) -> None:
    """With move blocking the linearisation's derivatives in a block's voltages are the sums of its
    stages' columns of the unblocked one at the same plan, and a blocked plan shifted by a stage
    (the next step's warm start) is again a blocked plan."""
    settings = {"scheme": "rti", "compile": False}
    free, p = _kept_apart_problem(settings, monkeypatch)
    sc = load_scenario("paper-mpc-4")
    blocked = RTIProblem(NominalModel(sc), MPCSettings.from_controller({**settings, "rti_moves": 3}), separation=True)
    b, N, m = blocked.blocks, blocked.N, blocked.m
    assert (b.count, list(b.stage_block)) == (3, [0, 1, 2, 2, 2])
    T = np.zeros((N * m, b.count * m))  # every stage's voltages from the blocks'
    for j in range(N):
        T[j * m : (j + 1) * m, b.stage_block[j] * m : (b.stage_block[j] + 1) * m] = np.eye(m)
    v = np.random.default_rng(3).uniform(-0.8, 0.8, b.count * m)
    assert np.array_equal(b.expand(v), T @ v)
    one, other = free._linearised(T @ v, p), blocked._linearised(v, p)
    for k in (0, 2, 4, 5):  # residuals, pair rows, fields, states
        assert np.allclose(other[k], one[k], rtol=1e-12, atol=1e-12)
    for k in (1, 3, 6, 7):  # the derivatives of the residuals, the pair rows, the wires' (state, field)
        assert np.allclose(other[k], one[k] @ T, rtol=1e-10, atol=1e-10 * np.abs(one[k]).max())
    h = 1e-6  # and they are the derivatives: central differences in the blocks' voltages
    fd = np.array([(blocked._linearised(v + h * e, p)[0] - blocked._linearised(v - h * e, p)[0]) / (2 * h)
                   for e in np.eye(v.size)]).T  # fmt: skip
    assert np.allclose(other[1], fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
    U = (T @ v).reshape(N, m)
    shifted = np.vstack([U[1:], U[-1:]]).ravel()
    assert np.allclose(b.expand(b.project(shifted)), shifted)
    assert np.allclose(b.project(T @ v), v)


def test_expanded_functions_are_the_same_functions(monkeypatch) -> None:
    """With ``expand`` the linearisation and the trial are scalar expressions of the same
    functions: every output the same at a plan (pairs kept apart, the multipliers nonzero)."""
    settings = {"scheme": "rti", "compile": False, "rti_moves": 3}
    plain, p = _kept_apart_problem(settings, monkeypatch)
    sc = load_scenario("paper-mpc-4")
    expanded = RTIProblem(NominalModel(sc), MPCSettings.from_controller({**settings, "expand": True}), separation=True)
    assert expanded.linearise.is_a("SXFunction") and not plain.linearise.is_a("SXFunction")
    rng = np.random.default_rng(11)
    v = rng.uniform(-0.8, 0.8, plain.blocks.count * plain.m)
    plain._nu = expanded._nu = -rng.uniform(0.0, 50.0, plain.N * plain.P)
    for a, b in zip(plain._linearised(v, p), expanded._linearised(v, p), strict=True):
        assert a.shape == b.shape and np.allclose(a, b, rtol=1e-9, atol=1e-9 * max(np.abs(a).max(initial=0), 1))
    U = plain.blocks.expand(v)
    trial = [pr._trial_buffer.put("U", U).put("p", p).run("r")[0] for pr in (plain, expanded)]
    assert np.allclose(trial[0], trial[1], rtol=1e-9)


def test_pairs_out_of_reach_relax_the_qp_instead_of_stopping_it(monkeypatch) -> None:
    """Pairs the plan already brings nearer than they keep, by more than the trust region can
    mend: the QP is asked only not to bring them nearer, and still gives a step."""
    pr, p = _kept_apart_problem({"scheme": "rti", "compile": False}, monkeypatch)
    U = np.zeros(pr.N * pr.m)
    here = list(pr._linearised(U, p))
    here[2] = here[2] - 100.0  # every pair row far violated along the plan
    here = tuple(here)
    H, g = pr._model_hessian(here), here[1].T @ here[0]
    assert not pr._qp_once(U, here, H, g, 1e-3, here[2])[2]  # as asked, it has no answer
    d, _, status, ok = pr._qp_solve(U, here, H, g, 1e-3)
    assert ok and status == "ok, pair rows relaxed"
    assert np.all(here[3] @ d >= -1e-6) and np.abs(d).max() > 0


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
    limit = MPCSettings().rti_iterations
    assert all(d.extra["solver"] == "rti" and 1 <= d.extra["iterations"] <= limit for d in diags)
    # The work of a step is bounded by count (at most rti_iterations small QPs, a linearisation
    # and a Hessian each, asserted above); its time is bench/mpc_solve.py's, with its spread. Here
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


def test_rti_deadline_counts_from_the_controllers_step() -> None:
    """Time the controller spends before the solve (here a slow observer) is spent from the
    deadline: a step that reaches its solve past rti_time_s takes only the first iteration."""
    sc = load_scenario("paper-mpc-6")
    sc = sc.with_changes(controller={**sc.controller, "scheme": "rti", "rti_iterations": 4, "rti_time_s": 0.2})
    obs = first_observation(sc)
    iterations = {}
    for delay in (0.0, 0.3):
        ctrl = MPCController()
        ctrl.reset(sc)
        see = ctrl.observer.see
        ctrl.observer.see = lambda o, see=see, delay=delay: (time.sleep(delay), see(o))[1]
        iterations[delay] = [ctrl.step(obs).diagnostics.extra["iterations"] for _ in range(3)]
    assert iterations[0.3] == [1, 1, 1]
    assert max(iterations[0.0]) > 1


COORD = st.floats(-500, 500, allow_nan=False, allow_infinity=False)  # um


def _stacked(points: np.ndarray) -> np.ndarray:
    """(n, 2) positions as the state's [x_1..x_n, y_1..y_n]."""
    return np.concatenate([points[:, 0], points[:, 1]])


@settings(max_examples=200, deadline=None)
@given(arrays(float, (3, 3, 2), elements=COORD), st.floats(-1.0, 1.0))
def test_detour_is_the_step_not_spent_approaching(points, along) -> None:
    """Three wires stepping anywhere: the detour is never below the smoothing. One stepping along
    the line to its target: none towards it (up to the smoothing), twice the step away from it."""
    starts, ends, targets = points
    got = detour(_stacked(starts), _stacked(ends), _stacked(targets), 3)
    assert np.all(got >= -DETOUR_SMOOTHING_UM)
    s, t = starts[:1], targets[:1]
    end = s + along * (t - s)
    step = float(np.hypot(*(end - s)[0]))
    want = 0.0 if along >= 0 else 2 * step
    got = float(detour(_stacked(s), _stacked(end), _stacked(t), 1)[0])
    assert abs(got - want) <= 2 * DETOUR_SMOOTHING_UM + 1e-9 * max(1.0, float(np.abs(points).max()))


@pytest.mark.parametrize("extra", [{}, {"rti_moves": 3, "w_alignment": 10.0, "alignment": "soft"},
                                   {"heading_model": "ac", "alignment": "soft", "w_alignment": 10.0}])
def test_detour_derivatives_are_the_linearisations(extra: dict, monkeypatch) -> None:
    """With ``w_detour`` (a residual not linear in the states) the condensed derivatives of the
    residuals are still theirs: central differences in the QP's voltages, pairs kept apart,
    free or blocked, with the alignment term, either heading model."""
    settings = {"scheme": "rti", "compile": False, **extra}
    pr, p = _kept_apart_problem({**settings, "w_detour": 10.0}, monkeypatch)
    plain, _ = _kept_apart_problem(settings, monkeypatch)
    v = np.random.default_rng(7).uniform(-0.8, 0.8, pr.blocks.count * pr.m)
    here = pr._linearised(v, p)
    assert here[0].size == plain._linearised(v, p)[0].size + pr.N * pr.n  # a detour a wire and stage
    h = 1e-6
    fd = np.array([(pr._linearised(v + h * e, p)[0] - pr._linearised(v - h * e, p)[0]) / (2 * h)
                   for e in np.eye(v.size)]).T  # fmt: skip
    assert np.allclose(here[1], fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
