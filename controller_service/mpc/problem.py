"""The MPC's optimal control problem (Eq. 10): one multiple-shooting NLP per run, built in named
stages (sizes, symbols, stage dynamics, shooting, bounds, warm start, solver) and solved in a
forked child that is killed after ``max_solve_time_s``.

Why it is formulated so (lifted field, frozen gains, scaling, solvers): docs/controllers.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import casadi as ca
import numpy as np

from controller_service.compiled import CompileError, compiled_nlpsols
from controller_service.estimation import KAPPA_RANGE
from controller_service.forked import ForkedCall, can_fork
from controller_service.mpc.separation import pair_slots
from controller_service.mpc.settings import MPCSettings
from controller_service.nominal import WIRE_PARAMETERS, NominalModel
from plant_fmu import physics

__all__ = ["E_REF", "FATROP_MAX_WIRES", "UM", "MPCProblem", "compile_problems"]

UM = 1e-6
E_REF = 1e5  # V/m: the unit of the lifted field variables
MU_INIT = 1e-3  # initial barrier parameter: the warm start is close to the solution
# The pair separations reach the solver in units of 100 um: unscaled (squared distances in um^2,
# thousands for pairs far apart, in a first version) fatrop's first step of paper-mpc-4 took 36
# iterations instead of 24, and with 25 stopped short at another point.
SEPARATION_UNIT_UM = 100.0
DETOUR_SMOOTHING_UM = 1e-2  # the detour's norms are smooth within this of zero
FATROP_MAX_WIRES = 12  # beyond, IPOPT's sparse solve is faster (bench/mpc_solve.py)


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


@dataclass
class _Symbols:
    """The NLP's symbols: its parameters X0 .. R and its decision variables U_j, E_j, X_{j+1}."""

    X0: ca.MX  # the observed state (um [, rad])
    th0: ca.MX  # the observed headings
    T: ca.MX  # the targets, [x_1..x_n, y_1..y_n] in um
    Wq: ca.MX  # the per-wire distance weights
    Wp: ca.MX  # nominal parameters, one column per wire
    G: list  # the gains about the observed positions, [ex rows; ey rows] x m, per decision unit
    U: list
    E: list
    X: list
    Ax: ca.MX  # pair slots: a pair's separation along its present direction (+cos at wire i, -cos at j)
    Ay: ca.MX  # (+sin, -sin)
    R: ca.MX  # the distance each slot's pair keeps (um)

    @classmethod
    def make(cls, pr: "MPCProblem", n_gains: int) -> "_Symbols":
        n, m, N = pr.n, pr.m, pr.N
        X0, th0 = ca.MX.sym("X0", pr.nx), ca.MX.sym("theta0", n)
        T, Wq = ca.MX.sym("T", 2 * n), ca.MX.sym("Wq", n)
        Wp = ca.MX.sym("wires", len(WIRE_PARAMETERS), n)
        G = [ca.MX.sym(f"G{i}", 2 * n, m) for i in range(n_gains)]
        U = [ca.MX.sym(f"U{j}", m) for j in range(N)]
        E = [ca.MX.sym(f"E{j}", pr.ne) for j in range(N)]
        X = [ca.MX.sym(f"X{j + 1}", pr.nx) for j in range(N)]
        Ax, Ay, R = ca.MX.sym("Ax", pr.P, n), ca.MX.sym("Ay", pr.P, n), ca.MX.sym("R", pr.P)
        return cls(X0, th0, T, Wq, Wp, G, U, E, X, Ax, Ay, R)

    def decisions(self) -> ca.MX:
        return ca.vertcat(*[v for j in range(len(self.U)) for v in (self.U[j], self.E[j], self.X[j])])

    def gains(self) -> list:
        return [ca.vec(Gk) for Gk in self.G]

    def parameters(self, gains: list) -> ca.MX:
        return ca.vertcat(self.X0, self.th0, self.T, self.Wq, ca.vec(self.Wp), *gains,
                          ca.vec(self.Ax), ca.vec(self.Ay), self.R)  # fmt: skip


class _Dynamics:
    """One stage of the prediction: the field the voltages make at the wires, the next state, the
    alignment term, the pair distances; all in decision units."""

    def __init__(self, pr: "MPCProblem", sym: _Symbols) -> None:
        self.pr, self.sym = pr, sym
        self.wire_step = _wire_step(pr.model, pr.full, pr.substeps).map(pr.n)
        self.wire_field = _wire_field(pr.model).map(pr.n) if pr.field_model == "exact" else None

    def wire(self, name: str) -> ca.MX:  # one nominal parameter of every wire, an n-vector
        return self.sym.Wp[WIRE_PARAMETERS.index(name), :].T

    def per_wire(self, v, rows: int):  # [a_1..a_n, b_1..b_n, ...] -> rows x n, one column per wire
        return ca.reshape(v, self.pr.n, rows).T

    @staticmethod
    def stacked(M):  # the inverse of per_wire
        return ca.vec(M.T)

    def field(self, x, u):
        """B(p) u at every wire, in E_REF, for a state x and voltages u in decision units."""
        n, G = self.pr.n, self.sym.G
        if self.wire_field is not None:
            return self.stacked(self.wire_field(self.per_wire(x[: 2 * n], 2), u))
        e = ca.mtimes(G[0], u)
        if self.pr.field_model == "linear":  # first order in the distance moved since X_0
            d = x[: 2 * n] - self.sym.X0[: 2 * n]
            dx, dy = ca.vertcat(d[:n], d[:n]), ca.vertcat(d[n:], d[n:])
            e += dx * ca.mtimes(G[1], u) + dy * ca.mtimes(G[2], u)
        return e

    def stage(self, x, e, j: int):
        """Stage j: the next state and the alignment term (or None)."""
        pr, n, Wp = self.pr, self.pr.n, self.sym.Wp
        k = pr.nx // n  # state rows per wire: x, y (um) [, theta (rad)]
        if pr.full:
            th = x[2 * n :]
            nxt = self.stacked(self.wire_step(self.per_wire(x, k), self.per_wire(e, 2), Wp))
        else:  # the paper's Eq. 7 headings, Eq. 9 positions
            rate = physics.ac_rotation_rate(self.wire("epsilon"), self.wire("omega_ac"), self.wire("ac_scale"))
            th = self.sym.th0 + rate * (j * pr.model.dt)
            nxt = self.stacked(self.wire_step(self.per_wire(x, k), th.T, self.per_wire(e, 2), Wp))
        if pr.hard:
            return nxt, physics.field_along_across(th, e[:n], e[n:])[1]  # E_perp = 0
        if pr.s.w_alignment > 0:
            rates = physics.alignment_rate(th, e[:n] * E_REF, e[n:] * E_REF, self.wire("kappa"),
                                           self.wire("eps_fluid"), self.wire("viscosity"))  # fmt: skip
            return nxt, rates * pr.model.dt  # heading change in one step by the DC torque, rad
        return nxt, None

    def detour(self, x, nxt):
        """Every wire's detour in the step from x to nxt: see ``detour``."""
        return detour(x, nxt, self.sym.T, self.pr.n)

    def apart(self, x):
        """>= 0 where every slot's pair keeps its distance, along its present direction."""
        n, sym = self.pr.n, self.sym
        return (ca.mtimes(sym.Ax, x[:n]) + ca.mtimes(sym.Ay, x[n : 2 * n]) - sym.R) / SEPARATION_UNIT_UM


def detour(x, nxt, targets, n: int):
    """Every wire's detour in a step from the state x to nxt (um; positions [x_1..x_n, y_1..y_n]
    first; CasADi or numpy): the step's length less how much nearer its target it came. It is
    >= 0 (the triangle inequality), zero for a step straight at the target, twice the step's
    length for one straight away, and over a run it sums to the path less the distance covered.
    The norms are smoothed by DETOUR_SMOOTHING_UM, so that it has derivatives where a wire does
    not move (it is then >= -DETOUR_SMOOTHING_UM)."""

    def norm(a, b):
        return (a * a + b * b + DETOUR_SMOOTHING_UM**2) ** 0.5 - DETOUR_SMOOTHING_UM

    T = targets
    step = norm(nxt[:n] - x[:n], nxt[n : 2 * n] - x[n : 2 * n])
    return step - (norm(x[:n] - T[:n], x[n : 2 * n] - T[n:]) - norm(nxt[:n] - T[:n], nxt[n : 2 * n] - T[n:]))


# How many gain matrices each field model takes as parameters: none (exact), B (frozen), B and
# its two gradients (linear).
GAINS_PER_FIELD_MODEL = {"exact": 0, "frozen": 1, "linear": 3}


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
        self._sizes(separation)
        sym = _Symbols.make(self, GAINS_PER_FIELD_MODEL[s.field_model])
        dyn = _Dynamics(self, sym)
        cost, g, inequality = self._shooting(sym, dyn)
        w, gains = sym.decisions(), sym.gains()
        p = sym.parameters(gains)
        g = ca.vertcat(*g)
        self._bounds(w.shape[0], g.shape[0], np.concatenate(inequality))
        self.wires = model.wire_parameter_matrix().ravel(order="F")
        self.simulate = self._simulator(sym, dyn, gains)
        self._solver({"x": w, "p": p, "f": s.cost_scale * cost, "g": g}, compile_now)

    # ---- the stages of the build ---------------------------------------------------------------

    def _sizes(self, separation: bool) -> None:
        """Dimensions and formulation: wires, electrodes, horizon, states, controls, pair slots."""
        model, s = self.model, self.s
        n, m = model.n_wires, model.n_electrodes
        self.n, self.m, self.N = n, m, s.horizon
        self.full = s.heading_model == "full"
        s.check_structure(n, m)
        self.hard = s.alignment == "hard" or (s.alignment == "auto" and not self.full and n < m)
        self.substeps = s.substeps  # of the full model's RK4, chosen for stability if 0
        if self.full and not self.substeps:
            # an estimator may raise kappa up to KAPPA_RANGE times nominal: stable for that too
            self.substeps = model.stable_substeps(KAPPA_RANGE if s.estimator != "none" else 1.0)
        self.nx = 3 * n if self.full else 2 * n
        self.lift = s.lift_field
        self.ne = 2 * n if self.lift else 0
        self.nu = m + self.ne
        self.field_model = s.field_model
        self.P = pair_slots(n) if separation else 0

    def _shooting(self, sym: _Symbols, dyn: _Dynamics) -> tuple:
        """Cost, constraints and which of them are inequalities, stage by stage (fatrop's layout)."""
        s, n, N, ub = self.s, self.n, self.N, self.model.u_bound
        wq = ca.vertcat(sym.Wq, sym.Wq)
        cost, g, inequality = 0, [], []
        x_prev = sym.X0
        for j in range(N):
            nxt, align = dyn.stage(x_prev, sym.E[j] if self.lift else dyn.field(x_prev, sym.U[j]), j)
            g.append(sym.X[j] - nxt)
            inequality.append(np.zeros(self.nx, dtype=bool))
            if self.lift:
                g.append(sym.E[j] - dyn.field(x_prev, sym.U[j]))
                inequality.append(np.zeros(self.ne, dtype=bool))
            if self.hard:
                g.append(align)
                inequality.append(np.zeros(n, dtype=bool))
            elif align is not None:
                cost += s.w_alignment * ca.sumsqr(align)
            if self.P and j > 0:  # stage j's own state: X_j
                g.append(dyn.apart(x_prev))
                inequality.append(np.ones(self.P, dtype=bool))
            q = s.q_position + (s.q_terminal if j == N - 1 else 0.0)
            cost += q * ca.sumsqr(wq * (sym.X[j][: 2 * n] - sym.T))
            cost += s.r_voltage * ub * ub * ca.sumsqr(sym.U[j])
            if s.w_detour > 0:
                # to the stage's own prediction, not X[j]: a term joining two stages' variables
                # would fall outside the stage-wise Hessian fatrop is given
                cost += s.w_detour * ca.sumsqr(dyn.detour(x_prev, nxt))
            x_prev = sym.X[j]
        if self.P:  # the terminal stage's state
            g.append(dyn.apart(x_prev))
            inequality.append(np.ones(self.P, dtype=bool))
        return cost, g, inequality

    def _bounds(self, nw: int, ng: int, inequality: np.ndarray) -> None:
        """Voltages within +-1 (u_bound); equality constraints at 0, inequalities >= 0."""
        self.nw, self.ng = nw, ng
        self.lbg = np.zeros(ng)
        self.ubg = np.where(inequality, np.inf, 0.0)
        self.lbx = np.full(nw, -np.inf)
        self.ubx = np.full(nw, np.inf)
        for j in range(self.N):
            o = j * (self.nu + self.nx)
            self.lbx[o : o + self.m] = -1.0
            self.ubx[o : o + self.m] = 1.0

    def _simulator(self, sym: _Symbols, dyn: _Dynamics, gains: list) -> ca.Function:
        """Fields and states of a voltage plan, simulated from X_0: the warm start."""
        Useq = ca.MX.sym("Useq", self.m, self.N)
        sim_e, sim_x, xk = [], [], sym.X0
        for j in range(self.N):
            ek = dyn.field(xk, Useq[:, j])
            xk = dyn.stage(xk, ek, j)[0]
            sim_e.append(ek if self.lift else ca.MX(0, 1))
            sim_x.append(xk)
        return ca.Function(
            "simulate", [Useq, sym.X0, sym.th0, ca.vec(sym.Wp), ca.vertcat(*gains)],
            [ca.horzcat(*sim_e), ca.horzcat(*sim_x)],
        ).expand()

    def _solver_options(self) -> dict:
        s, N = self.s, self.N
        if self.solver_name == "fatrop":
            return {
                "print_time": False,
                "expand": s.expand,
                "structure_detection": "manual",
                "N": N,
                "nx": [0] + [self.nx] * N,
                "nu": [self.nu] * N + [0],
                "ng": [self.ne + (self.n if self.hard else 0) + (self.P if j else 0) for j in range(N)] + [self.P],
                "fatrop": {"print_level": 0, "max_iter": s.max_iter, "tol": s.tol,
                           "mu_init": MU_INIT, "bound_push": s.bound_push},
            }  # fmt: skip
        return {
            "print_time": False,
            "ipopt": {"print_level": 0, "sb": "yes", "max_iter": s.max_iter, "tol": s.tol,
                      "acceptable_tol": 10 * s.tol, "warm_start_init_point": "yes",
                      "mu_init": MU_INIT, "warm_start_bound_push": s.bound_push,
                      "warm_start_mult_bound_push": s.bound_push, "bound_push": s.bound_push,
                      "max_wall_time": 0.5 * s.max_solve_time_s},
        }  # fmt: skip

    def _solver(self, nlp: dict, compile_now: bool) -> None:
        """The interpreted solver, and what its compiled twin is built from."""
        s, n = self.s, self.n
        self.solver_name = s.solver if s.solver != "auto" else ("fatrop" if n <= FATROP_MAX_WIRES else "ipopt")
        opts = self._solver_options()
        self.solver = ca.nlpsol("mpc", self.solver_name, nlp, opts)
        self.compiled: str = "no (compile = false)"
        self._child: ForkedCall | None = None
        opts.pop("expand", None)
        name = f"mpc_{self.solver_name}_{n}w_{self.model.rows}x{self.model.cols}" + ("_apart" if self.P else "")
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
        if self.field_model == "frozen":  # B alone: its gradients took 1.2 ms of 1.9 at 25 wires
            blocks = [self.model.gains(np.asarray(positions, dtype=float).reshape(self.n, 2))]
        else:
            blocks = self.model.gains_with_gradients(positions)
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

    def solve(self, w0, p, lam=None, started: float | None = None) -> dict:
        """One NLP solve from w0; the result as numpy values and the solver's verdict. Its budget
        is ``max_solve_time_s`` from the call (``started``, the RTI's deadline's origin, is unused)."""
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
        }  # fmt: skip

    def _run(self, kw) -> tuple[dict, dict]:
        """solver(**kw) and its statistics, in a forked child killed after max_solve_time_s: fatrop
        can loop for ever inside one iteration, beyond max_iter and deaf to signals
        (docs/controllers.md). Without os.fork the solver runs here, unbounded."""
        if not can_fork():
            return _solve_once(self.solver, kw)
        if self._child is None or not self._child.alive:
            self._child = ForkedCall(partial(_solve_once, self.solver), self.solver_name)
        return self._child.call(kw, self.s.max_solve_time_s)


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


def compile_problems(problems: list[MPCProblem]) -> None:
    """Compile the problems' NLP functions together, their C compiled side by side."""
    pending = [pr for pr in problems if pr.to_compile is not None]
    for pr, result in zip(pending, compiled_nlpsols([pr.to_compile for pr in pending])):
        pr.use_compiled(result)
