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

import casadi as ca
import numpy as np

from controller_service.compiled import CompileError, compiled_functions
from controller_service.mpc.problem import GAINS_PER_FIELD_MODEL, MPCProblem, _Dynamics, _Symbols
from controller_service.mpc.settings import MPCSettings
from controller_service.nominal import NominalModel

__all__ = ["RTIProblem", "compile_rti"]

QP_MAX_ITER = 200  # active-set changes of one QP: a bound on its work, never reached in the benches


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

    def solve(self, w0, p, lam=None) -> dict:
        """One real-time iteration from the plan in w0: the new plan, in w0's layout."""
        U0 = self.split(w0)[0].ravel()
        r, J, c, C, E, X = (np.asarray(v, dtype=float) for v in self.linearise(U0, p))
        r = r.ravel()
        H, g = J.T @ J, J.T @ r
        # a trust region: full Gauss-Newton steps jump between the voltage bounds from one step to
        # the next (the residuals are large, so its Hessian misses much of the curvature)
        step = self.s.rti_step
        kw = dict(h=H, g=g, lbx=np.maximum(-1.0 - U0, -step), ubx=np.minimum(1.0 - U0, step))
        if self.P:
            kw.update(a=C, lba=-c.ravel(), uba=np.inf)
        out = self._qp(**kw)
        stats = self._qp.stats()
        d = np.asarray(out["x"], dtype=float).ravel()
        if not np.all(np.isfinite(d)):
            d = np.zeros_like(U0)
        U = np.clip(U0 + d, -1.0, 1.0)
        # the fields and states are those of the linearisation point: the controller keeps only U
        w = np.hstack([U.reshape(self.N, self.m), E.T.reshape(self.N, self.ne), X.T]).ravel()
        return {
            "w": w,
            "lam": None,
            "cost": float(np.sum((r + J @ d) ** 2)),
            "success": bool(stats.get("success", False)),
            "status": str(stats.get("return_status", "unknown")),
            "iterations": int(stats.get("iter_count", -1)),
        }


def _dense_qp(nv: int, nc: int) -> ca.Function:
    """min 1/2 d'Hd + g'd over box bounds and nc general rows, H dense and positive definite."""
    opts = {"printLevel": "none", "error_on_fail": False, "nWSR": QP_MAX_ITER, "sparse": False}
    return ca.conic("rti_qp", "qpoases", {"h": ca.Sparsity.dense(nv, nv), "a": ca.Sparsity.dense(nc, nv)}, opts)


def compile_rti(problems: list[RTIProblem]) -> None:
    """Compile the problems' linearisations together, their C compiled side by side."""
    pending = [pr for pr in problems if pr.to_compile is not None]
    for pr, result in zip(pending, compiled_functions([pr.to_compile for pr in pending])):
        pr.use_compiled(result)
