"""Model-predictive ensemble control of the nanowires (paper Section III-C, Eq. 10).

Every step the controller solves, from the observed poses,

    min   sum_{j=1..N} (q + q_N [j = N]) sum_i w_i^2 |p_i(j) - p_i,target|^2
        + r sum_{j=0..N-1} |u(j)|^2  +  w_alignment sum_{j,i} a_i(j)^2
    s.t.  pose(j+1) = F(pose(j), u(j))                (the nominal model, multiple shooting)
          |u_k(j)| <= u_bound
          [alignment = "hard" only: the field at every wire along its heading]

and applies u(0). Distances in um and voltages in V, so q is per um^2 and r per V^2.

Design choices (the figures are closed-loop runs of the bundled scenarios with the plant FMU,
``bench/mpc_probe.py``):

- The model is ``controller_service.nominal.NominalModel``: ``plant_fmu.physics`` with the
  scenario's nominal parameters, never the plant's truth. This module only stacks it into an
  optimal control problem (model and controller kept apart, as in do-mpc).
- ``heading_model = "full"`` (default): the headings are states and follow the full rotation
  model, each wire's AC rotation plus the DC alignment torque of the field the MPC applies
  (``NominalModel.pose_step``). The paper predicts the headings by the AC rotation alone (Eq. 7)
  and must therefore keep the field along every wire, so that no DC torque spoils that
  prediction. On 2 x 3 electrodes this leaves 6 - n free voltage directions: two for four wires,
  one for five, none at all for six (only u = 0 satisfies it). In the bundled four-wire scenario
  that hard-aligned MPC is still 28-80 um from the targets after 1000 steps (a 60-step horizon
  did no better), because the aligned fields it can make at the slower wires are tiny. With the
  torque in the model the MPC may apply any field: it knows where the headings will go, and it
  uses fields across a wire (no torque there, motion with zeta_perp) as well as along it. Four,
  five and six wires then arrive in about 590, 920 and 940 steps.
- Alignment is therefore a soft penalty, for every wire count: ``w_alignment`` weighs a_i(j),
  the heading change in one step that the DC torque would cause (``physics.alignment_rate`` *
  dt, rad), i.e. the departure from the paper's premise that the headings follow the AC
  rotation. With the full model the prediction already pays its price, and any weight only slows
  the wires (w = 1: 5 % more steps for five and six wires; w = 100: 20 % more for four), so the
  bundled scenarios set it to zero.
- ``heading_model = "ac"`` is the paper's own formulation, kept for comparison: headings
  theta_i(0) + eps_i omega_ac j dt; ``alignment = "auto"`` imposes E_perp = 0 at every wire and
  stage while that leaves a non-zero solution (n < rows * cols) and falls back to the soft
  penalty otherwise. The plant's DC torque then shows the price of every misalignment as a
  heading the model did not predict. Soft with w_alignment = 100 it is a cheap alternative
  (four wires: 2-6 um from the targets after 1000 steps, 2.6 ms median solve).
- ``weighting = "mobility"`` (default) weighs each wire's distance by mean(zeta_par) / zeta_par_i,
  so the cost counts remaining travel time rather than distance: the slow wires no longer arrive
  last on their own (5 %, 10 % and 16 % fewer steps for four, five and six wires).
- The horizon is short (5 steps): the cost is nearly linear in the voltages over a second, and
  longer horizons gained little (four wires, during tuning: 617 steps at N = 5, 592 at 10, 576 at
  20, 598 at 40) for a solve time that grows with N (2-3x at N = 10).
- The stiff headings: the DC alignment relaxes a heading at up to kappa (eps/mu) |E|^2, about
  30 1/s at 200 V, so ``substeps`` (0 = automatic) RK4 substeps per step are chosen from
  ``NominalModel.heading_stiffness`` to keep RK4 stable (2 at 200 V, 9 at 500 V).
- The field over the horizon (``field_model``): B(p) at the wires' positions is what makes the
  NLP expensive (each column is a disk's closed-form field, and its second derivatives fill the
  Hessian). A wire moves about 1 um per step and the field varies over tens of micrometres, so
  ``"frozen"`` (default) holds every wire's B at its observed position over the horizon, passed
  in as parameters each step (``NominalModel.gains_with_gradients``): the field constraints become
  linear in the voltages. ``"linear"`` adds the first-order term in the distance moved, and
  ``"exact"`` evaluates B(p_j) at every predicted position. On 19 bundled and random cases
  (``bench/mpc_steps.py``) all three reached every target, frozen in 0.993 and linear in 0.989
  times the steps of exact (worst single cases 1.056 and 1.038); the receding horizon re-reads
  the positions every step.
- Solver: multiple shooting, the field at every wire lifted into variables (it halves the
  Hessian's cost), stated once per wire (``_wire_step``: one wire's RK4 step in its own field,
  mapped over the wires) so that the functions stay small whatever the wire count. Those
  functions, their Jacobian and the Lagrangian's Hessian are compiled to C once per structure
  and cached (``controller_service.compiled``; ``compile = false`` keeps them interpreted).
  ``solver = "auto"`` takes fatrop (an interior-point method that exploits the stage structure;
  the variable and constraint layout below is what it is told) up to FATROP_MAX_WIRES wires and
  IPOPT (sparse, MUMPS) beyond, where fatrop's dense stage blocks of 3n states and m + 2n
  controls cost more than IPOPT's sparse factorisation. The cost reaches the solver scaled by
  ``cost_scale`` (1e-3: thousands of um^2 at the start of a move) and the warm start is moved
  only ``bound_push`` (1e-5) off the voltage bounds: unscaled, with the solvers' default push
  (1e-2), fatrop took twice the iterations (median 10 for 6 wires, a quarter of the steps at the
  iteration cap) to re-centre voltages that were at their bounds in the last plan. Median / p95
  solve for 6 wires on 2 x 3, from 12.1 / 28.6 ms to 3.7 / 10.0 ms; for 16 wires on 4 x 4, from
  160 / 233 ms to 33 / 63 ms (``bench/mpc_solve.py`` has every variant side by side). Tried and left: CasADi's sqpmethod
  with HPIPM or qrqp, three iterations a step (as slow, and its first voltages up to a full
  bound apart from the interior-point solution), fatrop with its own functions JIT-compiled
  over the fully expanded problem (22 s to compile for 6 wires, 4 min for 16, and no faster
  than the per-wire functions compiled), the field left out of the decision variables (twice
  the Hessian cost for 16 wires). ``max_iter`` is an iteration budget: with the array solved
  together a cold first step takes about 29 iterations and one step in ten took more than 25
  (paper-mpc-4 and -6: 55 and 99 steps stopped at 25, 12 and 18 at 40; the median stays 15-16). The solver is built once in ``reset()``; ``step()`` sets
  the parameters (observed poses, targets, weights, wire parameters, gains) and a warm start:
  the previous plan shifted by one step, its fields and states re-simulated from the observed
  poses so that the guess is feasible.
- Wires are kept apart (``min_separation``, default 1.5 wire lengths, 0 turns it off): at every
  predicted stage each pair in a slot keeps (p_i - p_j) . e_ij >= r_ij, its separation along the
  line between the two wires now, where r_ij is the separation but never more than the pair has
  now or than its targets are apart (``separation_parameters``), so zero volts always satisfy it
  and arriving stays possible. The half-plane is linear in the positions; the receding horizon turns e_ij as wires move round each other (two
  wires swapping places head-on pass 15.0 um apart instead of 2.5). The four nearest pairs have
  slots (``pair_slots``), chosen afresh every step. A slot's row spans every wire's position
  (which pair it holds is a parameter), and such rows cost the sparse solver fill-in: with n
  slots the constrained solve of 16 wires took three times the unconstrained one, with four
  twice. So the constrained problem is a second NLP, solved only on steps where some pair could
  close its gap to the separation within the horizon at its fastest speed (the largest field
  anywhere); other steps solve the unconstrained one, and runs whose wires stay apart cost what
  they did. Measured on 16 random 2 x 3 cases with 2-6 wires (noise on): every target reached, steps
  0.999 of the unconstrained MPC in the median (0.97-1.12), no collision against one. The plant's
  Brownian motion is not in the model and can still close a gap between steps; the next step's r
  then starts from the gap there is.
- Every solve runs in a forked child process, killed after ``max_solve_time_s``: fatrop can
  loop forever inside one iteration, deaf to ``max_iter`` and to signals (``MPCProblem.solve``).
  IPOPT also stops itself, at half that time (``max_wall_time``). fatrop has no time limit.
- ``step()`` never raises on a solver failure. A finite iterate is used even when the solver did
  not converge (its voltages are within the bounds: they are variable bounds of the NLP); a
  non-finite one, a solve over its time limit and a non-finite initial guess fall back to the
  previous plan's next voltages, else to zero volts; the diagnostics say which. The voltages
  are clipped to +-u_bound as the last line of defence.
"""

from __future__ import annotations

import math
import os
import signal
import time
import weakref
from dataclasses import dataclass, fields
from multiprocessing import Pipe

import casadi as ca
import numpy as np

from controller_service.base import Command, Controller, Diagnostics, Observation
from controller_service.childproc import become_child
from controller_service.compiled import CompileError, compiled_nlpsols
from controller_service.estimation import ESTIMATED, KAPPA_RANGE, Observer
from controller_service.nominal import WIRE_PARAMETERS, NominalModel
from controller_service.registry import check_estimator, create_estimator
from plant_fmu import physics

__all__ = ["MPCController", "MPCProblem", "MPCSettings"]

UM = 1e-6
E_REF = 1e5  # V/m: the unit of the lifted field variables
MU_INIT = 1e-3  # initial barrier parameter: the warm start is close to the solution
# The pair separations reach the solver in units of 100 um: unscaled (squared distances in um^2,
# thousands for pairs far apart, in a first version) fatrop's first step of paper-mpc-4 took 36
# iterations instead of 24, and with 25 stopped short at another point.
SEPARATION_UNIT_UM = 100.0
PAIR_SLOTS = 4
REACH_SAFETY = 1.0  # a pair is near when it could close its gap at its fastest speeds (max |E| anywhere)
FATROP_MAX_WIRES = 12  # beyond, IPOPT's sparse solve is faster (bench/mpc_solve.py)

_CHOICES = {
    "heading_model": ("full", "ac"),
    "alignment": ("auto", "hard", "soft"),
    "weighting": ("mobility", "none"),
    "solver": ("auto", "fatrop", "ipopt"),
    "field_model": ("frozen", "linear", "exact"),
}


@dataclass(frozen=True)
class MPCSettings:
    """The MPC's keys of a scenario's [controller] table, every one optional."""

    horizon: int = 5  # prediction horizon N_h, steps
    q_position: float = 1.0  # per um^2, on every predicted stage 1..N
    q_terminal: float = 0.0  # per um^2, added on stage N
    r_voltage: float = 1e-6  # per V^2
    w_alignment: float = 0.0  # per rad^2 of DC-torque heading change in one step
    weighting: str = "mobility"  # per-wire distance weights: "mobility" or "none"
    heading_model: str = "full"  # "full": AC + DC rotation; "ac": AC rotation only (paper)
    alignment: str = "auto"  # "auto" | "hard" | "soft" (hard needs heading_model "ac")
    substeps: int = 0  # RK4 substeps per step of the full model; 0: chosen for stability
    solver: str = "auto"  # "fatrop" | "ipopt" | "auto": fatrop up to FATROP_MAX_WIRES wires, else IPOPT
    field_model: str = "frozen"  # B(p) over the horizon: "frozen" | "linear" about the observed p, or "exact"
    lift_field: bool = True  # the field at every wire as decision variables
    expand: bool = False  # the interpreted solver's functions expanded to scalar expressions
    compile: bool = True  # the NLP's functions compiled to C (cached per structure)
    max_iter: int = 40  # solver iterations per step: a budget, the last iterate is used
    tol: float = 1e-4  # solver tolerance
    max_solve_time_s: float = 1.0  # wall time of one solve; the solver's process is killed beyond
    cost_scale: float = 1e-3  # the solver sees the cost times this (thousands of um^2)
    bound_push: float = 1e-5  # how far the solver moves the warm start off the voltage bounds
    min_separation: float = 1.5  # wire lengths (of the longer wire of a pair) kept between wires; 0: off
    estimator: str = "none"  # a registered estimator: predict with its parameters and poses

    @classmethod
    def from_controller(cls, settings: dict) -> "MPCSettings":
        """Validated settings from a scenario's controller dict (its "name" is ignored)."""
        known = {f.name: f for f in fields(cls)}
        kw = {}
        for key, value in settings.items():
            if key == "name":
                continue
            where = f"controller.{key}"
            if key not in known:
                raise ValueError(f"{where}: unknown MPC setting; known: {', '.join(known)}")
            kind = type(known[key].default)
            if kind is bool:
                if not isinstance(value, bool):
                    raise ValueError(f"{where}: expected true or false, got {value!r}")
            elif kind is int:
                lowest = 0 if key == "substeps" else 1
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ValueError(f"{where}: expected an integer, got {value!r}")
                if value < lowest:
                    raise ValueError(f"{where}: must be >= {lowest}, got {value}")
            elif kind is float:
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise ValueError(f"{where}: expected a number, got {value!r}")
                value = float(value)
                if not (math.isfinite(value) and value >= 0):
                    raise ValueError(f"{where}: must be a finite number >= 0, got {value!r}")
            elif key == "estimator":
                check_estimator(value, where)
            elif value not in _CHOICES[key]:
                choices = ", ".join(repr(c) for c in _CHOICES[key])
                raise ValueError(f"{where}: must be one of {choices}, got {value!r}")
            kw[key] = value
        s = cls(**kw)
        if s.q_position + s.q_terminal <= 0:
            raise ValueError("controller.q_position: q_position + q_terminal must be > 0")
        if s.tol <= 0:
            raise ValueError("controller.tol: must be > 0")
        if s.cost_scale <= 0 or s.bound_push <= 0:
            raise ValueError("controller.cost_scale and controller.bound_push: must be > 0")
        if s.max_solve_time_s <= 0:
            raise ValueError("controller.max_solve_time_s: must be > 0")
        return s

    def check_structure(self, n_wires: int, n_electrodes: int) -> None:
        """Settings that cannot hold together for this many wires and electrodes: ValueError."""
        if self.alignment == "hard" and self.heading_model == "full":
            raise ValueError('controller.alignment: "hard" needs heading_model = "ac"')
        if self.alignment == "hard" and n_wires >= n_electrodes:
            raise ValueError(
                f'controller.alignment: "hard" with {n_wires} wires on {n_electrodes} electrodes '
                'leaves only zero voltages; use "soft"'
            )


def pair_slots(n: int) -> int:
    """How many pairs of wires the MPC keeps apart at once: the PAIR_SLOTS nearest. Few pairs are
    near enough to close their gap within one horizon, and every slot costs: with n slots the
    constrained solve of 16 wires on 4 x 4 took three times the unconstrained one."""
    return min(n * (n - 1) // 2, PAIR_SLOTS)


def pair_gaps(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every pair i < j of the (n, 2) positions: i, j, p_i - p_j (pairs, 2) and |p_i - p_j|."""
    i, j = np.triu_indices(len(positions), 1)
    gap = positions[i] - positions[j]
    return i, j, gap, np.hypot(gap[:, 0], gap[:, 1])


def separations(lengths: np.ndarray, i: np.ndarray, j: np.ndarray, min_separation: float) -> np.ndarray:
    """The distance pairs (i, j) are to keep: min_separation times the longer wire's length."""
    return min_separation * np.maximum(lengths[i], lengths[j])


def separation_parameters(positions_um: np.ndarray, targets_um: np.ndarray, lengths_um: np.ndarray,
                          min_separation: float, slots: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """The pair slots' rows Ax, Ay (slots, n) and distances R (um) for this step.

    The nearest pairs fill the slots. A slot's rows measure its pair's separation along the
    direction between the two wires now: (p_i - p_j) . e_ij >= R keeps them apart, linear in the
    positions (a half-plane, not the disk's outside: linear, it adds nothing to the Hessian; the
    receding horizon turns e_ij as the wires move round each other). A pair keeps
    min_separation times the longer wire's length, but never more than it has now (the
    constraint holds at the start, so the problem stays feasible: zero volts keep every wire
    where it is) nor more than its targets are apart (it could not arrive otherwise).
    """
    n = len(positions_um)
    i, j, gap, now = pair_gaps(positions_um)
    order = np.argsort(now, kind="stable")[:slots]
    i, j, gap, now = i[order], j[order], gap[order], now[order]
    e = gap / np.where(now > 0, now, 1.0)[:, None]
    e[now == 0] = (1.0, 0.0)
    apart = np.hypot(*(targets_um[i] - targets_um[j]).T)
    R = np.minimum.reduce([separations(lengths_um, i, j, min_separation), now, apart])
    Ax, Ay = np.zeros((len(order), n)), np.zeros((len(order), n))
    rows = np.arange(len(order))
    Ax[rows, i], Ax[rows, j] = e[:, 0], -e[:, 0]
    Ay[rows, i], Ay[rows, j] = e[:, 1], -e[:, 1]
    return Ax, Ay, R


def _wire_step(model: NominalModel, full: bool, substeps: int) -> ca.Function:
    """One wire's state one step on in a given field, in decision units (um, rad, E_REF).

    Full model: (pose [x, y, theta], field [E_x, E_y], wire parameters) -> pose; the paper's:
    (position [x, y], heading, field, wire parameters) -> position, by Eq. 9.
    """
    wp = ca.SX.sym("wire", len(WIRE_PARAMETERS))
    wires = tuple(wp[i] for i in range(len(WIRE_PARAMETERS)))
    e = ca.SX.sym("e", 2)
    ex, ey = e[0] * E_REF, e[1] * E_REF
    if full:
        x = ca.SX.sym("x", 3)
        scale = ca.DM([UM, UM, 1.0])
        nxt = model.pose_step(x * scale, ex, ey, substeps, wires=wires) / scale
        return ca.Function("wire_step", [x, e, wp], [nxt])
    x, th = ca.SX.sym("x", 2), ca.SX.sym("theta")
    v = model.pose_rate(ca.vertcat(x * UM, th), ex, ey, wires)[:2]
    return ca.Function("wire_step", [x, th, e, wp], [x + model.dt * v / UM])


def _wire_field(model: NominalModel) -> ca.Function:
    """B(p) u at one wire, in E_REF: (position [x, y] in um, voltages / u_bound) -> field."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", model.n_electrodes)
    e = ca.mtimes(model.gain(x[0] * UM, x[1] * UM), u * model.u_bound) / E_REF
    return ca.Function("wire_field", [x, u], [e])


class MPCProblem:
    """The multiple-shooting NLP of Eq. 10 for one scenario, built once.

    Decision vector ``w = [U_0, E_0, X_1, U_1, E_1, X_2, ..., U_{N-1}, E_{N-1}, X_N]``: voltages
    divided by u_bound (bounds +-1); the field at every wire, lifted into variables
    ``E_j = [E_x, E_y] / E_REF`` with the constraint E_j = B(p_j) u_j (this halves the cost of
    the Hessian against substituting it into the dynamics; ``lift_field = false`` substitutes it);
    positions in um and, with the full model, headings in rad. Parameters ``[X_0, theta_0,
    targets (um), per-wire weights, wire parameters (WIRE_PARAMETERS x n, column-major), gains,
    pair rows Ax, Ay (P x n each, column-major), pair distances R (P, um)]``:
    the gains are B at the observed positions (and, for "linear", dB/dx and dB/dy), per decision
    unit; none for "exact". dt, the voltage bound, the substeps, the settings and (for "exact")
    the geometry are constants: one compiled library serves every scenario that shares them.
    Constraints stage by stage: the dynamics X_{j+1} - F(X_j, E_j), then the field of stage j,
    then (hard alignment) E_perp of stage j = 0, then (j >= 1) the pair distances of X_j >= 0;
    the terminal stage has the pair distances of X_N. That is the stage-wise layout fatrop is given:
    stage 0 has no state variables (X_0 is a parameter) and (U_j, E_j) are its controls.
    """

    def __init__(self, model: NominalModel, s: MPCSettings, separation: bool = False,
                 compile_now: bool = True) -> None:  # fmt: skip
        self.model, self.s = model, s
        n, m, N = model.n_wires, model.n_electrodes, s.horizon
        self.n, self.m, self.N = n, m, N
        self.full = s.heading_model == "full"
        s.check_structure(n, m)
        self.hard = s.alignment == "hard" or (s.alignment == "auto" and not self.full and n < m)
        dt = model.dt
        self.substeps = s.substeps  # of the full model's RK4, chosen for stability if 0
        if self.full and not self.substeps:
            # an estimator may raise kappa up to KAPPA_RANGE times nominal: stable for that too
            self.substeps = model.stable_substeps(KAPPA_RANGE if s.estimator != "none" else 1.0)
        self.nx = nx = 3 * n if self.full else 2 * n
        self.lift = s.lift_field
        ne = 2 * n if self.lift else 0
        self.nu = nu = m + ne
        ub = model.u_bound
        k = nx // n  # state rows per wire: x, y (um) [, theta (rad)]

        X0 = ca.MX.sym("X0", nx)
        th0 = ca.MX.sym("theta0", n)
        T = ca.MX.sym("T", 2 * n)
        Wq = ca.MX.sym("Wq", n)
        Wp = ca.MX.sym("wires", len(WIRE_PARAMETERS), n)  # nominal parameters, one column per wire
        # the gains about the observed positions, [ex rows; ey rows] x m, per decision unit
        self.field_model = s.field_model
        n_gains = {"exact": 0, "frozen": 1, "linear": 3}[s.field_model]
        G = [ca.MX.sym(f"G{i}", 2 * n, m) for i in range(n_gains)]
        U = [ca.MX.sym(f"U{j}", m) for j in range(N)]
        E = [ca.MX.sym(f"E{j}", ne) for j in range(N)]
        X = [ca.MX.sym(f"X{j + 1}", nx) for j in range(N)]
        # keeping wires apart: P pair slots; rows of Ax, Ay give a pair's separation along its
        # present direction (+cos, +sin at wire i; -cos, -sin at wire j), R the distance to keep (um)
        self.P = pair_slots(n) if separation else 0
        Ax, Ay = ca.MX.sym("Ax", self.P, n), ca.MX.sym("Ay", self.P, n)
        R = ca.MX.sym("R", self.P)
        wire_step = _wire_step(model, self.full, self.substeps).map(n)
        wire_field = _wire_field(model).map(n) if s.field_model == "exact" else None

        def wire(name):  # one nominal parameter of every wire, an n-vector
            return Wp[WIRE_PARAMETERS.index(name), :].T

        def per_wire(v, rows):  # [a_1..a_n, b_1..b_n, ...] -> rows x n, one column per wire
            return ca.reshape(v, n, rows).T

        def stacked(M):  # the inverse of per_wire
            return ca.vec(M.T)

        def field(x, u):
            """B(p) u at every wire, in E_REF, for a state x and voltages u in decision units."""
            if wire_field is not None:
                return stacked(wire_field(per_wire(x[: 2 * n], 2), u))
            e = ca.mtimes(G[0], u)
            if s.field_model == "linear":  # first order in the distance moved since X_0
                d = x[: 2 * n] - X0[: 2 * n]
                dx, dy = ca.vertcat(d[:n], d[:n]), ca.vertcat(d[n:], d[n:])
                e += dx * ca.mtimes(G[1], u) + dy * ca.mtimes(G[2], u)
            return e

        def stage(x, e, j):
            """Stage j in decision units: the next state and the alignment term (or None)."""
            if self.full:
                th = x[2 * n :]
                nxt = stacked(wire_step(per_wire(x, k), per_wire(e, 2), Wp))
            else:  # the paper's Eq. 7 headings, Eq. 9 positions
                rate = physics.ac_rotation_rate(wire("epsilon"), wire("omega_ac"), wire("ac_scale"))
                th = th0 + rate * (j * model.dt)
                nxt = stacked(wire_step(per_wire(x, k), th.T, per_wire(e, 2), Wp))
            if self.hard:
                return nxt, physics.field_along_across(th, e[:n], e[n:])[1]  # E_perp = 0
            if s.w_alignment > 0:
                rates = physics.alignment_rate(
                    th, e[:n] * E_REF, e[n:] * E_REF, wire("kappa"), wire("eps_fluid"), wire("viscosity")
                )
                return nxt, rates * model.dt  # heading change in one step by the DC torque, rad
            return nxt, None

        def apart(x):  # >= 0 where every slot's pair keeps its distance, along its present direction
            return (ca.mtimes(Ax, x[:n]) + ca.mtimes(Ay, x[n : 2 * n]) - R) / SEPARATION_UNIT_UM

        wq = ca.vertcat(Wq, Wq)
        cost, g, inequality = 0, [], []
        x_prev = X0
        for j in range(N):
            nxt, align = stage(x_prev, E[j] if self.lift else field(x_prev, U[j]), j)
            g.append(X[j] - nxt)
            inequality.append(np.zeros(nx, dtype=bool))
            if self.lift:
                g.append(E[j] - field(x_prev, U[j]))
                inequality.append(np.zeros(ne, dtype=bool))
            if self.hard:
                g.append(align)
                inequality.append(np.zeros(n, dtype=bool))
            elif align is not None:
                cost += s.w_alignment * ca.sumsqr(align)
            if self.P and j > 0:  # stage j's own state: X_j
                g.append(apart(x_prev))
                inequality.append(np.ones(self.P, dtype=bool))
            q = s.q_position + (s.q_terminal if j == N - 1 else 0.0)
            cost += q * ca.sumsqr(wq * (X[j][: 2 * n] - T))
            cost += s.r_voltage * ub * ub * ca.sumsqr(U[j])
            x_prev = X[j]
        if self.P:  # the terminal stage's state
            g.append(apart(x_prev))
            inequality.append(np.ones(self.P, dtype=bool))
        w = ca.vertcat(*[v for j in range(N) for v in (U[j], E[j], X[j])])
        Gp = [ca.vec(Gk) for Gk in G]
        p = ca.vertcat(X0, th0, T, Wq, ca.vec(Wp), *Gp, ca.vec(Ax), ca.vec(Ay), R)
        g = ca.vertcat(*g)
        self.nw, self.ng = w.shape[0], g.shape[0]
        self.lbg = np.zeros(self.ng)
        self.ubg = np.where(np.concatenate(inequality), np.inf, 0.0)
        self.lbx = np.full(self.nw, -np.inf)
        self.ubx = np.full(self.nw, np.inf)
        for j in range(N):
            o = j * (nu + nx)
            self.lbx[o : o + m] = -1.0
            self.ubx[o : o + m] = 1.0
        self.wires = model.wire_parameter_matrix().ravel(order="F")

        # fields and states of a voltage plan, simulated from X_0: the warm start
        Useq = ca.MX.sym("Useq", m, N)
        sim_e, sim_x, xk = [], [], X0
        for j in range(N):
            ek = field(xk, Useq[:, j])
            xk = stage(xk, ek, j)[0]
            sim_e.append(ek if self.lift else ca.MX(0, 1))
            sim_x.append(xk)
        self.simulate = ca.Function(
            "simulate", [Useq, X0, th0, ca.vec(Wp), ca.vertcat(*Gp)],
            [ca.horzcat(*sim_e), ca.horzcat(*sim_x)],
        ).expand()

        nlp = {"x": w, "p": p, "f": s.cost_scale * cost, "g": g}
        self.solver_name = s.solver if s.solver != "auto" else ("fatrop" if n <= FATROP_MAX_WIRES else "ipopt")
        if self.solver_name == "fatrop":
            opts = {
                "print_time": False,
                "expand": s.expand,
                "structure_detection": "manual",
                "N": N,
                "nx": [0] + [nx] * N,
                "nu": [nu] * N + [0],
                "ng": [ne + (n if self.hard else 0) + (self.P if j else 0) for j in range(N)] + [self.P],
                "fatrop": {"print_level": 0, "max_iter": s.max_iter, "tol": s.tol,
                           "mu_init": MU_INIT, "bound_push": s.bound_push},
            }
        else:
            opts = {
                "print_time": False,
                "ipopt": {"print_level": 0, "sb": "yes", "max_iter": s.max_iter, "tol": s.tol,
                          "acceptable_tol": 10 * s.tol, "warm_start_init_point": "yes",
                          "mu_init": MU_INIT, "warm_start_bound_push": s.bound_push,
                          "warm_start_mult_bound_push": s.bound_push, "bound_push": s.bound_push,
                          "max_wall_time": 0.5 * s.max_solve_time_s},
            }
        self.solver = ca.nlpsol("mpc", self.solver_name, nlp, opts)
        self.compiled: str = "no (compile = false)"
        self._child: _SolverChild | None = None
        opts.pop("expand", None)
        name = f"mpc_{self.solver_name}_{n}w_{model.rows}x{model.cols}" + ("_apart" if self.P else "")
        self.to_compile = (name, self.solver_name, self.solver, opts) if s.compile else None
        if compile_now:
            compile_problems([self])

    def use_compiled(self, result) -> None:
        """Take the compiled solver (or keep the interpreted one, saying why: the same answers, slower)."""
        if isinstance(result, CompileError):
            self.compiled = f"no: {result}"
        else:
            self.solver, self.compiled, self._child = result, "yes", None
        self.to_compile = None

    # ---- vectors -------------------------------------------------------------------------------

    def split(self, w) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(U (N, m) voltages / u_bound, E (N, 2n) fields / E_REF, X (N, nx) states) of w."""
        blk = np.asarray(w, dtype=float).reshape(self.N, self.nu + self.nx)
        return blk[:, : self.m], blk[:, self.m : self.nu], blk[:, self.nu :]

    def gain_parameters(self, positions) -> np.ndarray:
        """The field model's parameters at the observed positions (n, 2) in m: [] when exact."""
        if self.field_model == "exact":
            return np.zeros(0)
        ub = self.model.u_bound
        blocks = self.model.gains_with_gradients(positions)[: 1 if self.field_model == "frozen" else 3]
        out = []
        for k, b in enumerate(blocks):  # (n, 2, m) -> [ex rows; ey rows], column-major
            g = np.vstack([b[:, 0, :], b[:, 1, :]]) * (ub / E_REF) * (UM if k else 1.0)
            out.append(g.ravel(order="F"))
        return np.concatenate(out)

    def initial_guess(self, U, x0, theta0, gains, wires=None) -> np.ndarray:
        """Decision vector of the plan U (N, m), its fields and states simulated from x0 (with the
        wire parameters ``wires``, column-major, default the nominal ones)."""
        wires = self.wires if wires is None else wires
        E, X = (np.asarray(v).T for v in self.simulate(np.asarray(U).T, x0, theta0, wires, gains))
        E = E.reshape(self.N, self.nu - self.m)
        return np.hstack([U, E, X]).ravel()

    # ---- solving -------------------------------------------------------------------------------

    def solve(self, w0, p, lam=None) -> dict:
        """One NLP solve from w0; the result as numpy values and the solver's verdict."""
        kw = dict(x0=w0, p=p, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
        if lam is not None and self.solver_name == "ipopt":
            kw.update(lam_x0=lam[0], lam_g0=lam[1])
        res, st = self._run(kw)
        status = st.get("unified_return_status" if self.solver_name == "fatrop" else "return_status")
        return {
            "w": np.asarray(res["x"], dtype=float).ravel(),
            "lam": (np.asarray(res["lam_x"], dtype=float).ravel(),
                    np.asarray(res["lam_g"], dtype=float).ravel()),
            "cost": float(res["f"]) / self.s.cost_scale,
            "success": bool(st.get("success", False)),
            "status": str(status if status is not None else "unknown"),
            "iterations": int(st.get("iter_count", -1)),
        }

    def _run(self, kw) -> tuple[dict, dict]:
        """solver(**kw) and its statistics, in a child process killed after max_solve_time_s.

        fatrop 1.1.8 can loop forever inside one iteration: its inertia correction multiplies the
        Hessian regularisation delta_w by 8 until the factorisation passes, with no upper bound,
        and its pivot test is relative (pivot^2 > 1e-6 * diagonal), which for an ill-conditioned
        KKT system fails for every delta_w (the ratio tends to a constant) until delta_w = inf,
        whose NaNs fail it forever. max_iter is checked between iterations only, fatrop has no
        time limit, and the loop never returns to Python, so SIGINT and SIGTERM wait too: only a
        process can be ended. Without os.fork the solver runs here, unbounded.
        """
        if not hasattr(os, "fork"):
            return _solve_once(self.solver, kw)
        if self._child is None or not self._child.alive:
            self._child = _SolverChild(self.solver)
        return self._child.solve(kw, self.s.max_solve_time_s, self.solver_name)


_STATS = ("success", "unified_return_status", "return_status", "iter_count")


def _solve_once(solver, kw) -> tuple[dict, dict]:
    res = solver(**kw)
    try:
        st = solver.stats()
    except RuntimeError:  # a plugin may leave no statistics behind after a failure
        st = {}
    out = {k: np.asarray(v, dtype=float).ravel() for k, v in res.items()}
    out["f"] = float(res["f"])
    return out, {k: st[k] for k in _STATS if k in st}


def _serve(solver, conn, parent: int) -> None:
    """The child: answers solve requests until the pipe closes."""
    if not become_child(parent):
        return
    while True:
        try:
            kw = conn.recv()
        except (EOFError, OSError):
            return
        try:
            reply = ("ok", *_solve_once(solver, kw))
        except Exception as exc:
            reply = ("error", str(exc))
        conn.send(reply)


def _end_child(pid: int, conn) -> None:
    conn.close()
    try:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
    except (ProcessLookupError, ChildProcessError):
        pass


def compile_problems(problems: list["MPCProblem"]) -> None:
    """Compile the problems' NLP functions together, their C compiled side by side."""
    pending = [pr for pr in problems if pr.to_compile is not None]
    for pr, result in zip(pending, compiled_nlpsols([pr.to_compile for pr in pending])):
        pr.use_compiled(result)


class _SolverChild:
    """A forked copy of this process that runs the solver; killed when a solve overruns."""

    def __init__(self, solver) -> None:
        mine, theirs = Pipe()
        parent = os.getpid()
        pid = os.fork()
        if pid == 0:  # never return into the caller's stack
            try:
                mine.close()
                _serve(solver, theirs, parent)
            finally:
                os._exit(0)
        theirs.close()
        self.conn = mine
        self.close = weakref.finalize(self, _end_child, pid, mine)

    @property
    def alive(self) -> bool:
        return self.close.alive

    def solve(self, kw, limit_s: float, name: str) -> tuple[dict, dict]:
        try:
            self.conn.send(kw)
            answered = self.conn.poll(limit_s)
            reply = self.conn.recv() if answered else None
        except (EOFError, OSError):
            self.close()
            raise RuntimeError(f"the {name} process died") from None
        except BaseException:  # e.g. KeyboardInterrupt: its answer would come to the next call
            self.close()
            raise
        if reply is None:
            self.close()
            raise TimeoutError(f"{name} did not return within {limit_s:g} s: "
                               "its process was killed")
        if reply[0] == "error":
            raise RuntimeError(reply[1])
        return reply[1], reply[2]


class MPCController(Controller):
    """Receding-horizon control by Eq. 10; settings from the scenario's [controller] table."""

    name = "mpc"

    @classmethod
    def check_settings(cls, scenario) -> None:
        MPCSettings.from_controller(cls._own_settings(scenario)).check_structure(
            scenario.n_wires, scenario.n_electrodes
        )

    @classmethod
    def _own_settings(cls, scenario) -> dict:
        # A scenario written for another controller (this one swapped in) gives the defaults.
        return scenario.controller if scenario.controller.get("name") == cls.name else {}

    def reset(self, scenario) -> None:
        self.settings = MPCSettings.from_controller(self._own_settings(scenario))
        self.model = NominalModel(scenario)
        self.problem = MPCProblem(self.model, self.settings, compile_now=False)
        # the same problem with the pairs kept apart, solved only on steps where a pair could come
        # within its separation over the horizon: elsewhere it would cost a third more for nothing
        self.apart = None
        if self.settings.min_separation > 0 and self.model.n_wires > 1:
            self.apart = MPCProblem(self.model, self.settings, separation=True, compile_now=False)
            self._reach_per_mobility_um = REACH_SAFETY * self.model.max_field() * self.problem.N * self.model.dt / UM
        compile_problems([self.problem] + ([self.apart] if self.apart is not None else []))
        self.observer = Observer(self.model, scenario, create_estimator(self.settings.estimator))
        self._set_parameters(self.observer.parameters())
        t = scenario.targets_m() / UM
        self._targets = np.concatenate([t[:, 0], t[:, 1]])
        self._target_points = t
        self._lengths = np.array([wire.length_um for wire in scenario.wires], dtype=float)
        self._plan = None  # the last plan's voltages / u_bound, (N, m)
        self._lam = None
        self._lam_of: MPCProblem | None = None  # the problem whose multipliers _lam are

    def _set_parameters(self, values: np.ndarray) -> None:
        """Predict with per-wire parameters values (4, n) in the order of ``ESTIMATED``: the wire
        parameters of the NLP, the mobility weights and every wire's reach over the horizon."""
        wires = self.model.wire_parameter_matrix()
        for k, name in enumerate(ESTIMATED):
            wires[WIRE_PARAMETERS.index(name)] = values[k]
        self._wires = wires.ravel(order="F")
        zp, zq = np.abs(values[0]), np.abs(values[1])
        if self.settings.weighting == "mobility":
            self._weights = np.mean(zp) / zp
        else:
            self._weights = np.ones(self.model.n_wires)
        if self.apart is not None:
            self._reach_um = self._reach_per_mobility_um * self.model.mobility * np.maximum(zp, zq)

    def _near(self, positions_um: np.ndarray) -> bool:
        """Could a pair come within its separation over the horizon, each at its fastest?"""
        if self.apart is None:
            return False
        i, j, _, now = pair_gaps(positions_um)
        keep = separations(self._lengths, i, j, self.settings.min_separation)
        return bool(np.any(now - self._reach_um[i] - self._reach_um[j] < keep))

    def step(self, observation: Observation) -> Command:
        t0 = time.perf_counter()
        ub = self.model.u_bound
        pr = self.problem
        asked = observation
        try:
            observation = self.observer.see(observation)
            if self.observer.learning:
                self._set_parameters(self.observer.parameters())
        except Exception:  # a malformed observation: the step below says what is wrong with it
            pass
        try:
            if self._near(np.column_stack([observation.x_m, observation.y_m]).astype(float) / UM):
                pr = self.apart
        except Exception:  # a malformed observation: the step below says what is wrong with it
            pass
        if self._plan is None:
            plan = np.zeros((pr.N, pr.m))
        else:  # the last plan, one step on
            plan = np.vstack([self._plan[1:], self._plan[-1:]])
        extra: dict = {"solver": pr.solver_name, "compiled": pr.compiled == "yes", "apart": bool(pr.P)}
        u_scaled, cost = None, None
        try:
            theta = np.asarray(observation.theta_rad, dtype=float).reshape(pr.n)
            x0 = np.concatenate([observation.x_m, observation.y_m]).astype(float) / UM
            if pr.full:
                x0 = np.concatenate([x0, theta])
            if not np.all(np.isfinite(x0)):
                raise ValueError("the observation is not finite")
            pos = np.column_stack([observation.x_m, observation.y_m]).astype(float)
            gains = pr.gain_parameters(pos)
            sep = []
            if pr.P:
                Ax, Ay, R = separation_parameters(pos / UM, self._target_points, self._lengths,
                                                  self.settings.min_separation, pr.P)  # fmt: skip
                sep = [Ax.ravel(order="F"), Ay.ravel(order="F"), R]
            p = np.concatenate([x0, theta, self._targets, self._weights, self._wires, gains, *sep])
            if not np.all(np.isfinite(p)):
                raise ValueError("the observation is not finite")
            w0 = pr.initial_guess(plan, x0, theta, gains, self._wires)
            if not np.all(np.isfinite(w0)):  # NaN in fatrop's KKT system stalls it for good
                raise ValueError("the initial guess is not finite")
            r = pr.solve(w0, p, self._lam if self._lam_of is pr else None)
            extra["iterations"] = r["iterations"]
            if np.all(np.isfinite(r["w"])):
                U = pr.split(r["w"])[0]
                u_scaled = U[0]
                cost = r["cost"] if math.isfinite(r["cost"]) else None
                self._plan, self._lam, self._lam_of = U, r["lam"], pr
                status = "ok" if r["success"] else f"not converged ({r['status']}): last iterate"
            else:
                status = f"failed ({r['status']}): non-finite solution"
        except Exception as exc:  # a solver failure must never take the control loop down
            status = f"failed: {type(exc).__name__}: {exc}"
        if u_scaled is None:
            self._lam = None
            if self._plan is not None and np.all(np.isfinite(plan[0])):
                u_scaled, self._plan = plan[0], plan
                status += "; previous plan"
            else:
                u_scaled, self._plan = np.zeros(pr.m), None
                status += "; zero volts"
        u = np.clip(np.nan_to_num(np.asarray(u_scaled, dtype=float) * ub), -ub, ub)
        self.observer.commanded(asked.step, u, 1.0, extra)
        diag = Diagnostics(
            solve_time_s=time.perf_counter() - t0, cost=cost, status=status, extra=extra
        )
        ahead = None if self._plan is None else np.clip(np.nan_to_num(self._plan[1:] * ub), -ub, ub)
        return Command(u, 1.0, diag, plan_u_V=ahead)
