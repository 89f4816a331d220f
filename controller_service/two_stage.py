"""Two-stage open-loop ensemble control (paper Section III-B, Eqs. 6-9; docs/physics.md section 5).

Stage 1 (planning, once per run). With the field held along every wire and the headings turning
by the AC rotation alone, th_i(j) = th_i(0) + eps_i omega_ac (j + phase) dt, the wires move by
p_i(j+1) = p_i(j) + B^_i(j) E0(j), B^_i(j) = (eps/mu) zeta_par,i [cos th_i(j), sin th_i(j)] dt, and
one scalar field magnitude E0(j) per step drives all of them. Stacking k steps gives the k-step
controllability matrix C_k = [B^(0) ... B^(k-1)] (2n x k); the plan is the Moore-Penrose solution
E0 = C_k^+ (p_target - p_0), and the desired trajectory p_f(j) is the accumulated B^(j) E0(j). The
eps/mu mobility factor is part of B^, so E0 is a field in V/m. The model is ``NominalModel``, the
one every model-based controller predicts with: B^ is its ``step_columns`` (``physics.velocity``
with a unit field along the heading), the headings its ``predicted_headings``.

Stage 2 (tracking, every step j < k). Electrode voltages u, |u| <= u_bound, whose field at each
wire points exactly along its predicted heading h_i(j) and has the wanted magnitude e_i(j) along
it. One small QP per step (CasADi ``conic``, qpOASES by default), its structure built once::

    min_u   sum_i w_i (h_i . B_i u - e_i)^2 + r |u|^2
    s.t.    h_i^perp . B_i u = 0           i = 1..n   (direction conditions, linear in u)
            -u_bound <= u <= u_bound

B_i is ``NominalModel.gains`` (``physics.field_gain``) at the wire's position. The direction
conditions are equality constraints rather than penalties: a field along the wire gives no DC
alignment torque and no sideways motion, which is what stage 1 assumes. The magnitudes are a least-squares fit: after the n directions rows*cols - n voltage directions
are left (3 for 3 wires on the 2 x 3 array, enough to meet three magnitudes while the bounds allow;
2 for 4 wires, a compromise every step). w_i = zeta_par,i^2 (normalised) makes the objective the
squared displacement error of the step, as Eq. 9 measures the distance to p_f. r is a tiny
regulariser, relative to the data, for strict convexity when fewer conditions than voltages are
given. The QP is scaled (u / u_bound, field / 1e5 V/m). u = 0 satisfies directions and bounds, so
the QP is always feasible; if the solver still fails the command is all zeros and says so.

Wanted magnitude. As in Eq. 9, stage 2 follows p_f with the model's own positions: the controller
integrates its nominal model p(j+1) = p(j) + v(th(j), B(p(j)) u(j)) dt (``velocity_in_field``) with
the voltages it applies and asks for the field that puts the model's wire on p_f(j+1):
e_i = E0(j) + g B^_i(j).(p_f,i(j) - p_i(j)) / |B^_i(j)|^2, the planned field plus the model's lag
along the heading (g = ``tracking_gain``; while the model is on p_f this is E0(j) for any g).
What stage 2 could not deliver in one step (a bound, or too few voltages) is asked for again in
the following steps, along the heading the wire then has.

Positions for B_i (setting ``positions``):

- ``"predicted"`` (default, the paper's law): the model's predicted positions. Measurements are
  not used once the plan is made: the law is open loop, and model errors (zeta, field model,
  time discretisation) end up in the final error.
- ``"observed"``: B_i and the lag use the measured positions (position feedback around the same
  plan). Headings are always the predicted ones: a field along the predicted heading makes the DC
  alignment torque pull a lagging or leading wire back towards it.

Voltage-weighted plan (setting ``voltage_weighting`` a, default 0 = the paper). The least-norm E0
ignores that the same field costs very different voltages at different steps (three directions and
magnitudes at three points are cheap for some heading combinations and nearly singular for others).
With a > 0 stage 1 instead minimises sum_j (s_j E0(j))^2 subject to the same C_k E0 = dp, with
s_j = (volts per unit common field at step j)^a, the voltages being those the stage-2 QP (bounds
left out) would use at the previous plan's positions and headings: E0 = S^-1 (C_k S^-1)^+ dp, still
a pseudoinverse solution of the same equations. One pass from the paper's plan is the default;
further passes (``plan_iterations``) chase a trajectory that moves with the weights and did worse
on the paper scenarios, and so did a = 1 (least squared voltage) against a = 0.6 to 0.9.

Limits. With n wires the direction conditions leave rows*cols - n voltage directions. Up to
rows*cols / 2 wires every wanted magnitude can be met while the bounds allow; beyond that stage 2
makes only part of the common field at some wires (on the 2 x 3 array with four wires the median
share is well below one for most of them), the model leaves p_f for good, and the open-loop law
does not reach the targets however large the voltage bound.

Closed loop (``replan_every`` > 0, the default with an estimator). Every ``replan_every`` steps
stage 1 is planned again from the observed poses, with the estimator's parameters when there is
one; stage 2 tracks the new plan with the same model. This is the paper's law with the
measurement fed back at the rate of its plans. The plan's horizon (setting ``horizon``):

- ``"receding"`` (the default up to rows*cols / 2 wires): the shortest plan whose fields stage 2 can
  deliver within the voltage bound, never past the run's end (``two_stage_horizon``). It shrinks
  as the wires near their targets; with the horizon of k a plan arrives only at step k, and a
  late re-plan asks for the rest of the way in too few steps and saturates.
- ``"k"`` (the default with more wires): the steps left of k but never fewer than k / 4.

Magnitudes (setting ``magnitudes``): ``"common"``, the paper's E0(j), or ``"per-wire"`` (up to
rows*cols / 2 wires, the default in the closed loop there), a magnitude per wire of least squared
voltage, the voltages per field taken at the re-plan's positions and held over the plan
(``two_stage_wires``). With the common magnitude the receding horizon left one of six draws of the
estimation tests' 2-wire family farther from its targets than the open loop; per wire, five of the
six arrive and the sixth ends nearer than with the horizon of k.

Passing apart (setting ``pass_apart_um``, closed loop with the receding horizon): two wires that
share nearly one field cannot be given fields along two headings of their own but at a cost in
volts that grows as they near each other (three wires on 2 x 3 at 500 V, two of them on a line 60 um
above the lower row, ``bench/two_stage_probe.py --apart``: the voltages per 1e5 V/m along one of the
pair, in the median heading combination, 2.5 to 4.9 times the bound at 100 um, 17 to 22 at 40 um,
43 to 103 at 10-20 um). When the straight paths to the targets, travelled in step, would bring
a pair closer than this on the way, each re-plan's goals are the points of that closest pass with
the pair pushed apart to it (``two_stage_horizon.passing_goals``); once the pair is past, the goals
are the targets again. Targets that are close themselves cannot be gone round.

Swapped in mid-run: when the first observation after ``reset`` is not step 0 or its poses differ
from the scenario's start, stage 1 is planned again from the observed poses for the steps left of k
(k - step); the same happens when observations skip steps. A repeated step gets the same command
again. After the plan's last step the controller holds all electrodes at zero.

Settings ([controller] of the scenario, all optional; a scenario for another controller gives
the defaults):

==================  =========  =================================================================
key                 default    meaning
==================  =========  =================================================================
k                   max_steps  steps of the plan (the paper asks k >= 4 n)
positions           predicted  "predicted" or "observed", see above
tracking_gain       1.0        0..1: share of the model's lag corrected per step (0: the plan's
                               E0(j) as it is)
heading_phase       0.0        0..1: where in the step the planned heading is taken (0: at its
                               start, the paper's Eq. 7; 0.5: mid-step)
voltage_weighting   0.0        0..1: exponent a of the voltage-weighted plan (0: the paper's)
plan_iterations     1          1..20: re-evaluations of the voltage weights (a > 0 only)
regularization      1e-12      r relative to the mean diagonal of the QP's Hessian
qp_solver           qpoases    CasADi conic plugin: qpoases, or osqp (run at 1e-12 tolerances);
                               a plugin that cannot solve it makes every step "qp-failed"
estimator           none       a registered estimator (``rls``): re-plans use its parameters
replan_every        0 / 50     steps between re-plans of stage 1 from the observed poses (closed
                               loop); 0: the paper's open loop; 50 when an estimator is set
horizon             k / rec.   "k" or "receding" (closed loop), see above; "receding" with an
                               estimator, re-plans and at most rows*cols / 2 wires
magnitudes          common /   "common" (the paper's E0) or "per-wire", see above; "per-wire"
                    per-wire   where "receding" is the default horizon and the horizon
pass_apart_um       0          um: re-plans route pairs that would pass closer apart (0: off)
==================  =========  =================================================================
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from controller_service.base import Command, Controller, Diagnostics, Observation
from controller_service.estimation import Observer
from controller_service.nominal import NominalModel
from controller_service.quiet import native_stdout_silenced
from controller_service.registry import check_estimator, create_estimator
from controller_service.two_stage_horizon import (
    CHECKED_STEPS,
    deliverable,
    passing_goals,
    receding_plan,
)
from controller_service.two_stage_wires import (
    fits,
    least_voltage_magnitudes,
    magnitude_voltages,
)
from plant_fmu import physics

__all__ = [
    "Plan", "Settings", "TwoStageController", "plan_stage1", "plan_unit_voltages", "stage2_rows",
    "unit_field_voltages",
]  # fmt: skip

FIELD_SCALE = 1e5  # V/m: the field unit of the stage-2 QP
POSE_TOLERANCE_M = 1e-9  # a first observation this close to the start is the start
ANGLE_TOLERANCE_RAD = 1e-9
SATURATION_MARGIN = 1e-9  # relative: a voltage this close to the bound counts as saturated
POSITION_MODES = ("predicted", "observed")
HORIZON_MODES = ("k", "receding")
MAGNITUDE_MODES = ("common", "per-wire")
REPLAN_EVERY = 50  # steps between closed-loop re-plans when an estimator is set

def _qp_solver(n: int, m: int, plugin: str) -> ca.Function:
    """A new QP solver for each run: qpOASES hot-starts from its previous solve's active set, so a
    solver shared between runs made a run's voltages depend on the runs before it (in the last
    bits; a sweep worker's cases differed from the same cases run alone). Building one takes
    about a millisecond."""
    opts: dict = {"error_on_fail": False}
    if plugin == "qpoases":
        opts.update(printLevel="none", sparse=False)
    elif plugin == "osqp":
        opts["osqp"] = {"verbose": False, "eps_abs": 1e-12, "eps_rel": 1e-12, "polish": True}
    with native_stdout_silenced():  # qpOASES prints its banner whatever printLevel says
        return ca.conic("two_stage_qp", plugin, {"h": ca.Sparsity.dense(m, m), "a": ca.Sparsity.dense(n, m)}, opts)


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Settings:
    k: int
    positions: str = "predicted"
    tracking_gain: float = 1.0
    heading_phase: float = 0.0
    voltage_weighting: float = 0.0
    plan_iterations: int = 1
    regularization: float = 1e-12
    qp_solver: str = "qpoases"
    estimator: str = "none"
    replan_every: int = 0
    horizon: str = "k"
    magnitudes: str = "common"
    pass_apart_um: float = 0.0

    @classmethod
    def from_scenario(cls, scenario) -> "Settings":
        """The settings of scenario.controller; a bad value raises ValueError naming its key.

        A scenario written for another controller (swapped to this one) gives the defaults: its
        [controller] keys are that controller's.
        """
        c = dict(scenario.controller)
        if c.get("name") != TwoStageController.name:
            c = {}
        known = ("k", "positions", "tracking_gain", "heading_phase", "voltage_weighting",
                 "plan_iterations", "regularization", "qp_solver", "estimator", "replan_every",
                 "horizon", "magnitudes", "pass_apart_um")  # fmt: skip
        for key in c:
            if key != "name" and key not in known:
                raise ValueError(
                    f"controller.{key}: not a setting of the two-stage controller; "
                    f"known: {', '.join(known)}"
                )

        def number(key: str, default: float, lo: float, hi: float) -> float:
            v = c.get(key, default)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
                raise ValueError(f"controller.{key}: must be a number in {lo:g}..{hi:g}, got {v!r}")
            return float(v)

        def integer(key: str, default: int, lo: int, hi: float) -> int:
            v = c.get(key, default)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ValueError(f"controller.{key}: must be an integer in {lo}..{hi:g}, got {v!r}")
            return v

        positions = c.get("positions", "predicted")
        if positions not in POSITION_MODES:
            raise ValueError(
                f"controller.positions: must be one of {', '.join(POSITION_MODES)}, "
                f"got {positions!r}"
            )
        solver = c.get("qp_solver", "qpoases")
        if not isinstance(solver, str) or not ca.has_conic(solver):
            raise ValueError(
                f"controller.qp_solver: {solver!r} is not an available CasADi conic plugin"
            )
        estimator = c.get("estimator", "none")
        check_estimator(estimator)
        default_replan = 0 if estimator == "none" else REPLAN_EVERY
        replan = integer("replan_every", default_replan, 0, float("inf"))
        # the closed loop with an estimator plans per wire over the receding horizon where stage 2
        # has the voltages for it (docs/controllers.md, two-stage: fresh families); the open loop,
        # and more wires, keep the paper's plan
        per_wire = estimator != "none" and replan > 0 and fits(scenario.n_wires, scenario.device.rows * scenario.device.cols)
        horizon = c.get("horizon", "receding" if per_wire else "k")
        if horizon not in HORIZON_MODES:
            raise ValueError(
                f"controller.horizon: must be one of {', '.join(HORIZON_MODES)}, got {horizon!r}"
            )
        return cls(
            k=integer("k", scenario.run.max_steps, 1, float("inf")),
            positions=positions,
            tracking_gain=number("tracking_gain", 1.0, 0.0, 1.0),
            heading_phase=number("heading_phase", 0.0, 0.0, 1.0),
            voltage_weighting=number("voltage_weighting", 0.0, 0.0, 1.0),
            plan_iterations=integer("plan_iterations", 1, 1, 20),
            regularization=number("regularization", 1e-12, 0.0, 1.0),
            qp_solver=solver,
            estimator=estimator,
            replan_every=replan,
            horizon=horizon,
            magnitudes=_magnitudes(c, scenario, "per-wire" if per_wire and horizon == "receding" else "common"),
            pass_apart_um=number("pass_apart_um", 0.0, 0.0, 1e4),
        )


# --------------------------------------------------------------------------------------------
# Stage 1
# --------------------------------------------------------------------------------------------


@dataclass
class Plan:
    """The stage-1 plan: from step ``start``, ``steps`` steps (K)."""

    start: int
    steps: int
    headings: np.ndarray  # (K, n) rad: th_i(j)
    columns: np.ndarray  # (K, n, 2) m per V/m: B^_i(j)
    e0: np.ndarray  # (K,) V/m: E0(j); (K, n) with a magnitude per wire (``two_stage_wires``)
    trajectory: np.ndarray  # (K + 1, n, 2) m: p_f(0..K)
    solve_time_s: float = 0.0

    @property
    def matrix(self) -> np.ndarray:
        """C_k (2n x K), rows x_1, y_1, x_2, y_2, ..."""
        return self.columns.reshape(self.steps, -1).T


def plan_stage1(model: NominalModel, p0: np.ndarray, theta0: np.ndarray, targets: np.ndarray,
                steps: int, start: int = 0, phase: float = 0.0,
                step_cost: np.ndarray | None = None) -> Plan:  # fmt: skip
    """Solve C_k E0 = p_target - p_0 with the Moore-Penrose pseudoinverse (paper Eqs. 7-8).

    Without ``step_cost`` this is the paper's E0 = C_k^+ dp, least sum_j E0(j)^2. With step_cost
    s (K,) > 0 it is the solution of least sum_j (s_j E0(j))^2: E0 = S^-1 (C_k S^-1)^+ dp.
    """
    p0 = np.asarray(p0, dtype=float)
    headings = model.predicted_headings(theta0, steps, phase)
    cols = model.step_columns(headings)
    c_k = cols.reshape(steps, -1).T
    dp = (np.asarray(targets, dtype=float) - p0).ravel()
    if step_cost is None:
        e0 = np.linalg.pinv(c_k) @ dp
    else:
        e0 = (np.linalg.pinv(c_k / step_cost[None, :]) @ dp) / step_cost
    traj = np.empty((steps + 1, model.n_wires, 2))
    traj[0] = p0
    traj[1:] = p0 + np.cumsum(cols * e0[:, None, None], axis=0)
    return Plan(start, steps, headings, cols, e0, traj)


def stage2_rows(gain: np.ndarray, headings: np.ndarray, u_bound: float):
    """Field along and across each heading per scaled voltage (u / u_bound), in FIELD_SCALE.

    gain (..., n, 2, m) V/m per V and headings (..., n) give a_par, a_perp (..., n, m).
    """
    a_par, a_perp = physics.field_along_across(np.asarray(headings, dtype=float)[..., None],
                                               gain[..., 0, :], gain[..., 1, :])  # fmt: skip
    scale = u_bound / FIELD_SCALE
    return a_par * scale, a_perp * scale


def unit_field_voltages(a_par: np.ndarray, a_perp: np.ndarray, weights: np.ndarray,
                        reg_rel: float) -> np.ndarray:  # fmt: skip
    """Scaled voltages (K, m) the stage-2 QP, bounds left out, uses for a wanted field of one
    FIELD_SCALE at every wire, step by step (a_par, a_perp (K, n, m) from ``stage2_rows``).

    The direction conditions keep u in the null space N of a_perp; the QP's least squares there is
    u = N y, y = (N' A' W A N + r I)^-1 N' A' W 1. With n >= m only u = 0 is left.
    """
    k, n, m = a_par.shape
    if n >= m:
        return np.zeros((k, m))
    _, _, vh = np.linalg.svd(a_perp)
    null = vh[:, n:, :].transpose(0, 2, 1)  # (K, m, m - n), orthonormal columns
    an = a_par @ null
    hess_full = np.einsum("kni,knj->kij", a_par, weights[None, :, None] * a_par)
    reg = reg_rel * np.maximum(np.trace(hess_full, axis1=1, axis2=2) / m, 1e-30)
    q = np.einsum("kni,knj->kij", an, weights[None, :, None] * an)
    q += reg[:, None, None] * np.eye(m - n)[None]
    y = np.linalg.solve(q, np.einsum("kni,n->ki", an, weights)[..., None])[..., 0]
    return np.einsum("kmi,ki->km", null, y)


def plan_unit_voltages(model: NominalModel, plan: Plan, reg_rel: float, every: int = 1) -> np.ndarray:
    """Largest scaled voltage (K,) per FIELD_SCALE of common field at each step of the plan (with
    ``every``, at every every-th step): what stage 2, bounds left out, would apply on the plan's
    trajectory and headings."""
    gain = model.gains(plan.trajectory[:-1:every])  # (K, n, 2, m)
    a_par, a_perp = stage2_rows(gain, plan.headings[::every], model.u_bound)
    z = unit_field_voltages(a_par, a_perp, _tracking_weights(model), reg_rel)
    return np.max(np.abs(z), axis=1)


# --------------------------------------------------------------------------------------------
# The controller
# --------------------------------------------------------------------------------------------


class TwoStageController(Controller):
    """Stage 1 plans the field magnitudes, stage 2 turns them into voltages step by step."""

    name = "two-stage"

    @classmethod
    def check_settings(cls, scenario) -> None:
        Settings.from_scenario(scenario)

    def reset(self, scenario) -> None:
        self.settings = Settings.from_scenario(scenario)
        self.model = NominalModel(scenario)
        n, m = self.model.n_wires, self.model.n_electrodes
        self._targets = scenario.targets_m()
        self._goals = self._targets  # what the next plan moves the wires to (``_receding``)
        dev = scenario.device
        self._box = (0.0, (dev.cols - 1) * dev.pitch_um * 1e-6, 0.0, (dev.rows - 1) * dev.pitch_um * 1e-6)
        x0 = scenario.initial_state()
        self._start_pos = np.column_stack([x0[:n], x0[n : 2 * n]])
        self._start_theta = x0[2 * n :]
        self._qp = _qp_solver(n, m, self.settings.qp_solver)
        self.observer = Observer(self.model, scenario, create_estimator(self.settings.estimator))
        self.predict = self.model  # the model the plan is made with: the estimates', once re-planned
        self._zeros = np.zeros(m)
        self._longest = max(self.settings.k, scenario.run.max_steps)
        self.plan = None
        self.plan = self._plan(self._start_pos, self._start_theta, start=0)
        self._new_plan = True
        self._model_pos = self._start_pos.copy()
        self._expected_step: int | None = None  # None: the first observation is still to come
        self._last: tuple[int, Command] | None = None

    # ---- stage 1 ----

    def _plan(self, p0: np.ndarray, theta0: np.ndarray, start: int) -> Plan:
        if self.settings.horizon == "receding":
            return self._receding(p0, theta0, start)
        t0 = time.perf_counter()
        st, model = self.settings, self.predict
        steps = st.k - start
        if st.replan_every:  # closed loop: a late re-plan still has a quarter of k to arrive in
            steps = max(steps, st.k // 4, 1)
        if steps <= 0:
            n = model.n_wires
            return Plan(start, 0, np.zeros((0, n)), np.zeros((0, n, 2)), np.zeros(0),
                        np.asarray(p0, dtype=float)[None].copy())  # fmt: skip
        plan = self._stage1(p0, theta0, steps, start)
        plan.solve_time_s = time.perf_counter() - t0
        return plan

    def _receding(self, p0: np.ndarray, theta0: np.ndarray, start: int) -> Plan:
        """The shortest plan the voltage bound can deliver (``two_stage_horizon``)."""
        t0 = time.perf_counter()
        st, model = self.settings, self.predict
        prev = self.plan
        if st.pass_apart_um > 0.0:
            self._goals = passing_goals(p0, self._targets, st.pass_apart_um * 1e-6, self._box)
        guess = st.k if prev is None else prev.steps - (start - prev.start)
        shortest = max(2 * st.replan_every, 4 * model.n_wires, 1)

        # never past the run's end: a plan that always ends max_steps from now would never arrive
        longest = max(shortest, self._longest - start)
        # per wire: the voltages per field along the longest plan's headings, once; every shorter
        # plan's headings are its first steps
        z = self._frozen_voltages(p0, theta0, longest) if st.magnitudes == "per-wire" else None

        def plan_of(steps: int) -> Plan:
            return self._stage1(p0, theta0, steps, start, None if z is None else z[:steps])

        def ok(plan: Plan) -> bool:
            every = max(1, plan.steps // CHECKED_STEPS)
            if plan.e0.ndim > 1:
                volts = np.einsum("kmi,ki->km", z[: plan.steps : every], plan.e0[::every])
                return deliverable(np.max(np.abs(volts), axis=1) / FIELD_SCALE)
            volts = plan_unit_voltages(model, plan, st.regularization, every)
            return deliverable(np.abs(plan.e0[::every]) / FIELD_SCALE * volts)

        plan = receding_plan(plan_of, ok, guess, shortest, longest)
        plan.solve_time_s = time.perf_counter() - t0
        return plan

    def _stage1(self, p0: np.ndarray, theta0: np.ndarray, steps: int, start: int,
                z: np.ndarray | None = None) -> Plan:  # fmt: skip
        """A plan over ``steps``: the common magnitude (voltage-weighted if so set) or one per wire
        (of least squared voltage, with the voltages per field z of ``_frozen_voltages``)."""
        st, model = self.settings, self.predict
        if st.magnitudes == "common":
            plan = plan_stage1(model, p0, theta0, self._goals, steps, start, st.heading_phase)
            return self._weighted(plan, p0, theta0)
        headings = model.predicted_headings(theta0, steps, st.heading_phase)
        cols = model.step_columns(headings)
        dp = np.asarray(self._goals, dtype=float) - np.asarray(p0, dtype=float)
        if z is None:
            z = self._frozen_voltages(p0, theta0, steps)
        e = least_voltage_magnitudes(cols, dp, z)
        traj = np.empty((steps + 1, model.n_wires, 2))
        traj[0] = p0
        traj[1:] = p0 + np.cumsum(cols * e[:, :, None], axis=0)
        return Plan(start, steps, headings, cols, e, traj)

    def _frozen_voltages(self, p0: np.ndarray, theta0: np.ndarray, steps: int) -> np.ndarray:
        """Z (K, m, n) of ``two_stage_wires``: at the positions p0 of the re-plan, held over the
        plan (the field varies over tens of micrometres and the plan is made again every
        replan_every steps), along the predicted headings."""
        model = self.predict
        headings = model.predicted_headings(theta0, steps, self.settings.heading_phase)
        gain = model.gains(np.asarray(p0, dtype=float))
        gain = np.broadcast_to(gain, (steps,) + gain.shape)
        return magnitude_voltages(*stage2_rows(gain, headings, model.u_bound))

    def _weighted(self, plan: Plan, p0: np.ndarray, theta0: np.ndarray) -> Plan:
        """The voltage-weighted plan over the same steps (the paper's when the weighting is 0)."""
        st, model = self.settings, self.predict
        if st.voltage_weighting > 0.0:
            for _ in range(st.plan_iterations):
                volts = plan_unit_voltages(model, plan, st.regularization)
                floor = 1e-3 * max(float(np.median(volts)), 1e-12)
                cost = np.maximum(volts, floor) ** st.voltage_weighting
                plan = plan_stage1(model, p0, theta0, self._goals, plan.steps, plan.start,
                                   st.heading_phase, step_cost=cost)  # fmt: skip
        return plan

    def _replan_if_needed(self, obs: Observation) -> None:
        if self._expected_step is None:
            moved = obs.step != 0 or not (
                np.allclose(obs.positions, self._start_pos, rtol=0.0, atol=POSE_TOLERANCE_M)
                and np.all(np.abs(_wrap(obs.theta_rad - self._start_theta)) <= ANGLE_TOLERANCE_RAD)
            )
        else:
            moved = obs.step != self._expected_step
        due = (self.settings.replan_every and self._expected_step is not None
               and obs.step - self.plan.start >= self.settings.replan_every)  # fmt: skip
        if moved or due:
            if self.observer.learning:
                self.predict = self.model.with_parameters(*self.observer.parameters())
            self.plan = self._plan(obs.positions, np.asarray(obs.theta_rad, dtype=float), obs.step)
            self._new_plan = True
            self._model_pos = np.array(obs.positions, dtype=float)

    # ---- stage 2 ----

    def _wanted_fields(self, j: int, pos: np.ndarray) -> np.ndarray:
        """Field along each heading (V/m) that takes each wire from pos onto p_f(j+1)."""
        plan = self.plan
        if self.settings.tracking_gain == 0.0:
            return np.broadcast_to(plan.e0[j], (self.model.n_wires,)).astype(float)
        cols = plan.columns[j]  # (n, 2)
        lag = plan.trajectory[j] - pos
        along = np.einsum("ij,ij->i", lag, cols) / np.einsum("ij,ij->i", cols, cols)
        return plan.e0[j] + self.settings.tracking_gain * along

    def solve_stage2(self, headings: np.ndarray, pos: np.ndarray, wanted: np.ndarray):
        """Voltages for one step (the QP of the module docstring): (u, gain, status, cost)."""
        model = self.model
        gain = model.gains(pos)  # (n, 2, m)
        a_par, a_perp = stage2_rows(gain, headings, model.u_bound)
        t = wanted / FIELD_SCALE
        w = _tracking_weights(self.predict)
        hess = a_par.T @ (w[:, None] * a_par)
        reg = self.settings.regularization * max(np.trace(hess) / model.n_electrodes, 1e-30)
        hess = 2.0 * (hess + reg * np.eye(model.n_electrodes))
        grad = -2.0 * a_par.T @ (w * t)
        res = self._qp(h=hess, g=grad, a=a_perp, lba=0.0, uba=0.0, lbx=-1.0, ubx=1.0)
        z = np.asarray(res["x"]).ravel()
        if not self._qp.stats().get("success", False) or not np.all(np.isfinite(z)):
            return self._zeros.copy(), gain, "qp-failed", None
        z = np.clip(z, -1.0, 1.0)
        cost = float(np.sum(w * (a_par @ z - t) ** 2))
        status = "saturated" if np.max(np.abs(z)) >= 1.0 - SATURATION_MARGIN else "ok"
        return z * model.u_bound, gain, status, cost

    # ---- the interface ----

    def step(self, observation: Observation) -> Command:
        if self._last is not None and observation.step == self._last[0]:
            return self._last[1]  # the same state again (e.g. republished after a switch)
        asked = observation
        observation = self.observer.see(observation)
        self._replan_if_needed(observation)
        self._expected_step = observation.step + 1
        plan = self.plan
        j = observation.step - plan.start
        extra: dict = {"plan_start": plan.start}
        if self._new_plan:
            extra["plan_time_s"] = plan.solve_time_s
            self._new_plan = False
        if not 0 <= j < plan.steps:
            extra["stage"] = "hold"
            cmd = Command(self._zeros.copy(), 1.0, Diagnostics(status="hold", extra=extra))
            return self._answered(asked, cmd)

        t0 = time.perf_counter()
        if self.settings.positions == "observed":
            pos = np.array(observation.positions, dtype=float)
        else:
            pos = self._model_pos
        th = plan.headings[j]
        wanted = self._wanted_fields(j, pos)
        u, gain, status, cost = self.solve_stage2(th, pos, wanted)
        field = np.einsum("inm,m->in", gain, u)  # (n, 2) V/m, in the model
        self._model_pos = pos + self.predict.velocity_in_field(th, field[:, 0], field[:, 1]) * self.model.dt
        elapsed = time.perf_counter() - t0

        along, across = physics.field_along_across(np.asarray(th, dtype=float), field[:, 0], field[:, 1])
        extra.update(
            stage="track",
            plan_step=j,
            e0_V_per_m=plan.e0[j].tolist() if plan.e0.ndim > 1 else float(plan.e0[j]),
            wanted_V_per_m=wanted.tolist(),
            along_V_per_m=along.tolist(),
            across_V_per_m=across.tolist(),
            heading_rad=th.tolist(),
            at_x_m=pos[:, 0].tolist(),
            at_y_m=pos[:, 1].tolist(),
        )
        diag = Diagnostics(solve_time_s=elapsed, cost=cost, status=status, extra=extra)
        return self._answered(asked, Command(u, 1.0, diag))

    def _answered(self, obs: Observation, cmd: Command) -> Command:
        """Remember the command (a repeated step gets it again) and tell the observer."""
        self.observer.commanded(obs.step, cmd.u_V, cmd.ac_scale, cmd.diagnostics.extra)
        self._last = (obs.step, cmd)
        return cmd


def _tracking_weights(model: NominalModel) -> np.ndarray:
    """w_i of the stage-2 QP: zeta_par,i^2, normalised, so that it weighs displacement errors."""
    return (model.zeta_par / np.max(np.abs(model.zeta_par))) ** 2


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles to (-pi, pi]."""
    return np.angle(np.exp(1j * np.asarray(a, dtype=float)))


def _magnitudes(c: dict, scenario, default: str) -> str:
    """The setting ``magnitudes``: the paper's common one, or one per wire where stage 2 has the
    voltages for it (``two_stage_wires.fits``)."""
    n, m = scenario.n_wires, scenario.device.rows * scenario.device.cols
    mode = c.get("magnitudes", default)
    if mode not in MAGNITUDE_MODES:
        raise ValueError(f"controller.magnitudes: must be one of {', '.join(MAGNITUDE_MODES)}, got {mode!r}")
    if mode == "per-wire" and not fits(n, m):
        raise ValueError(f"controller.magnitudes: per-wire needs at most {m // 2} wires on {m} electrodes, got {n}")
    return mode
