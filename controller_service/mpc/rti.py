"""The MPC's real-time iteration (``scheme = "rti"``): a few SQP iterations per control step,
in the manner of acados' RTI, over the same prediction as the full solve, none begun past a deadline.

Each step the shifted last plan is simulated from the observed poses (single shooting: no gaps),
the cost's residuals and the kept-apart rows are linearised in the voltages along that trajectory
(condensed: the voltages are the only unknowns), and the exact Hessian of the Lagrangian in the
voltages is put together from every wire's and stage's own small Hessian (the multipliers of the
steps are the simulation's adjoints, those of the pair rows the last QP's; the one residual not
linear in the states, the detour, adds only its Gauss-Newton part). A dense convex QP
(that Hessian, each eigenvalue by its magnitude; the voltage bounds within a trust region; the
pair rows) gives a step, taken where the true cost falls; the trust region follows how well the
QP predicted it. Why this and not CasADi's sqpmethod, and why a trust region: docs/controllers.md.
"""

from __future__ import annotations

import math
import time

import casadi as ca
import numpy as np
from scipy.linalg import lapack

from controller_service.buffer import Buffer
from controller_service.compiled import CompileError, compiled_functions
from controller_service.mpc.problem import E_REF, GAINS_PER_FIELD_MODEL, MPCProblem, _Dynamics, _Symbols, _wire_step
from controller_service.mpc.settings import MPCSettings
from controller_service.nominal import WIRE_PARAMETERS, NominalModel
from plant_fmu import physics

__all__ = ["RTIProblem", "compile_rti"]

QP_TOL = 1e-6  # how far the QP's answer may lie outside its bounds and rows and still be taken
MIN_CURVATURE = 1e-3  # the QP's Hessian eigenvalues are raised to this (the cost per (u / u_bound)^2)
# The trust region (in u_bound, on every voltage of the plan): quartered where the true cost fell by
# less than a quarter of the QP's prediction, quadrupled (up to the whole range, 2) where by more than
# three quarters at its edge; each control step begins at rti_step. Most accepted steps fall as the QP
# predicts (rho 0.93-1.12 between the quartiles on paper-mpc-6) and end at the region's edge, so that
# doubling took a linearisation per doubling: quadrupled, 6.3 linearisations a step instead of 7.7 and
# steps to arrival within a few per cent either way (docs/controllers.md).
TR_SHRINK, TR_GROW = 4.0, 4.0
TR_SHRINK_BELOW, TR_GROW_ABOVE, TR_MIN, TR_MAX = 0.25, 0.75, 1e-4, 2.0


class RTIProblem(MPCProblem):
    """The prediction of ``MPCProblem`` solved by a few real-time iterations a step.

    It takes the same parameter vector and gives its plan in the same decision layout, so the
    controller steps it as it steps the full solve; ``solve`` ignores the multipliers passed (the
    steps' are the adjoints, computed; the pair rows' it keeps itself)."""

    def __init__(self, model: NominalModel, s: MPCSettings, separation: bool = False,
                 compile_now: bool = True) -> None:  # fmt: skip
        self.model, self.s = model, s
        self._sizes(separation)
        sym = _Symbols.make(self, GAINS_PER_FIELD_MODEL[s.field_model])
        dyn = _Dynamics(self, sym)
        gains = sym.gains()
        self._bounds(self.N * (self.nu + self.nx), 0, np.zeros(0, dtype=bool))
        self.wires = model.wire_parameter_matrix().ravel(order="F")
        self.blocks = _MoveBlocks(self.N, self.m, s.rti_moves or self.N)
        self.simulate = self._simulator(sym, dyn, gains)
        self.linearise = self._linearisation(sym, dyn, sym.parameters(gains))
        self.trial = self._trial_cost(sym, dyn, sym.parameters(gains))
        if s.expand:  # scalar expressions: compiled, 0.45 times the time of a linearisation at 6 wires
            self.linearise, self.trial = self.linearise.expand(), self.trial.expand()
        self.solver_name, self.compiled, self._child = "rti", "no (compile = false)", None
        name = f"mpc_rti_{self.n}w_{model.rows}x{model.cols}" + ("_apart" if self.P else "")
        name += f"_moves{self.blocks.count}" if self.blocks.blocked else ""
        name += "_expanded" if s.expand else ""
        self.to_compile = [(f"{name}_{f.name()}", f) for f in (self.linearise, self.trial)] if s.compile else None
        self._qp = _dense_qp(self.blocks.count * self.m, self.N * self.P)
        self._nu = np.zeros(self.N * self.P)  # the pair rows' multipliers of the last QP
        self._buffers: dict = {}  # a Buffer per function, by name
        self._qp_put: tuple = (None, None)  # the Hessian and gradient the QP's buffer holds
        if compile_now:
            compile_rti([self])

    def _prediction(self, sym: _Symbols, dyn: _Dynamics, Uv: ca.MX, nu: ca.MX | None = None) -> dict:
        """The plan Uv simulated from X_0, stage by stage: the cost residuals r (cost = |r|^2), the
        pair rows c >= 0 of stages 1..N, each stage's starting state and field, the states after
        it; with the pair multipliers nu, also the gaps (symbols, zero when evaluated) added to the
        states, the Lagrangian (the cost plus twice nu' c, so that its Hessian is twice the QP's), and
        each stage's alignment multipliers and (the AC model's) headings."""
        s, n, N, m, P = self.s, self.n, self.N, self.m, self.P
        out = {k: [] for k in ("res", "rows", "starts", "es", "xs", "gaps", "mus", "ths")}
        lagrangian, xk = 0, sym.X0
        for j in range(N):
            uj = Uv[j * m : (j + 1) * m]
            out["starts"].append(xk)
            gap = ca.MX.sym(f"gap{j + 1}", self.nx) if nu is not None else None
            ek, xk, align, res, row = self._stage(sym, dyn, xk, uj, j, gap)
            out["es"].append(ek)
            out["res"] += res
            if nu is not None:
                out["gaps"].append(gap)
                out["mus"].append(2 * s.w_alignment * align.T if align is not None else ca.MX.zeros(1, n))
                if self.full:
                    out["ths"].append(ca.MX.zeros(1, n))
                else:
                    rate = physics.ac_rotation_rate(dyn.wire("epsilon"), dyn.wire("omega_ac"), dyn.wire("ac_scale"))
                    out["ths"].append((sym.th0 + rate * (j * self.model.dt)).T)
            if P:
                out["rows"].append(row)
                if nu is not None:  # the QP's rows C d >= -c carry multipliers <= 0 in f + nu' c (CasADi's sign)
                    lagrangian += 2 * ca.dot(nu[j * P : (j + 1) * P], row)
            out["xs"].append(xk)
        out["r"] = ca.vertcat(*out["res"])
        out["c"] = ca.vertcat(*out["rows"]) if out["rows"] else ca.MX(0, 1)
        out["lagrangian"] = lagrangian + ca.sumsqr(out["r"])
        return out

    def _stage(self, sym: _Symbols, dyn: _Dynamics, xk, uj, j: int, gap=None) -> tuple:
        """Stage j from the state xk with the voltages uj: (its field, the next state (plus gap),
        its alignment term or None, its cost residuals, the next state's pair rows or None)."""
        ek = dyn.field(xk, uj)
        nxt, align = dyn.stage(xk, ek, j)
        if gap is not None:
            nxt = nxt + gap
        return (ek, nxt, align, *self._residuals(sym, dyn, xk, nxt, uj, align, j))

    def _residuals(self, sym: _Symbols, dyn: _Dynamics, start, nxt, uj, align, j: int) -> tuple:
        """(stage j's cost residuals, its pair rows or None) from the states before and after it,
        its voltages and its alignment term (or None)."""
        s, n, ub = self.s, self.n, self.model.u_bound
        q = s.q_position + (s.q_terminal if j == self.N - 1 else 0.0)
        res = [math.sqrt(q) * ca.vertcat(sym.Wq, sym.Wq) * (nxt[: 2 * n] - sym.T), math.sqrt(s.r_voltage) * ub * uj]
        if align is not None:  # soft alignment (hard is refused with this scheme)
            res.append(math.sqrt(s.w_alignment) * align)
        if s.w_detour > 0:
            res.append(math.sqrt(s.w_detour) * dyn.detour(start, nxt))
        return res, dyn.apart(nxt) if self.P else None

    def _sensitivities(self, sym: _Symbols, dyn: _Dynamics, p: ca.MX, pr: dict, Uv: ca.MX) -> tuple:
        """(dr/dU, dc/dU, Z) along the plan Uv of the prediction pr, Z the derivatives in U of every
        stage's and wire's (state, field) (a block each, stage by stage, wire by wire, the wire's
        state then its field), by the chain rule over the stages: each wire's step differentiated in
        its own state and field alone (a few directions), carried forward through the horizon.
        One Jacobian of the whole prediction in the N*m voltages swept every voltage through
        every wire's step of every stage, at 1.8 times this cost (paper-mpc-6). The derivatives
        are in the QP's voltages: with move blocking, a block's stages share its columns."""
        nx, n, m, N, P = self.nx, self.n, self.m, self.N, self.P
        k, nv, block = nx // n, self.blocks.count * m, self.blocks.stage_block
        x, u, xn, al = ca.MX.sym("x", nx), ca.MX.sym("u", m), ca.MX.sym("x_next", nx), ca.MX.sym("a", n)
        detour = self.s.w_detour > 0
        e = dyn.field(x, u)
        field = ca.Function("field_derivatives", [x, u, p], [ca.jacobian(e, x), ca.jacobian(e, u)])
        wire = _wire_jacobian(self).map(n)
        aligned = self.s.w_alignment > 0
        placed = lambda D, j: ca.horzcat(  # noqa: E731
            ca.MX(D.shape[0], block[j] * m), D, ca.MX(D.shape[0], nv - (block[j] + 1) * m))
        S = ca.MX(nx, nv)  # the stage's starting state in U: X_0 is given
        J, C, Z = [], [], []
        for j in range(N):
            uj = Uv[j * m : (j + 1) * m]
            Ex, Eu = field(pr["starts"][j], uj, p)
            dE = ca.mtimes(Ex, S) + placed(Eu, j)
            Zw = [ca.vertcat(S[[c * n + i for c in range(k)], :], dE[[i, n + i], :]) for i in range(n)]
            S_start = S
            z = ca.vertcat(dyn.per_wire(pr["starts"][j], k), dyn.per_wire(pr["es"][j], 2))
            Dz, Da = wire(z, sym.Wp, pr["ths"][j])
            blocks = [ca.mtimes(Dz[:, i * (k + 2) : (i + 1) * (k + 2)], Zw[i]) for i in range(n)]
            S = ca.vertcat(*[blocks[i][c, :] for c in range(k) for i in range(n)])
            res, row = self._residuals(sym, dyn, x, xn, u, al if aligned else None, j)
            res = ca.vertcat(*res)
            Jx = ca.jacobian(res, xn)
            Jj = placed(ca.jacobian(res, u), j)
            if detour:  # the one residual not linear in the states: its derivatives along the plan
                Jx, Js = ca.substitute([Jx, ca.jacobian(res, x)], [x, xn], [pr["starts"][j], pr["xs"][j]])
                Jj += ca.mtimes(Js, S_start)
            Jj += ca.mtimes(Jx, S)
            if aligned:
                dA = ca.vertcat(*[ca.mtimes(Da[:, i * (k + 2) : (i + 1) * (k + 2)], Zw[i]) for i in range(n)])
                Jj += ca.mtimes(ca.jacobian(res, al), dA)
            J.append(Jj)
            if P:  # the pair rows are linear in the state after the stage
                C.append(ca.mtimes(ca.jacobian(row, xn), S))
            Z += Zw
        return ca.vertcat(*J), ca.vertcat(*C) if P else ca.MX(0, nv), Z

    def _trial_cost(self, sym: _Symbols, dyn: _Dynamics, p: ca.MX) -> ca.Function:
        """(U, parameters) -> the cost residuals: all a trial plan needs, at a fraction of the rest."""
        Uv = ca.MX.sym("U", self.N * self.m)
        return ca.Function("rti_trial", [Uv, p], [self._prediction(sym, dyn, Uv)["r"]], ["U", "p"], ["r"])

    def _linearisation(self, sym: _Symbols, dyn: _Dynamics, p: ca.MX) -> ca.Function:
        """(U stacked by stage, pair multipliers, parameters) -> the cost residuals r, dr/dU, the
        pair rows c, dc/dU, the simulated fields and states (N columns), and the parts of the exact
        Hessian of the Lagrangian in U: the derivatives Z in U of every wire's and stage's (state,
        field) (rows stage by stage, wire by wire), and HZ, each wire's and stage's block of Z
        taken through the Hessian in its (state, field) of that wire's step and alignment term
        weighted by their multipliers (blocks side by side: ``_linearised`` stacks them as Z's).

        The multipliers of the steps are the adjoints of the simulation, the Lagrangian's gradient
        in a gap added to each state (zero: the plan is simulated), so none is carried."""
        n, N, m = self.n, self.N, self.m
        k = self.nx // n  # state rows per wire
        Uv, nu = ca.MX.sym("U", N * m), ca.MX.sym("nu", N * self.P)
        pr = self._prediction(sym, dyn, Uv, nu)
        gap = ca.vertcat(*pr["gaps"])
        lam = ca.gradient(pr["lagrangian"], gap)
        cols = lambda vs, rows: ca.horzcat(*[dyn.per_wire(v, rows) for v in vs])  # noqa: E731
        lams = [lam[j * self.nx : (j + 1) * self.nx] for j in range(N)]
        r, c = pr["r"], pr["c"]
        J, C, Zs = self._sensitivities(sym, dyn, p, pr, Uv)
        HZ = _wire_curvature(self).map(n * N)(
            ca.vertcat(cols(pr["starts"], k), cols(pr["es"], 2)), cols(lams, k), ca.horzcat(*pr["mus"]),
            ca.repmat(sym.Wp, 1, N), ca.horzcat(*pr["ths"]), ca.horzcat(*Zs),
        )  # fmt: skip
        fields = ca.horzcat(*pr["es"]) if self.lift else ca.MX(0, N)
        outputs = [r, J, c, C, fields, ca.horzcat(*pr["xs"]), HZ, ca.vertcat(*Zs)]
        inner = ca.Function("with_gaps", [Uv, nu, p, gap], [ca.densify(v) for v in outputs])
        return ca.Function("rti_linearisation", [Uv, nu, p], inner(Uv, nu, p, ca.DM.zeros(gap.shape)))

    def use_compiled(self, results) -> None:
        failed = [r for r in results if isinstance(r, CompileError)]
        if failed:
            self.compiled = f"no: {failed[0]}"
        else:
            self.linearise, self.trial = results
            self.compiled = "yes"
        self.to_compile = None
        self._buffers = {}

    def initial_guess(self, U, x0, theta0, gains, wires=None) -> np.ndarray:
        """The plan U (N, m) in the decision layout, its fields and states left zero: ``solve``
        simulates the plan itself, and the full solve's simulation here took 0.3 ms a step."""
        w = np.zeros((self.N, self.nu + self.nx))
        w[:, : self.m] = U
        return w.ravel()

    def solve(self, w0, p, lam=None, started: float | None = None) -> dict:
        """Real-time iterations from the plan in w0: up to ``rti_iterations`` QPs, none begun
        that would end past ``rti_time_s`` after ``started`` (the controller's step's
        ``time.perf_counter()``; default now) by the last one's time, until the QP, inside the
        trust region, predicts less than ``rti_tol`` of decrease; the best plan found, in w0's layout."""
        t0 = time.perf_counter() if started is None else started
        s = self.s
        blocks = self.blocks
        U = blocks.project(self.split(w0)[0].ravel())  # the QP's voltages: a stage's, or a block's
        self._nu = _shifted(self._nu, self.P)
        here = self._linearised(U, p)
        cost = float(here[0] @ here[0])
        H = self._model_hessian(here)
        g = here[1].T @ here[0]
        trial_cost_of = self._trial_buffer.put("p", p)  # the parameters once; a trial's plan each time
        radius = s.rti_step  # each step's problem anew: a radius carried over took 10-30 % more steps
        iterations, last, status, success = 0, 0.0, "no iteration", True
        while iterations < s.rti_iterations:
            if iterations and time.perf_counter() - t0 + last > s.rti_time_s:
                break
            t_it = time.perf_counter()
            d, nu, status, success = self._qp_solve(U, here, H, g, radius)
            predicted = 2.0 * float(g @ d + 0.5 * d @ H @ d)  # in the cost's scale (the QP's is half)
            iterations += 1
            limited = np.abs(d).max() > 0.99 * radius
            if not predicted < 0 or (-predicted < s.rti_tol and not limited):
                last = time.perf_counter() - t_it
                break  # converged: a small step the trust region did not cut
            trial = np.clip(U + d, -1.0, 1.0)
            r_trial = trial_cost_of.put("U", blocks.expand(trial)).run("r")[0]
            trial_cost = float(r_trial @ r_trial)
            rho = (trial_cost - cost) / predicted
            if trial_cost < cost:
                U, cost, self._nu = trial, trial_cost, nu
                here = self._linearised(U, p)
                H = self._model_hessian(here)
                g = here[1].T @ here[0]
            if rho < TR_SHRINK_BELOW:
                radius = max(radius / TR_SHRINK, TR_MIN)
            elif rho > TR_GROW_ABOVE and limited:
                radius = min(radius * TR_GROW, TR_MAX)
            last = time.perf_counter() - t_it
        E, X = here[4], here[5]
        w = np.hstack([blocks.expand(U).reshape(self.N, self.m), E.T.reshape(self.N, self.ne), X.T]).ravel()
        return {"w": w, "lam": None, "cost": cost, "success": success, "status": status, "iterations": iterations}

    def _model_hessian(self, here: tuple) -> np.ndarray:
        """The QP's Hessian: the exact one (the detour's own curvature Gauss-Newton's), each
        eigenvalue by its magnitude (at least MIN_CURVATURE)."""
        J = here[1]
        # LAPACK's dsyevd, as numpy's eigh calls it, without the wrapper's 10 us (a quarter at 6 wires)
        w, V, info = lapack.dsyevd(J.T @ J + self._exact_curvature(*here[6:]))
        if info:
            raise np.linalg.LinAlgError(f"the QP's Hessian has no eigendecomposition (dsyevd: {info})")
        return (V * np.maximum(np.abs(w), MIN_CURVATURE)) @ V.T

    def _qp_solve(self, U: np.ndarray, here: tuple, H: np.ndarray, g: np.ndarray, radius: float) -> tuple:
        """(step, pair multipliers, status, success) of the QP from U within the trust region.

        Where the plan's predicted pairs are already nearer than they keep (c < 0) and the region
        is too small to mend them, the QP has no answer; it is then asked again only not to bring
        them nearer, which the zero step satisfies: a plan is improved where it can be, never
        left as it was for want of a step."""
        d, nu, ok = self._qp_once(U, here, H, g, radius, here[2])
        if not ok and self.P:
            d, nu, ok = self._qp_once(U, here, H, g, radius, np.maximum(here[2], 0.0))
            if ok:
                return d, nu, "ok, pair rows relaxed", True
        if not ok:
            return np.zeros_like(U), self._nu, "qp failed", False
        return d, nu, "ok", True

    def _qp_once(self, U: np.ndarray, here: tuple, H: np.ndarray, g: np.ndarray, radius: float,
                 c: np.ndarray) -> tuple:  # fmt: skip
        """(step, pair multipliers, whether it is one) of the QP min 1/2 d'Hd + g'd with the pair
        rows C d >= -c."""
        C = here[3]
        lb, ub = np.maximum(-1.0 - U, -radius), np.minimum(1.0 - U, radius)
        qp = self._qp_buffer.put("lbx", lb).put("ubx", ub)
        if H is not self._qp_put[0] or g is not self._qp_put[1]:  # new only after a step is taken
            qp.put("h", H).put("g", g)
            self._qp_put = (H, g)
        if self.P:
            qp.put("a", C).put("lba", -c)
        d, lam_a = qp.run("x", "lam_a")
        nu = lam_a if self.P else self._nu
        # a buffer's call leaves no statistics: whether the answer is one is checked here (NaN
        # compares false, so a non-finite answer is none)
        ok = bool(np.all((d >= lb - QP_TOL) & (d <= ub + QP_TOL)) and (not self.P or np.all(C @ d >= -c - QP_TOL)))
        return d, nu, ok

    def _linearised(self, U: np.ndarray, p) -> tuple:
        """(r, dr/dU, c, dc/dU, fields, states, and the Hessian's parts) of the plan U (the QP's
        voltages: see ``_MoveBlocks``), as numpy values (copies), the pair rows' multipliers those
        of the last QP taken."""
        b = self.blocks
        r, J, c, C, E, X, HZ, Z = self._evaluate(self.linearise, b.expand(U), self._nu, p)
        nz, nv = self.nx // self.n + 2, Z.shape[1]  # the blocks of HZ, side by side, stacked as Z's
        HZ = HZ.reshape(nz, -1, nv).transpose(1, 0, 2).reshape(Z.shape)
        return r.ravel(), J, c.ravel(), C, E, X, HZ, Z

    def _evaluate(self, f: ca.Function, *args) -> list[np.ndarray]:
        """f's results at args, as numpy arrays, through f's buffer."""
        if f.name() not in self._buffers:
            self._buffers[f.name()] = Buffer(f)
        return self._buffers[f.name()](*args)

    @property
    def _trial_buffer(self) -> Buffer:
        """The trial's buffer: inputs U and p, output r (the cost residuals)."""
        b = self._buffers.get("trial")
        if b is None:
            b = self._buffers["trial"] = Buffer(self.trial)
        return b

    @property
    def _qp_buffer(self) -> Buffer:
        b = self._buffers.get("qp")
        if b is None:  # the inputs the QP is never given stay zero: no warm start, no linear term q, p
            b = self._buffers["qp"] = Buffer(self._qp)
            self._qp_put = (None, None)
            b.put("uba", np.full(self.N * self.P, np.inf))
        return b

    def _exact_curvature(self, HZ: np.ndarray, Z: np.ndarray) -> np.ndarray:
        """The exact Hessian of the Lagrangian in U less Gauss-Newton's J'J, in the QP's scale (half
        the cost's): the sum over the wires and stages of Z_b' H_b Z_b, their small Hessians H_b taken
        through the derivatives Z_b of their state and field in U (the cost's residuals' own
        curvature is none but the detour's, which is left to J'J)."""
        return 0.5 * Z.T @ HZ


class _MoveBlocks:
    """Move blocking: the plan's voltages free in ``count`` stages, the first count - 1 each and the
    last held over the rest of the horizon, so that the QP (its Hessian's eigendecomposition and
    its solve, cubic in its size) and the derivatives carried over the stages have count * m
    voltages, while the prediction and its cost run over all N stages. A plan so blocked, shifted
    by one stage, is again so blocked."""

    def __init__(self, N: int, m: int, count: int) -> None:
        self.N, self.m, self.count = N, m, count
        self.stage_block = np.minimum(np.arange(N), count - 1)  # the block of every stage
        self.sizes = np.bincount(self.stage_block, minlength=count).astype(float)

    @property
    def blocked(self) -> bool:
        return self.count < self.N

    def expand(self, v: np.ndarray) -> np.ndarray:
        """Every stage's voltages (N*m) from the blocks' (count*m)."""
        return v if not self.blocked else v.reshape(self.count, self.m)[self.stage_block].ravel()

    def project(self, U: np.ndarray) -> np.ndarray:
        """The blocks' voltages nearest a plan of every stage's: the mean over a block's stages."""
        if not self.blocked:
            return U
        sums = np.add.reduceat(U.reshape(self.N, self.m), np.arange(self.count), axis=0)
        return (sums / self.sizes[:, None]).ravel()


def _shifted(v: np.ndarray, per_stage: int) -> np.ndarray:
    """Stage-wise values one stage on, as the plan is; the last stage's repeated."""
    if not per_stage or v.size <= per_stage:
        return v.copy()
    return np.concatenate([v[per_stage:], v[-per_stage:]])


def _wire_terms(pr: RTIProblem) -> tuple:
    """One wire's stage in SX: (z = its state and field, its parameters, its heading (the AC
    model's, else unused), its next state, its alignment term (the heading change the DC torque
    makes in a step))."""
    model, k = pr.model, pr.nx // pr.n
    z, wp, th_ac = ca.SX.sym("z", k + 2), ca.SX.sym("wire", len(WIRE_PARAMETERS)), ca.SX.sym("theta")
    step = _wire_step(model, pr.full, pr.substeps)
    x, e = z[:k], z[k:]
    nxt, th = (step(x, e, wp), x[2]) if pr.full else (step(x, th_ac, e, wp), th_ac)
    par = {name: wp[i] for i, name in enumerate(WIRE_PARAMETERS)}
    a = physics.alignment_rate(th, e[0] * E_REF, e[1] * E_REF, par["kappa"], par["eps_fluid"], par["viscosity"])
    return z, wp, th_ac, nxt, a * model.dt


def _wire_jacobian(pr: RTIProblem) -> ca.Function:
    """(z = one wire's state and field, its parameters, its heading (the AC model's, else unused))
    -> the derivatives in z of its next state and of its alignment term."""
    z, wp, th_ac, nxt, a = _wire_terms(pr)
    derivatives = [ca.densify(ca.jacobian(nxt, z)), ca.densify(ca.jacobian(a, z))]
    return ca.Function("wire_jacobian", [z, wp, th_ac], derivatives)


def _wire_curvature(pr: RTIProblem) -> ca.Function:
    """(z = one wire's state and field, its step's multipliers, its alignment term's, its
    parameters, its heading (the AC model's, else unused), Z_b = the derivatives of z in the QP's
    voltages) -> H Z_b, H the Hessian in z of lambda' step(z) + mu a(z): a few entries, where the
    horizon's own Hessian in U did not build. The product is here, in scalar code mapped over the
    wires and stages: as one MX product of the blocks it cost a 16-wire linearisation 23 % more,
    batched in numpy 0.3 ms a 6-wire step (docs/controllers.md)."""
    z, wp, th_ac, nxt, a = _wire_terms(pr)
    lam, mu = ca.SX.sym("lam", nxt.shape[0]), ca.SX.sym("mu")
    Zb = ca.SX.sym("Zb", z.shape[0], pr.blocks.count * pr.m)
    ell = ca.dot(lam, nxt) + mu * a
    return ca.Function("wire_curvature", [z, lam, mu, wp, th_ac, Zb], [ca.densify(ca.mtimes(ca.hessian(ell, z)[0], Zb))])


def _dense_qp(nv: int, nc: int) -> ca.Function:
    """min 1/2 d'Hd + g'd over box bounds and nc general rows, H dense and positive definite, by
    DAQP's dual active set: called through a buffer it took 0.2 ms for 30 voltages where qpOASES
    took 1.3 ms, most of that the call itself (its answers the same to 1e-11)."""
    return ca.conic("rti_qp", "daqp", {"h": ca.Sparsity.dense(nv, nv), "a": ca.Sparsity.dense(nc, nv)},
                    {"error_on_fail": False})  # fmt: skip


def compile_rti(problems: list[RTIProblem]) -> None:
    """Compile the problems' linearisations together, their C compiled side by side."""
    pending = [pr for pr in problems if pr.to_compile is not None]
    results = iter(compiled_functions([item for pr in pending for item in pr.to_compile]))
    for pr in pending:
        pr.use_compiled([next(results) for _ in pr.to_compile])
