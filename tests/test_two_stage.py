"""The two-stage open-loop ensemble controller (paper Section III-B) against its own model and the
real plant FMU.

Stage 1 is checked against an integration of the paper's discrete model (Eq. 7) written here from
``plant_fmu.physics``; stage 2 against the nominal field (``coupling.array_field_gain``) for the voltages it
commands; the closed co-simulation loop against the FMU built from the same physics.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from controller_service.base import Observation
from controller_service.registry import create
from controller_service.two_stage import TwoStageController
from nanowire_core.scenario import Scenario, load_scenario
from plant_fmu import coupling, physics
from twin.inprocess import run_in_process

UM = 1e-6
TWO_STAGE = [
    "paper-two-stage-3-k2500",
    "paper-two-stage-3-k800",
    "paper-two-stage-4-k800",
    "paper-two-stage-5-k3000",
]
PAPER_3_K2500_UM = 2.81  # the paper's max final error, three wires, k = 2500 (Fig. 4d)
ZETA_OFF = 1.15  # plant zeta 15 % above what the controller believes


def start_positions(scenario) -> np.ndarray:
    x0 = scenario.initial_state()
    n = scenario.n_wires
    return np.column_stack([x0[:n], x0[n : 2 * n]])


def stage1_model(scenario, e0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The paper's discrete model (Eq. 7) from the physics: C_k (2n x K, rows x_1, y_1, x_2, ...)
    and the end point p_0 + C_k E0, (n, 2)."""
    p = scenario.plant_parameters(nominal=True)
    n, dt = scenario.n_wires, scenario.run.dt_s
    theta0 = scenario.initial_state()[2 * n :]
    j = np.arange(len(e0), dtype=float)
    eps_fluid = physics.permittivity(p["relative_permittivity"])
    rows = []
    for i in range(n):
        rate = float(physics.ac_rotation_rate(p["epsilon"][i], p["omega_ac"], 1.0))
        th = theta0[i] + rate * j * dt
        vx, vy = physics.velocity(th, np.cos(th), np.sin(th), p["zeta_par"][i], p["zeta_perp"][i],
                                  eps_fluid, p["viscosity"])  # fmt: skip
        rows += [physics.as_array(vx) * dt, physics.as_array(vy) * dt]
    c_k = np.array(rows)
    return c_k, start_positions(scenario) + (c_k @ e0).reshape(n, 2)


def gain_function(scenario) -> ca.Function:
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    g = coupling.array_field_gain(x, y, **scenario.field_geometry(nominal=True))
    return ca.Function("B", [x, y], [g])


def mismatched(scenario, factor: float):
    """The plant's zeta_par and zeta_perp scaled by factor; the controller keeps the originals."""
    d = scenario.to_dict()
    nominal = {key: [w[key] for w in d["wires"]] for key in ("zeta_par_V", "zeta_perp_V")}
    wires = [
        dict(w, zeta_par_V=w["zeta_par_V"] * factor, zeta_perp_V=w["zeta_perp_V"] * factor)
        for w in d["wires"]
    ]
    return scenario.with_changes(wires=wires, nominal=nominal)


def cosimulate(scenario) -> dict:
    """Run the two-stage controller against the FMU for all max_steps (no stop on arrival).

    Returns the error history (steps + 1, n) in m, the commands, and the diagnostics.
    """
    ctrl = create("two-stage")
    commands, extras, statuses = [], [], []

    def seen(k, outputs, cmd) -> None:
        commands.append(np.array(cmd.u_V, dtype=float))
        extras.append(cmd.diagnostics.extra)
        statuses.append(cmd.diagnostics.status)

    r = run_in_process(scenario, ctrl, stop_on_success=False, on_command=seen)
    assert not r.rejected, r.rejected[:3]
    n, targets = scenario.n_wires, scenario.targets_m()
    errors = np.hypot(r.states[:, :n] - targets[:, 0], r.states[:, n : 2 * n] - targets[:, 1])
    return {
        "k": ctrl.settings.k,
        "errors": errors,
        "commands": np.array(commands),
        "extras": extras,
        "statuses": statuses,
    }


@pytest.fixture(scope="module")
def run_of():
    """Co-simulations shared by the tests below, each run once, by name."""
    done: dict[str, dict] = {}

    def get(key: str) -> dict:
        if key not in done:
            base = load_scenario("paper-two-stage-3-k2500")
            scenario = {
                "matched": base,
                "superposed": base.with_changes(device={"field": "superposition"}),
                "zeta-off": mismatched(base, ZETA_OFF),
                "zeta-off-observed": mismatched(base, ZETA_OFF).with_changes(
                    controller={"positions": "observed"}
                ),
                "five": load_scenario("paper-two-stage-5-k3000"),
            }[key]
            done[key] = cosimulate(scenario) | {"scenario": scenario}
        return done[key]

    return get


# --------------------------------------------------------------------------------------------
# (1) Stage 1 in its own model
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", TWO_STAGE)
@pytest.mark.parametrize("weighting", [0.0, 0.75])
def test_stage1_reaches_the_target_exactly_in_its_model(name, weighting):
    s = load_scenario(name).with_changes(controller={"voltage_weighting": weighting})
    ctrl = TwoStageController()
    ctrl.reset(s)
    plan = ctrl.plan
    assert plan.start == 0 and plan.steps == s.controller["k"] == len(plan.e0)
    assert plan.steps >= 4 * s.n_wires
    c_k, end = stage1_model(s, plan.e0)
    targets = s.targets_m()
    dp = targets - start_positions(s)
    move = np.linalg.norm(dp, axis=1)
    miss = np.linalg.norm(end - targets, axis=1)
    assert np.all(miss <= 1e-9 * move), f"the stage-1 model misses the targets by {miss / UM} um"
    # the controller's own desired trajectory ends there too, and its C_k is this one
    np.testing.assert_allclose(plan.trajectory[-1], targets, rtol=0, atol=1e-9 * move.max())
    np.testing.assert_allclose(plan.matrix, c_k, rtol=0, atol=1e-12 * np.abs(c_k).max())
    if weighting == 0.0:
        # the paper's plan: the Moore-Penrose (least-norm) solution of C_k E0 = dp
        least_norm = np.linalg.lstsq(c_k, dp.ravel(), rcond=None)[0]
        scale = np.abs(least_norm).max()
        np.testing.assert_allclose(plan.e0, least_norm, rtol=0, atol=1e-9 * scale)
    else:
        # the voltage-weighted plan solves the same equations with more field norm
        assert np.linalg.norm(plan.e0) > np.linalg.norm(np.linalg.pinv(c_k) @ dp.ravel())


def test_swapped_in_mid_run_plans_from_the_observed_state():
    s = load_scenario("paper-two-stage-3-k800")
    ctrl = TwoStageController()
    ctrl.reset(s)
    k = ctrl.settings.k
    n = s.n_wires
    pos = start_positions(s) + np.array([[5e-6, -3e-6]] * n)
    theta = np.array([0.3, -1.0, 2.0])
    cmd = ctrl.step(Observation(300, 30.0, pos[:, 0], pos[:, 1], theta))
    plan = ctrl.plan
    assert (plan.start, plan.steps) == (300, k - 300)
    np.testing.assert_allclose(plan.trajectory[0], pos, rtol=0, atol=1e-15)
    np.testing.assert_allclose(plan.headings[0], theta, rtol=0, atol=1e-15)
    np.testing.assert_allclose(plan.trajectory[-1], s.targets_m(), rtol=0, atol=1e-12)
    assert cmd.diagnostics.extra["plan_step"] == 0
    # the same step again gets the same command; after the plan, all electrodes are at zero
    assert ctrl.step(Observation(300, 30.0, pos[:, 0], pos[:, 1], theta)) is cmd
    late = ctrl.step(Observation(k + 5, (k + 5) * 0.1, pos[:, 0], pos[:, 1], theta))
    assert late.diagnostics.status == "hold" and not np.any(late.u_V)


# --------------------------------------------------------------------------------------------
# (2) Stage 2: direction conditions and bounds
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("key", ["matched", "five"])
def test_stage2_fields_point_along_the_headings_within_the_bounds(run_of, key):
    run = run_of(key)
    s = run["scenario"]
    n, m = s.n_wires, s.n_electrodes
    assert n < m
    gain = gain_function(s)
    bound = s.device.u_bound_V
    assert np.max(np.abs(run["commands"])) <= bound
    worst_dir, worst_mag, checked, exact = 0.0, 0.0, 0, 0
    for u, extra, status in zip(run["commands"], run["extras"], run["statuses"]):
        if extra.get("stage") != "track":
            continue
        at = zip(extra["at_x_m"], extra["at_y_m"])
        fields = np.array([np.asarray(gain(x, y)) @ u for x, y in at])
        th = np.asarray(extra["heading_rad"])
        along = np.cos(th) * fields[:, 0] + np.sin(th) * fields[:, 1]
        across = -np.sin(th) * fields[:, 0] + np.cos(th) * fields[:, 1]
        magnitude = np.hypot(fields[:, 0], fields[:, 1])
        worst_dir = max(worst_dir, float(np.max(np.abs(across) / magnitude)))
        checked += 1
        if n * 2 <= m and status == "ok":  # voltages to spare: the wanted magnitudes are met
            wanted = np.asarray(extra["wanted_V_per_m"])
            miss = np.max(np.abs(along - wanted)) / np.max(np.abs(wanted))
            worst_mag = max(worst_mag, float(miss))
            exact += 1
    assert checked == run["k"]
    assert worst_dir <= 1e-6, f"field across a wire up to {worst_dir:.2e} of its magnitude"
    if n * 2 <= m:
        assert exact > 0
        assert worst_mag <= 1e-6, f"unsaturated steps miss the wanted field by {worst_mag:.2e}"


# --------------------------------------------------------------------------------------------
# (3) Three wires reach their targets with the real plant
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("key", ["matched", "superposed"])
def test_three_wires_reach_tolerance_in_cosimulation(run_of, key):
    """paper-two-stage-3-k2500: all three within tolerance at one step during the plan, and after
    the k steps (the paper's measure) within tolerance. With the field of superposed disks (plant
    and controller alike, the model of the earlier versions) also within the paper's 2.81 um; the
    array solved together ends at about 3.1 um (README, Results)."""
    run = run_of(key)
    s = run["scenario"]
    k, tol = run["k"], s.tolerance_m
    within = np.all(run["errors"] <= tol, axis=1)
    assert within.any(), (
        f"never all within {s.run.tolerance_um} um; final {run['errors'][-1] / UM} um"
    )
    first = int(np.argmax(within))
    assert first <= k
    at_plan_end = run["errors"][k]
    bound = PAPER_3_K2500_UM * UM if key == "superposed" else tol
    assert np.max(at_plan_end) <= bound, (
        f"error at the end of the plan {at_plan_end / UM} um (paper: {PAPER_3_K2500_UM} um)"
    )
    # after the plan the electrodes are held at zero, and the wires stay where they are
    assert not np.any(run["commands"][k:])
    np.testing.assert_allclose(run["errors"][-1], at_plan_end, rtol=0, atol=1e-12)


# --------------------------------------------------------------------------------------------
# (4) Model mismatch: the open-loop law pays for a wrong zeta
# --------------------------------------------------------------------------------------------


def test_zeta_mismatch_grows_the_open_loop_error(run_of):
    """The plant's zeta 15 % above the nominal one; errors after the k steps of the plan."""
    matched, off = run_of("matched"), run_of("zeta-off")
    s_off = off["scenario"]
    assert s_off.nominal["zeta_par_V"] == tuple(w.zeta_par_V for w in matched["scenario"].wires)
    assert all(
        w.zeta_par_V == pytest.approx(ZETA_OFF * v.zeta_par_V)
        for w, v in zip(s_off.wires, matched["scenario"].wires)
    )
    k = matched["k"]
    e_matched = float(np.max(matched["errors"][k]))
    e_off = float(np.max(off["errors"][k]))
    assert np.max(np.abs(off["commands"])) <= s_off.device.u_bound_V
    assert e_off > 2.0 * e_matched and e_off > s_off.tolerance_m, (
        f"max final error with zeta {ZETA_OFF - 1:+.0%} off: {e_off / UM:.2f} um, "
        f"matched: {e_matched / UM:.2f} um"
    )
    # position feedback around the same plan removes most of it
    observed = run_of("zeta-off-observed")
    e_obs = float(np.max(observed["errors"][k]))
    assert e_obs < s_off.tolerance_m < e_off, (
        f"observed positions: {e_obs / UM:.2f} um, open loop: {e_off / UM:.2f} um"
    )


# --------------------------------------------------------------------------------------------
# (5) The closed loop's receding horizon
# --------------------------------------------------------------------------------------------


def test_receding_search_takes_the_shortest_accepted_horizon_within_its_budget():
    from controller_service.two_stage_horizon import GROWTH, MAX_PLANS, receding_plan

    asked = []

    def plan_of(steps):
        asked.append(steps)
        return steps

    def at_least(n):
        return lambda steps: steps >= n

    assert receding_plan(plan_of, at_least(300), 400, 100, 6000) == 320  # shrinks while accepted
    assert asked == [400, 320, 256]
    asked.clear()
    assert receding_plan(plan_of, at_least(450), 400, 100, 6000) == 500  # grows until accepted
    asked.clear()
    # never more than MAX_PLANS plans per re-plan, never past longest, never below shortest
    far = receding_plan(plan_of, at_least(10**6), 400, 100, 6000)
    assert len(asked) == MAX_PLANS and far == int(np.ceil(np.ceil(400 * GROWTH) * GROWTH))
    assert receding_plan(plan_of, at_least(10**6), 5000, 100, 6000) == 6000
    assert receding_plan(plan_of, at_least(0), 50, 100, 6000) == 100


def test_closed_loop_defaults_to_receding_per_wire_where_it_fits():
    base = load_scenario("paper-two-stage-3-k2500")
    ctrl = TwoStageController()
    ctrl.reset(base)  # the open loop keeps the paper's plan
    assert (ctrl.settings.horizon, ctrl.settings.magnitudes) == ("k", "common")
    assert ctrl.plan.steps == base.controller["k"]
    ctrl.reset(base.with_changes(controller={"estimator": "rls"}))
    assert (ctrl.settings.horizon, ctrl.settings.magnitudes) == ("receding", "per-wire")
    assert ctrl.settings.replan_every > 0
    ctrl.reset(base.with_changes(controller={"estimator": "rls", "replan_every": 0}))
    assert (ctrl.settings.horizon, ctrl.settings.magnitudes) == ("k", "common")
    ctrl.reset(base.with_changes(controller={"estimator": "rls", "horizon": "k"}))  # per wire goes with receding
    assert (ctrl.settings.horizon, ctrl.settings.magnitudes) == ("k", "common")
    ctrl.reset(base.with_changes(controller={"estimator": "rls", "magnitudes": "common"}))
    assert (ctrl.settings.horizon, ctrl.settings.magnitudes) == ("receding", "common")
    four = load_scenario("paper-two-stage-4-k800")  # more wires than stage 2 has voltages for per wire
    ctrl.reset(four.with_changes(controller={"estimator": "rls"}))
    assert (ctrl.settings.horizon, ctrl.settings.magnitudes) == ("k", "common")
    with pytest.raises(ValueError, match="controller.horizon"):
        TwoStageController.check_settings(base.with_changes(controller={"horizon": "short"}))


HELD_OUT_SEED = 4242  # drawn for these tests only: neither the design's cases (seeds 101, 2027) nor the bench's


def held_out(wires: tuple[int, int], index: int, magnitudes: str, max_steps: int = 6000):
    """The index-th case of a fresh family at +-30 % mismatch, noise on, closed loop with rls."""
    from twin.sweep import Family, family_scenario

    fam = Family(name="two-stage-held-out", base="paper-two-stage-3-k2500", cases=5, wires=wires,
                 mismatch=0.3, noise=True, max_steps=max_steps)  # fmt: skip
    d = family_scenario(fam, index, HELD_OUT_SEED)
    d["controller"] = {"name": "two-stage", "estimator": "rls", "horizon": "receding", "magnitudes": magnitudes}
    return Scenario.from_dict(d, source=d["name"])


def test_closed_loop_with_rls_reaches_fresh_two_wire_cases():
    """Long (40-80 s, about 6,400 steps): five fresh 2-wire cases at +-30 % mismatch, noise on, drawn with a seed
    nobody looked at while designing; with a magnitude per wire the closed loop arrives in every one
    within 6,000 steps (measured: 518-1,834), and with the common magnitude in the two it reaches
    soonest (958 and 644; the other three took 2,626-5,813 steps)."""
    cases = [(i, "per-wire") for i in range(5)] + [(2, "common"), (3, "common")]
    results = [run_in_process(held_out((2, 2), i, magnitudes)).summary for i, magnitudes in cases]
    assert all(r.success for r in results), [(c, r.steps, r.max_final_error_um) for c, r in zip(cases, results)]


def test_per_wire_closed_loop_reaches_a_fresh_three_wire_case_in_few_steps():
    """A fresh 3-wire case within 1,000 steps (measured: 723). Each wire's least-norm magnitudes
    (the plan before the least-voltage one) were still 6.8 um off there: they spread the field over
    the heading combinations at which the three wires' conditions are nearly singular too."""
    r = run_in_process(held_out((3, 3), 1, "per-wire", max_steps=1000)).summary
    assert r.success, (r.steps, r.max_final_error_um)


def test_per_wire_plan_reaches_the_targets_in_its_model():
    base = load_scenario("paper-two-stage-3-k2500")
    ctrl = TwoStageController()
    ctrl.reset(base.with_changes(controller={"estimator": "rls", "magnitudes": "common"}))
    assert ctrl.plan.e0.ndim == 1
    ctrl.reset(base.with_changes(controller={"estimator": "rls", "magnitudes": "per-wire", "horizon": "k"}))
    plan = ctrl.plan
    assert plan.e0.shape == (plan.steps, base.n_wires)
    move = np.linalg.norm(base.targets_m() - start_positions(base), axis=1).max()
    np.testing.assert_allclose(plan.trajectory[-1], base.targets_m(), rtol=0, atol=1e-9 * move)
    four = load_scenario("paper-two-stage-4-k800").with_changes(controller={"magnitudes": "per-wire"})
    with pytest.raises(ValueError, match="at most 3 wires on 6 electrodes"):
        TwoStageController.check_settings(four)


def test_passing_goals_push_crossing_pairs_apart_and_leave_others():
    from controller_service.two_stage_horizon import passing_goals

    apart = 100 * UM
    # two wires swapping head-on along a line, a third far away: at the meeting point (halfway)
    # the pair is pushed across its motion to `apart`, the third stops at its halfway point too
    p0 = np.array([[100.0, 150.0], [300.0, 150.0], [500.0, 50.0]]) * UM
    targets = np.array([[300.0, 150.0], [100.0, 150.0], [500.0, 250.0]]) * UM
    goals = passing_goals(p0, targets, apart)
    np.testing.assert_allclose(np.linalg.norm(goals[0] - goals[1]), apart, rtol=1e-12)
    np.testing.assert_allclose(goals[:2].mean(axis=0), [200 * UM, 150 * UM], rtol=0, atol=1e-12)
    np.testing.assert_allclose(goals[0, 0], goals[1, 0], rtol=0, atol=1e-12)  # across the motion
    np.testing.assert_allclose(goals[2], [500 * UM, 150 * UM], rtol=0, atol=1e-12)
    # the box keeps the goals over the array
    boxed = passing_goals(p0, targets, apart, box=(0.0, 600 * UM, 0.0, 180 * UM))
    assert np.all(boxed[:, 1] <= 180 * UM + 1e-15)
    # paths that stay apart, a pair that starts close and parts, and a pair whose targets are
    # close (nothing to go round): the targets themselves
    for p, t in [
        (p0[:2] + [[0.0, -60 * UM], [0.0, 60 * UM]], targets[:2] + [[0.0, -60 * UM], [0.0, 60 * UM]]),
        (np.array([[190.0, 150.0], [210.0, 150.0]]) * UM, np.array([[100.0, 150.0], [300.0, 150.0]]) * UM),
        (np.array([[100.0, 150.0], [300.0, 150.0]]) * UM, np.array([[190.0, 150.0], [210.0, 150.0]]) * UM),
    ]:
        np.testing.assert_array_equal(passing_goals(p, t, apart), t)
