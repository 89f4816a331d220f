"""The fast MPC: the field model about the observed positions, the compiled NLP and its cache."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controller_service.base import Observation
from controller_service.mpc import MPCController
from controller_service.nominal import NominalModel
from nanowire_core.scenario import load_scenario

UM = 1e-6


def first_observation(scenario) -> Observation:
    n = scenario.n_wires
    x = scenario.initial_state()
    return Observation(0, 0.0, x[:n], x[n : 2 * n], x[2 * n :])


def random_positions(model: NominalModel, rng, count: int) -> np.ndarray:
    x0, x1, y0, y1 = model.bounds
    return np.column_stack([rng.uniform(x0, x1, count), rng.uniform(y0, y1, count)])


def test_gains_with_gradients_match_finite_differences():
    model = NominalModel(load_scenario("paper-mpc-6"))
    rng = np.random.default_rng(3)
    pos = random_positions(model, rng, model.n_wires)
    B, Bx, By = model.gains_with_gradients(pos)
    assert np.array_equal(B, model.gains(pos))
    h = 1e-8  # m: central differences, the field varies over tens of um
    for k, grad in ((0, Bx), (1, By)):
        d = np.zeros_like(pos)
        d[:, k] = h
        fd = (model.gains(pos + d) - model.gains(pos - d)) / (2 * h)
        assert np.max(np.abs(fd - grad)) <= 1e-5 * np.max(np.abs(grad)), k


def test_linear_field_model_is_closer_than_frozen_over_a_horizon():
    """A wire moves about 1 um per step: over 5 steps the first-order field is within 1 % of the
    exact one, an order better than holding B at the observed position."""
    model = NominalModel(load_scenario("paper-mpc-6"))
    rng = np.random.default_rng(5)
    n, m = model.n_wires, model.n_electrodes
    lin, frozen = [], []
    for _ in range(40):
        pos = random_positions(model, rng, n)
        move = rng.normal(size=(n, 2))
        move *= 5 * UM / np.linalg.norm(move, axis=1, keepdims=True)
        u = rng.uniform(-1, 1, m) * model.u_bound
        B, Bx, By = model.gains_with_gradients(pos)
        exact = model.gains(pos + move) @ u
        first = (B + Bx * move[:, :1, None] + By * move[:, 1:, None]) @ u
        scale = np.linalg.norm(exact, axis=1)
        lin.append(np.linalg.norm(first - exact, axis=1) / scale)
        frozen.append(np.linalg.norm(B @ u - exact, axis=1) / scale)
    lin, frozen = np.concatenate(lin), np.concatenate(frozen)
    assert np.median(lin) < 0.01, np.median(lin)
    assert np.median(lin) < 0.1 * np.median(frozen), (np.median(lin), np.median(frozen))


# The interpreted solver's cold first solve is 3-5 times the compiled one's: on a loaded machine
# it may pass the 1 s solve limit, which is not what these tests are about (beside three other
# test workers even the compiled one did: a fallback's zero volts instead of the answer).
INTERPRETED_TIME = {"max_solve_time_s": 30.0}


@pytest.mark.parametrize("field_model", ["linear", "frozen", "exact"])
def test_compiled_solver_gives_the_interpreted_answer(field_model):
    # the shared cache, built once a structure: in caches of their own the three field models and
    # the test beside them compiled side by side, and at a load of 25 one compile took past the
    # compiler's 600 s limit (test_one_library_per_structure builds in a fresh cache)
    s = load_scenario("paper-mpc-4")
    out = {}
    for compile_ in (True, False):
        ctrl = MPCController()
        ctrl.reset(s.with_changes(controller={"name": "mpc", "field_model": field_model, "compile": compile_,
                                              **INTERPRETED_TIME}))  # fmt: skip
        assert ctrl.problem.compiled == ("yes" if compile_ else "no (compile = false)")
        cmd = ctrl.step(first_observation(s))
        assert cmd.diagnostics.status == "ok", (compile_, cmd.diagnostics.status)
        out[compile_] = np.asarray(cmd.u_V)
    assert np.max(np.abs(out[True] - out[False])) <= 1e-6 * s.device.u_bound_V, out


def test_one_library_per_structure(tmp_path, monkeypatch):
    """Wire parameters, poses and targets are parameters of the NLP: a scenario that differs only in
    them loads the same compiled libraries (the free problem's and the one that keeps wires apart);
    another wire count builds its own."""
    monkeypatch.setenv("NANOWIRE_TWIN_CACHE", str(tmp_path))
    four = load_scenario("paper-mpc-4")  # two and three of its wires: the smallest structures that keep wires apart
    s = four.with_changes(wires=[dataclasses.asdict(w) for w in four.wires[:2]])
    wires = [{"zeta_par_V": 1.3 * w.zeta_par_V, "epsilon": 0.9 * w.epsilon} for w in s.wires]
    other = s.with_changes(wires=[{**dataclasses.asdict(w), **c} for w, c in zip(s.wires, wires)])
    for scenario in (s, other):
        ctrl = MPCController()
        ctrl.reset(scenario)
        assert ctrl.problem.compiled == ctrl.apart.compiled == "yes"
        assert np.all(np.isfinite(ctrl.step(first_observation(scenario)).u_V))
    libraries = sorted((tmp_path / "nlp").glob("*.so"))
    assert len(libraries) == 2, libraries
    ctrl = MPCController()
    ctrl.reset(four.with_changes(wires=[dataclasses.asdict(w) for w in four.wires[:3]]))
    assert len(sorted((tmp_path / "nlp").glob("*.so"))) == 4


def test_without_a_compiler_the_interpreted_solver_steps(tmp_path, monkeypatch):
    monkeypatch.setenv("NANOWIRE_TWIN_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    s = load_scenario("paper-mpc-4").with_changes(controller=INTERPRETED_TIME)
    ctrl = MPCController()
    ctrl.reset(s)
    assert ctrl.problem.compiled.startswith("no: ") and "no-such-compiler" in ctrl.problem.compiled
    cmd = ctrl.step(first_observation(s))
    assert cmd.diagnostics.status == "ok" and np.all(np.isfinite(cmd.u_V))
    assert not list((tmp_path / "nlp").glob("*.so"))


def test_velocity_gains_give_the_models_velocities():
    model = NominalModel(load_scenario("paper-mpc-6"))
    rng = np.random.default_rng(8)
    n, m = model.n_wires, model.n_electrodes
    pos = random_positions(model, rng, n)
    theta = rng.uniform(-np.pi, np.pi, n)
    u = rng.uniform(-1, 1, m) * model.u_bound
    v = model.velocity_gains(pos, theta) @ u  # (n, 2)
    vx, vy = model.velocities(np.concatenate([pos[:, 0], pos[:, 1]]), theta, u)
    expected = np.column_stack([np.asarray(vx).ravel(), np.asarray(vy).ravel()])
    assert np.allclose(v, expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())


def test_an_unusable_cache_falls_back_to_the_interpreted_solver(tmp_path, monkeypatch):
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("")
    monkeypatch.setenv("NANOWIRE_TWIN_CACHE", str(blocker / "cache"))
    s = load_scenario("paper-mpc-4").with_changes(controller=INTERPRETED_TIME)
    ctrl = MPCController()
    ctrl.reset(s)
    assert ctrl.problem.compiled.startswith("no: "), ctrl.problem.compiled
    assert ctrl.step(first_observation(s)).diagnostics.status == "ok"


def test_settings_that_cannot_hold_together_are_found_before_a_run():
    s = load_scenario("paper-mpc-4")
    with pytest.raises(ValueError, match="needs heading_model"):
        MPCController.check_settings(s.with_changes(controller={"alignment": "hard"}))
    MPCController.check_settings(s.with_changes(controller={"alignment": "hard", "heading_model": "ac"}))
    six = load_scenario("paper-mpc-6")
    with pytest.raises(ValueError, match="only zero voltages"):
        MPCController.check_settings(six.with_changes(controller={"alignment": "hard", "heading_model": "ac"}))
