"""The MPC's real-time iteration (``scheme = "rti"``): one Gauss-Newton SQP step per control step,
in the manner of acados' RTI, over the same prediction as the full solve.

Each step the shifted last plan is simulated from the observed poses (so the linearisation has no
shooting gaps), the cost's residuals and the kept-apart rows are linearised in the voltages along
that trajectory (condensed: the voltages are the only unknowns), and one dense convex QP, the voltage
bounds and the pair rows its constraints, gives the step to the new plan. Its work is fixed: one
evaluation of the compiled linearisation and one small QP, no iterations to converge, so it answers
within its budget every step. The receding horizon iterates it: each control step refines the plan
the last one left. Why this and not CasADi's sqpmethod: docs/controllers.md.
"""

from __future__ import annotations

import math
import time

import casadi as ca
import numpy as np

from controller_service.compiled import CompileError, compiled_functions
from controller_service.mpc.problem import GAINS_PER_FIELD_MODEL, MPCProblem, _Dynamics, _Symbols
from controller_service.mpc.settings import MPCSettings
from controller_service.nominal import NominalModel

__all__ = ["RTIProblem", "compile_rti"]

QP_MAX_ITER = 200  # active-set changes of one QP: a bound on its work, never reached in the benches
LINE_SEARCH_HALVINGS = 3  # each trial is one evaluation of the linearisation, reused when accepted
MIN_CURVATURE = 1e-3  # the QP's Hessian eigenvalues are raised to this (the cost per (u / u_bound)^2)


class RTIProblem(MPCProblem):
    """The prediction of ``MPCProblem`` solved by one real-time iteration a step.

    It takes the same parameter vector and gives its plan in the same decision layout, so the
    controller steps it as it steps the full solve; ``solve`` ignores the multipliers."""

    def __init__(self, model: NominalModel, s: MPCSettings, separation: bool = False,
                 compile_now: bool = True) -> None:  # fmt: skip
        self.model, self.s = model, s
        self._sizes(separation)
        sym = _Symbols.make(self, GAINS_PER_FIELD_MODEL[s.field_model])
        dyn = _Dynamics(self, sym)
        gains = sym.gains()
        self._bounds(self.N * (self.nu + self.nx), 0, np.zeros(0, dtype=bool))
        self.wires = model.wire_parameter_matrix().ravel(order="F")
        self.simulate = self._simulator(sym, dyn, gains)
        self.linearise = self._linearisation(sym, dyn, sym.parameters(gains))
        self.solver_name, self.compiled, self._child = "rti", "no (compile = false)", None
        name = f"mpc_rti_{self.n}w_{model.rows}x{model.cols}" + ("_apart" if self.P else "")
        self.to_compile = (name, self.linearise) if s.compile else None
        self._qp = _dense_qp(self.N * self.m, self.N * self.P)
        self._curvature: np.ndarray | None = None  # the residuals' curvature learnt (_secant_update)
        self._buffer: _Buffer | None = None
        if compile_now:
            compile_rti([self])

    def _linearisation(self, sym: _Symbols, dyn: _Dynamics, p: ca.MX) -> ca.Function:
        """(U stacked by stage, parameters) -> the cost residuals r (cost = |r|^2), dr/dU, the pair
        rows c >= 0 of stages 1..N, dc/dU, and the simulated fields and states (N columns)."""
        s, n, N, m, ub = self.s, self.n, self.N, self.m, self.model.u_bound
        Uv = ca.MX.sym("U", N * m)
        wq = ca.vertcat(sym.Wq, sym.Wq)
        res, rows, es, xs = [], [], [], []
        xk = sym.X0
        for j in range(N):
            uj = Uv[j * m : (j + 1) * m]
            ek = dyn.field(xk, uj)
            xk, align = dyn.stage(xk, ek, j)
            q = s.q_position + (s.q_terminal if j == N - 1 else 0.0)
            res.append(math.sqrt(q) * wq * (xk[: 2 * n] - sym.T))
            res.append(math.sqrt(s.r_voltage) * ub * uj)
            if align is not None:  # soft alignment (hard is refused with this scheme)
                res.append(math.sqrt(s.w_alignment) * align)
            if self.P:
                rows.append(dyn.apart(xk))
            es.append(ek if self.lift else ca.MX(0, 1))
            xs.append(xk)
        r, c = ca.vertcat(*res), ca.vertcat(*rows) if rows else ca.MX(0, 1)
        return ca.Function(
            "rti_linearisation", [Uv, p],
            [r, ca.densify(ca.jacobian(r, Uv)), c, ca.densify(ca.jacobian(c, Uv)), ca.horzcat(*es), ca.horzcat(*xs)],
        )  # fmt: skip: per-wire functions mapped, as the full NLP's, so its C stays small

    def use_compiled(self, result) -> None:
        if isinstance(result, CompileError):
            self.compiled = f"no: {result}"
        else:
            self.linearise, self.compiled = result, "yes"
        self.to_compile = None
        self._buffer = None

    def solve(self, w0, p, lam=None) -> dict:
        """Real-time iterations from the plan in w0, up to ``rti_iterations`` and none begun that
        would end past ``rti_time_s``: the best plan found, in w0's layout."""
        t0 = time.perf_counter()
        s = self.s
        U = self.split(w0)[0].ravel()
        S = self._shifted_curvature()
        here = self._linearised(U, p)
        cost = float(here[0] @ here[0])
        iterations, last, status, success = 0, 0.0, "no iteration", True
        while iterations < s.rti_iterations:
            if iterations and time.perf_counter() - t0 + last > s.rti_time_s:
                break
            t_it = time.perf_counter()
            d, status, success = self._qp_step(U, here, S)
            trial, there, trial_cost = self._line_search(U, d, cost, p)
            S = _secant_update(S, trial - U, here[1], there[0], there[1])
            iterations += 1
            last = time.perf_counter() - t_it
            if trial_cost >= cost:  # no descent along this step: the plan stays as it was
                break
            U, here, cost = trial, there, trial_cost
        self._curvature = S
        E, X = here[4], here[5]
        w = np.hstack([U.reshape(self.N, self.m), E.T.reshape(self.N, self.ne), X.T]).ravel()
        return {"w": w, "lam": None, "cost": cost, "success": success, "status": status, "iterations": iterations}

    def _linearised(self, U: np.ndarray, p) -> tuple:
        """(r, dr/dU, c, dc/dU, fields, states) of the plan U, as numpy values (copies)."""
        if self._buffer is None:
            self._buffer = _Buffer(self.linearise)
        return self._buffer(U, p)

    def _qp_step(self, U: np.ndarray, here: tuple, S: np.ndarray) -> tuple[np.ndarray, str, bool]:
        """The QP's step from U: Gauss-Newton J'J plus the learnt curvature S of the residuals,
        made positive definite; box bounds within the trust region ``rti_step``; pair rows."""
        r, J, c, C = here[:4]
        w, V = np.linalg.eigh(J.T @ J + S)
        H = (V * np.maximum(w, MIN_CURVATURE)) @ V.T
        step = self.s.rti_step
        kw = dict(h=H, g=J.T @ r, lbx=np.maximum(-1.0 - U, -step), ubx=np.minimum(1.0 - U, step))
        if self.P:
            kw.update(a=C, lba=-c, uba=np.inf)
        d = np.asarray(self._qp(**kw)["x"], dtype=float).ravel()
        stats = self._qp.stats()
        if not np.all(np.isfinite(d)):
            d = np.zeros_like(U)
        return d, str(stats.get("return_status", "unknown")), bool(stats.get("success", False))

    def _line_search(self, U: np.ndarray, d: np.ndarray, cost: float, p) -> tuple[np.ndarray, tuple, float]:
        """(plan, its linearisation, its cost): the first of d, d/2, d/4, d/8 that lowers
        the true cost, else the last tried. The QP's model can be far off (docs/controllers.md), so
        a step is taken only where the prediction itself says it is better; a shorter step keeps the
        linearised pair rows (zero satisfies them)."""
        a = 1.0
        for _ in range(LINE_SEARCH_HALVINGS + 1):
            trial = np.clip(U + a * d, -1.0, 1.0)
            there = self._linearised(trial, p)
            trial_cost = float(there[0] @ there[0])
            if trial_cost < cost:
                break
            a *= 0.5
        return trial, there, trial_cost

    def _shifted_curvature(self) -> np.ndarray:
        """The curvature learnt so far, shifted one stage on as the plan is (the new last stage's
        unknown): the iterations of one control step continue those of the last."""
        nv, m = self.N * self.m, self.m
        S = np.zeros((nv, nv))
        if self._curvature is not None:
            S[: nv - m, : nv - m] = self._curvature[m:, m:]
        return S


class _Buffer:
    """A CasADi function evaluated into numpy arrays it writes in place: called the usual way, its
    DM results' conversion to numpy took 2 ms for six wires, the evaluation itself microseconds.
    Every input and output must be dense (the linearisation's are)."""

    def __init__(self, f: ca.Function) -> None:
        self.buffer, self.evaluate = f.buffer()
        # CasADi is column-major: a C-ordered (columns, rows) array holds the matrix transposed
        self.args = [np.zeros((f.size2_in(i), f.size1_in(i))) for i in range(f.n_in())]
        self.res = [np.zeros((f.size2_out(i), f.size1_out(i))) for i in range(f.n_out())]
        for i, a in enumerate(self.args):
            self.buffer.set_arg(i, memoryview(a))
        for i, a in enumerate(self.res):
            self.buffer.set_res(i, memoryview(a))
        if not all(f.sparsity_in(i).is_dense() for i in range(f.n_in())) or not all(
            f.sparsity_out(i).is_dense() for i in range(f.n_out())
        ):
            raise ValueError(f"{f.name()}: every input and output must be dense")

    def __call__(self, *args) -> tuple:
        for a, v in zip(self.args, args):
            a.T[...] = np.asarray(v, dtype=float).reshape(a.T.shape, order="F")
        self.evaluate()
        out = [a.T.copy() for a in self.res]
        return (out[0].ravel(), out[1], out[2].ravel(), out[3], out[4], out[5])


def _secant_update(S: np.ndarray, s: np.ndarray, J: np.ndarray, r_new: np.ndarray, J_new: np.ndarray) -> np.ndarray:
    """S after a symmetric rank-one update toward the residuals' curvature along the step s taken:
    S s = (J_new - J)' r_new, the structured secant condition of large-residual least squares
    (Dennis, Gay and Welsch's NL2SOL), for what Gauss-Newton's J'J leaves out."""
    v = (J_new - J).T @ r_new - S @ s
    den = float(v @ s)
    if not (np.all(np.isfinite(v)) and abs(den) > 1e-8 * np.linalg.norm(v) * np.linalg.norm(s) > 0):
        return S
    return S + np.outer(v, v) / den


def _dense_qp(nv: int, nc: int) -> ca.Function:
    """min 1/2 d'Hd + g'd over box bounds and nc general rows, H dense and positive definite."""
    opts = {"printLevel": "none", "error_on_fail": False, "nWSR": QP_MAX_ITER, "sparse": False}
    return ca.conic("rti_qp", "qpoases", {"h": ca.Sparsity.dense(nv, nv), "a": ca.Sparsity.dense(nc, nv)}, opts)


def compile_rti(problems: list[RTIProblem]) -> None:
    """Compile the problems' linearisations together, their C compiled side by side."""
    pending = [pr for pr in problems if pr.to_compile is not None]
    for pr, result in zip(pending, compiled_functions([pr.to_compile for pr in pending])):
        pr.use_compiled(result)
