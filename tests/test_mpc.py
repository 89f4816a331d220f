"""The MPC controller in closed loop with the real plant FMU, its voltage bounds, model mismatch,
solver failures, the paper's hard-aligned formulation and its settings."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controller_service.base import Observation
from controller_service.mpc import MPCController, MPCSettings
from controller_service.mpc.problem import detour
from controller_service.nominal import NominalModel
from controller_service.registry import create
from twin.inprocess import run_in_process
from nanowire_core.scenario import load_scenario

UM = 1e-6


def closed_loop(scenario, max_steps: int | None = None) -> dict:
    """Plant FMU and MPC (``run_in_process``) until every wire is within tolerance at one step.

    Every command of every step is checked as it comes: finite, one voltage per electrode, within
    +-u_bound; a violation fails the calling test at that step.
    """
    m, ub = scenario.n_electrodes, scenario.device.u_bound_V
    statuses: dict[str, int] = {}
    u_max = [0.0]

    def check(k, outputs, cmd) -> None:
        u = np.asarray(cmd.u_V, dtype=float)
        assert u.shape == (m,), f"step {k}: {u.shape} voltages for {m} electrodes"
        assert np.all(np.isfinite(u)), f"step {k}: non-finite command {u}"
        assert np.max(np.abs(u)) <= ub, f"step {k}: |u| = {np.max(np.abs(u))} V > {ub} V"
        u_max[0] = max(u_max[0], float(np.max(np.abs(u))))
        statuses[cmd.diagnostics.status] = statuses.get(cmd.diagnostics.status, 0) + 1

    r = run_in_process(scenario, MPCController(), max_steps=max_steps, on_command=check)
    assert not r.rejected, r.rejected[:3]
    err = np.asarray(r.summary.final_error_um)
    return {
        "steps": r.summary.steps,
        "arrived": bool(r.summary.success),
        "errors_um": np.round(err, 2).tolist(),
        "u_max": u_max[0],
        "statuses": statuses,
    }


def figures(r: dict) -> str:
    return (f"{'arrived' if r['arrived'] else 'NOT arrived'} after {r['steps']} steps, final "
            f"errors {r['errors_um']} um, statuses {r['statuses']}")


def with_zeta_factor(scenario, factor: float):
    """The scenario with the plant's zeta_par and zeta_perp scaled; [nominal] keeps the old ones."""
    wires = [dataclasses.asdict(w) for w in scenario.wires]
    nominal = {
        "zeta_par_V": [w["zeta_par_V"] for w in wires],
        "zeta_perp_V": [w["zeta_perp_V"] for w in wires],
    }
    for w in wires:
        w["zeta_par_V"] *= factor
        w["zeta_perp_V"] *= factor
    return scenario.with_changes(wires=wires, nominal=nominal)


# ---- closed loop with the real FMU ----------------------------------------------------------


def test_registry_creates_the_mpc():
    assert isinstance(create("mpc"), MPCController)


def test_one_wire_reaches_tolerance():
    s = load_scenario("one-wire")
    r = closed_loop(s)
    # the wire moves about 58 um at up to ~8 um/s: some 70 steps; 150 would be a regression
    assert r["arrived"] and r["steps"] <= 150, figures(r)
    assert max(r["errors_um"]) <= s.run.tolerance_um, figures(r)
    assert r["u_max"] > 0.5 * s.device.u_bound_V, f"the MPC hardly used its voltage range: {r}"


def test_four_wires_reach_tolerance():
    s = load_scenario("paper-mpc-4")
    r = closed_loop(s)
    # measured about 600 steps (the paper: 236 with its own, unknown, positions)
    assert r["arrived"] and r["steps"] <= 900, figures(r)
    assert max(r["errors_um"]) <= s.run.tolerance_um, figures(r)


@pytest.mark.parametrize("factor", [0.85, 1.15])
def test_model_mismatch_zeta_off_by_15_percent(factor):
    """The plant's zetas are 0.85x / 1.15x what the controller believes: it still converges."""
    s = with_zeta_factor(load_scenario("paper-mpc-4"), factor)
    truth = s.plant_parameters(nominal=False)["zeta_par"]
    believed = s.plant_parameters(nominal=True)["zeta_par"]
    assert np.allclose(truth, factor * believed)
    r = closed_loop(s)
    assert r["arrived"], f"zeta x {factor}: {figures(r)}"
    assert max(r["errors_um"]) <= s.run.tolerance_um, f"zeta x {factor}: {figures(r)}"


# ---- the command is always safe ---------------------------------------------------------------


def first_observation(s) -> Observation:
    x0 = s.initial_state()
    n = s.n_wires
    return Observation(0, 0.0, x0[:n], x0[n : 2 * n], x0[2 * n :])


def test_solver_exceptions_never_leave_step():
    s = load_scenario("paper-mpc-4")
    ctrl = MPCController()
    ctrl.reset(s)
    obs = first_observation(s)
    good = ctrl.step(obs)
    assert good.diagnostics.status == "ok" or "not converged" in good.diagnostics.status
    assert np.any(good.u_V != 0)

    def broken(*args, **kwargs):
        raise RuntimeError("solver exploded")

    real = ctrl.problem.solve
    ctrl.problem.solve = broken
    bad = ctrl.step(obs)  # must not raise
    ub = s.device.u_bound_V
    assert "failed" in bad.diagnostics.status and "solver exploded" in bad.diagnostics.status
    assert "previous plan" in bad.diagnostics.status  # the last plan's next voltages
    assert np.all(np.abs(bad.u_V) <= ub) and np.all(np.isfinite(bad.u_V))
    ctrl.reset(s)  # no plan yet: zero volts
    ctrl.problem.solve = broken
    zero = ctrl.step(obs)
    assert "zero volts" in zero.diagnostics.status and np.all(zero.u_V == 0)
    ctrl.problem.solve = real
    again = ctrl.step(obs)
    assert "failed" not in again.diagnostics.status and np.any(again.u_V != 0)


def test_non_finite_solution_and_observation_give_safe_commands():
    s = load_scenario("paper-mpc-4")
    ctrl = MPCController()
    ctrl.reset(s)
    obs = first_observation(s)
    real = ctrl.problem.solve

    def nan_solution(*args, **kwargs):
        r = real(*args, **kwargs)
        r["w"] = np.full_like(r["w"], np.nan)
        return r

    ctrl.problem.solve = nan_solution
    cmd = ctrl.step(obs)
    assert "non-finite" in cmd.diagnostics.status
    assert np.all(cmd.u_V == 0) and cmd.diagnostics.cost is None
    ctrl.problem.solve = real
    bad_obs = dataclasses.replace(obs, x_m=np.full(s.n_wires, np.nan))
    cmd = ctrl.step(bad_obs)
    assert "failed" in cmd.diagnostics.status and np.all(np.isfinite(cmd.u_V))
    assert np.all(np.abs(cmd.u_V) <= s.device.u_bound_V)


def test_voltages_beyond_the_bound_are_clipped():
    """The last line of defence: a solution outside the box is clipped to +-u_bound."""
    s = load_scenario("paper-mpc-4")
    ctrl = MPCController()
    ctrl.reset(s)
    real = ctrl.problem.solve
    m = s.n_electrodes

    def overshoot(*args, **kwargs):
        r = real(*args, **kwargs)
        r["w"][:m] = np.linspace(-3.0, 3.0, m)  # U_0 in units of u_bound
        return r

    ctrl.problem.solve = overshoot
    cmd = ctrl.step(first_observation(s))
    ub = s.device.u_bound_V
    assert np.max(np.abs(cmd.u_V)) == ub
    assert cmd.u_V[0] == -ub and cmd.u_V[-1] == ub


# ---- formulations and settings ----------------------------------------------------------------


def test_paper_formulation_keeps_the_field_along_every_wire():
    """heading_model "ac", four wires on six electrodes: hard alignment, E_perp = 0 at each wire."""
    s = load_scenario("paper-mpc-4").with_changes(controller={"heading_model": "ac"})
    ctrl = MPCController()
    ctrl.reset(s)
    assert ctrl.problem.hard
    model = NominalModel(s)
    obs = first_observation(s)
    cmd = ctrl.step(obs)
    G = model.gains(obs.positions)  # (n, 2, m)
    E = G @ cmd.u_V
    along = np.cos(obs.theta_rad) * E[:, 0] + np.sin(obs.theta_rad) * E[:, 1]
    across = np.cos(obs.theta_rad) * E[:, 1] - np.sin(obs.theta_rad) * E[:, 0]
    assert np.max(np.abs(along)) > 1e4, f"no field along the wires: {along}"
    assert np.all(np.abs(across) <= 1e-3 * np.max(np.abs(along))), (along, across)


def test_six_wires_relax_the_alignment():
    """As many wires as electrodes: hard alignment would leave u = 0, so it is soft."""
    s = load_scenario("paper-mpc-6")
    with pytest.raises(ValueError, match="only zero voltages"):
        MPCController().reset(s.with_changes(controller={"heading_model": "ac",
                                                         "alignment": "hard"}))
    ctrl = MPCController()
    ctrl.reset(s.with_changes(controller={"heading_model": "ac"}))  # auto: soft here
    assert not ctrl.problem.hard
    cmd = ctrl.step(first_observation(s))
    assert np.max(np.abs(cmd.u_V)) > 10.0, cmd.u_V


def test_settings_are_validated():
    base = {"name": "mpc"}
    assert MPCSettings.from_controller(base) == MPCSettings()
    for bad, match in [
        ({"horizn": 5}, "unknown MPC setting"),
        ({"horizon": 0}, ">= 1"),
        ({"horizon": 2.5}, "integer"),
        ({"r_voltage": -1.0}, ">= 0"),
        ({"solver": "magic"}, "one of"),
        ({"heading_model": "full", "alignment": "hard"}, None),
    ]:
        settings = {**base, **bad}
        if match is None:  # valid settings, impossible problem
            s = load_scenario("paper-mpc-4").with_changes(controller=bad)
            with pytest.raises(ValueError, match="needs heading_model"):
                MPCController().reset(s)
        else:
            with pytest.raises(ValueError, match=match):
                MPCSettings.from_controller(settings)


def test_automatic_substeps_follow_the_voltage_bound():
    """RK4 on the stiff headings: more substeps when the voltage bound, hence |E|^2, grows."""
    s = load_scenario("one-wire")
    low = MPCController()
    low.reset(s)
    high = MPCController()
    high.reset(s.with_changes(device={"u_bound_V": 500.0}))
    assert low.problem.substeps == 2
    assert high.problem.substeps > 2 * low.problem.substeps
    stiffness = NominalModel(s).heading_stiffness()
    assert stiffness * s.run.dt_s / low.problem.substeps <= 2.785  # RK4's stability bound


def test_separation_parameters_keep_the_start_feasible_and_take_the_nearest_pairs():
    from controller_service.mpc import pair_slots, separation_parameters

    rng = np.random.default_rng(5)
    for n in (2, 5, 9, 16):
        pos = rng.uniform(0, 300, (n, 2))
        targets = rng.uniform(0, 300, (n, 2))
        lengths = rng.uniform(5, 15, n)
        slots = pair_slots(n)
        Ax, Ay, R = separation_parameters(pos, targets, lengths, 1.5, slots)
        assert Ax.shape == Ay.shape == (slots, n) and R.shape == (slots,)
        first, second = np.argmax(Ax * Ax + Ay * Ay > 0, axis=1), n - 1 - np.argmax((Ax * Ax + Ay * Ay > 0)[:, ::-1], axis=1)
        rows = np.arange(slots)
        e = np.column_stack([Ax[rows, first], Ay[rows, first]])
        assert np.allclose(np.hypot(*e.T), 1.0) and np.allclose(Ax.sum(axis=1), 0) and np.allclose(Ay.sum(axis=1), 0)
        along_now = Ax @ pos[:, 0] + Ay @ pos[:, 1]  # the separation along e_ij: the distance now
        now = np.hypot(*(pos[first] - pos[second]).T)
        assert np.allclose(along_now, now)
        apart = np.hypot(*(targets[first] - targets[second]).T)
        assert np.all(R <= now + 1e-9) and np.all(R <= apart + 1e-9) and np.all(R >= 0)
        assert np.all(R <= 1.5 * np.maximum(lengths[first], lengths[second]) + 1e-9)
        i, j = np.triu_indices(n, 1)
        all_now = np.sort(np.hypot(*(pos[i] - pos[j]).T))
        assert np.allclose(np.sort(now), all_now[:slots])  # the nearest pairs have the slots


def _crossing(min_separation: float):
    """Two wires that swap places head-on: left alone, the MPC drives them 2.5 um past each other."""
    s = load_scenario("paper-mpc-4")
    wires = [dataclasses.replace(s.wires[0], x_um=100.0, y_um=150.0, target_x_um=200.0, target_y_um=150.0),
             dataclasses.replace(s.wires[1], x_um=200.0, y_um=150.0, target_x_um=100.0, target_y_um=150.0)]
    return s.with_changes(name="crossing", wires=[dataclasses.asdict(w) for w in wires],
                          controller={"name": "mpc", "min_separation": min_separation})  # fmt: skip


def _closest_approach_um(scenario) -> tuple[float, bool]:
    closest = []
    result = run_in_process(scenario, "mpc", on_step=lambda k, t, out, u: closest.append(
        float(np.hypot(out[0][0] - out[0][1], out[1][0] - out[1][1])) * 1e6))  # fmt: skip
    return min(closest), result.summary.success


def test_mpc_keeps_wires_that_swap_places_apart():
    length = _crossing(1.5).wires[0].length_um
    free, free_ok = _closest_approach_um(_crossing(0.0))
    kept, kept_ok = _closest_approach_um(_crossing(1.5))
    assert free_ok and kept_ok
    assert free < 1.5 * length, f"without the constraint the wires pass {free:.1f} um apart: no test"
    assert kept >= 0.98 * 1.5 * length, f"closest approach {kept:.2f} um with a separation of {1.5 * length} um"


def _summed_detour(positions_um: np.ndarray, targets_um: np.ndarray, n: int, power: int = 1) -> float:
    """The wires' detours (to a power) summed over the steps between positions (steps, 2n)."""
    return sum(float((detour(a, b, targets_um, n) ** power).sum()) for a, b in zip(positions_um[:-1], positions_um[1:]))


def test_a_detour_weight_shortens_the_detours():
    """``w_detour`` weighs what each wire's steps spend not approaching its target. In closed loop
    (the RTI) over the first 100 steps of paper-mpc-4 the wires' summed detour falls by 15 % or
    more (0.73 of it when written); the full solve's first plan, from the same start, has less
    summed squared detour over its horizon (0.59 of it when written), the solve converged."""
    s = load_scenario("paper-mpc-4")
    n, T = s.n_wires, s.targets_m() / UM
    targets = np.concatenate([T[:, 0], T[:, 1]])
    closed, planned = {}, {}
    for w in (0.0, 100.0):
        sc = s.with_changes(controller={**s.controller, "scheme": "rti", "w_detour": w, "compile": False,
                                        "rti_time_s": 1.0})  # fmt: skip
        P = run_in_process(sc, "mpc", max_steps=100).states[:, : 2 * n] / UM
        closed[w] = _summed_detour(P, targets, n)
        ctrl = MPCController()
        ctrl.reset(s.with_changes(controller={**s.controller, "scheme": "full", "w_detour": w, "compile": False}))
        got, solve = {}, ctrl.problem.solve
        ctrl.problem.solve = lambda *a: got.setdefault("r", solve(*a))
        obs = first_observation(s)
        ctrl.step(obs)
        X = ctrl.problem.split(got["r"]["w"])[2][:, : 2 * n]
        start = np.concatenate([obs.x_m, obs.y_m]) / UM
        planned[w] = _summed_detour(np.vstack([start, X]), targets, n, power=2)
        assert got["r"]["success"], got["r"]["status"]
    assert closed[100.0] < 0.85 * closed[0.0], closed
    assert planned[100.0] < 0.85 * planned[0.0], planned
