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
  (``NominalModel.full_step``). The paper predicts the headings by the AC rotation alone (Eq. 7)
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
- Solver: multiple shooting over SX functions, the field at every wire lifted into variables
  (it halves the Hessian's cost), solved by fatrop (an interior-point method that exploits the
  stage structure; the variable and constraint layout below is what it is told) or IPOPT. For
  six wires fatrop's median solve was 12.5 ms, IPOPT's 19 ms. CasADi's sqpmethod diverged on
  this problem, and a Gauss-Newton SQP, faster per step, did not converge on the stiff heading
  dynamics: its poor solutions cost 75 % more steps. ``max_iter`` is an iteration budget: the
  closed loop hardly changes between 25 and 50 iterations, the p95 solve time halves. The
  solver is built once in ``reset()``; ``step()`` sets the parameters (observed poses, targets,
  weights) and a warm start: the previous plan shifted by one step, its fields and states
  re-simulated from the observed poses so that the guess is feasible.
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
from controller_service.nominal import NominalModel
from plant_fmu import physics

__all__ = ["MPCController", "MPCProblem", "MPCSettings"]

UM = 1e-6
E_REF = 1e5  # V/m: the unit of the lifted field variables
RK4_STABLE = 2.5  # |lambda| h below which classic RK4 is stable (the bound is 2.785)
MU_INIT = 1e-3  # initial barrier parameter: the warm start is close to the solution

_CHOICES = {
    "heading_model": ("full", "ac"),
    "alignment": ("auto", "hard", "soft"),
    "weighting": ("mobility", "none"),
    "solver": ("fatrop", "ipopt"),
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
    solver: str = "fatrop"  # "fatrop" | "ipopt"
    max_iter: int = 25  # solver iterations per step: a budget, the last iterate is used
    tol: float = 1e-4  # solver tolerance
    max_solve_time_s: float = 1.0  # wall time of one solve; the solver's process is killed beyond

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
            if kind is int:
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
            elif value not in _CHOICES[key]:
                choices = ", ".join(repr(c) for c in _CHOICES[key])
                raise ValueError(f"{where}: must be one of {choices}, got {value!r}")
            kw[key] = value
        s = cls(**kw)
        if s.q_position + s.q_terminal <= 0:
            raise ValueError("controller.q_position: q_position + q_terminal must be > 0")
        if s.tol <= 0:
            raise ValueError("controller.tol: must be > 0")
        if s.max_solve_time_s <= 0:
            raise ValueError("controller.max_solve_time_s: must be > 0")
        return s


class MPCProblem:
    """The multiple-shooting NLP of Eq. 10 for one scenario, built once.

    Decision vector ``w = [U_0, E_0, X_1, U_1, E_1, X_2, ..., U_{N-1}, E_{N-1}, X_N]``: voltages
    divided by u_bound (bounds +-1); the field at every wire, lifted into variables
    ``E_j = [E_x, E_y] / E_REF`` with the constraint E_j = B(p_j) u_j (this halves the cost of
    the Hessian against substituting it into the dynamics); positions in um and, with the full
    model, headings in rad. Parameters ``[X_0, theta_0, targets (um), per-wire weights]``.
    Constraints stage by stage: the dynamics X_{j+1} - F(X_j, E_j), then the field of stage j,
    then (hard alignment) E_perp of stage j = 0. That is the stage-wise layout fatrop is given:
    stage 0 has no state variables (X_0 is a parameter) and (U_j, E_j) are its controls.
    """

    def __init__(self, model: NominalModel, s: MPCSettings) -> None:
        self.model, self.s = model, s
        n, m, N = model.n_wires, model.n_electrodes, s.horizon
        self.n, self.m, self.N = n, m, N
        self.full = s.heading_model == "full"
        if s.alignment == "hard" and self.full:
            raise ValueError('controller.alignment: "hard" needs heading_model = "ac"')
        if s.alignment == "hard" and n >= m:
            raise ValueError(
                f'controller.alignment: "hard" with {n} wires on {m} electrodes leaves only '
                'zero voltages; use "soft"'
            )
        self.hard = s.alignment == "hard" or (s.alignment == "auto" and not self.full and n < m)
        dt = model.dt
        self.substeps = s.substeps  # of the full model's RK4, chosen for stability if 0
        if self.full and not self.substeps:
            self.substeps = max(1, math.ceil(model.heading_stiffness() * dt / RK4_STABLE))
        self.nx = nx = 3 * n if self.full else 2 * n
        self.nu = nu = m + 2 * n
        ub = model.u_bound
        scale = ca.DM([UM] * (2 * n) + [1.0] * (nx - 2 * n))  # decision units -> SI
        rate = ca.DM(model.heading_rate)

        X0 = ca.SX.sym("X0", nx)
        th0 = ca.SX.sym("theta0", n)
        T = ca.SX.sym("T", 2 * n)
        Wq = ca.SX.sym("Wq", n)
        U = [ca.SX.sym(f"U{j}", m) for j in range(N)]
        E = [ca.SX.sym(f"E{j}", 2 * n) for j in range(N)]
        X = [ca.SX.sym(f"X{j + 1}", nx) for j in range(N)]

        def field(x, u):
            """B(p) u at every wire, in E_REF, for a state x and voltages u in decision units."""
            ex, ey = model.fields(x[: 2 * n] * UM, u * ub)
            return ca.vertcat(ex, ey) / E_REF

        def stage(x, e, j):
            """Stage j in decision units: the next state and the alignment term (or None)."""
            xs = x * scale
            ex, ey = e[:n] * E_REF, e[n:] * E_REF
            if self.full:
                th = xs[2 * n :]
                nxt = model.pose_step(xs, ex, ey, self.substeps) / scale
            else:  # the paper's Eq. 7 headings, Eq. 9 positions
                th = th0 + rate * (j * dt)
                v = model.pose_rate(ca.vertcat(xs, th), ex, ey)[: 2 * n]
                nxt = (xs + dt * v) / scale
            if self.hard:
                return nxt, ca.cos(th) * e[n:] - ca.sin(th) * e[:n]  # E_perp = 0
            if s.w_alignment > 0:
                rates = physics.alignment_rate(
                    th, ex, ey, model.kappa, model.eps_fluid, model.viscosity
                )
                return nxt, rates * dt  # heading change in one step by the DC torque, rad
            return nxt, None

        wq = ca.vertcat(Wq, Wq)
        cost, g = 0, []
        x_prev = X0
        for j in range(N):
            nxt, align = stage(x_prev, E[j], j)
            g.append(X[j] - nxt)
            g.append(E[j] - field(x_prev, U[j]))
            if self.hard:
                g.append(align)
            elif align is not None:
                cost += s.w_alignment * ca.sumsqr(align)
            q = s.q_position + (s.q_terminal if j == N - 1 else 0.0)
            cost += q * ca.sumsqr(wq * (X[j][: 2 * n] - T))
            cost += s.r_voltage * ub * ub * ca.sumsqr(U[j])
            x_prev = X[j]
        w = ca.vertcat(*[v for j in range(N) for v in (U[j], E[j], X[j])])
        p = ca.vertcat(X0, th0, T, Wq)
        g = ca.vertcat(*g)
        self.nw, self.ng = w.shape[0], g.shape[0]
        self.lbx = np.full(self.nw, -np.inf)
        self.ubx = np.full(self.nw, np.inf)
        for j in range(N):
            o = j * (nu + nx)
            self.lbx[o : o + m] = -1.0
            self.ubx[o : o + m] = 1.0

        # fields and states of a voltage plan, simulated from X_0: the warm start
        Useq = ca.SX.sym("Useq", m, N)
        sim_e, sim_x, xk = [], [], X0
        for j in range(N):
            ek = field(xk, Useq[:, j])
            xk = stage(xk, ek, j)[0]
            sim_e.append(ek)
            sim_x.append(xk)
        self.simulate = ca.Function(
            "simulate", [Useq, X0, th0], [ca.horzcat(*sim_e), ca.horzcat(*sim_x)]
        )

        nlp = {"x": w, "p": p, "f": cost, "g": g}
        if s.solver == "fatrop":
            opts = {
                "print_time": False,
                "expand": True,
                "structure_detection": "manual",
                "N": N,
                "nx": [0] + [nx] * N,
                "nu": [nu] * N + [0],
                "ng": [2 * n + (n if self.hard else 0)] * N + [0],
                "fatrop": {"print_level": 0, "max_iter": s.max_iter, "tol": s.tol,
                           "mu_init": MU_INIT},
            }
        else:
            opts = {
                "print_time": False,
                "ipopt": {"print_level": 0, "sb": "yes", "max_iter": s.max_iter, "tol": s.tol,
                          "acceptable_tol": 10 * s.tol, "warm_start_init_point": "yes",
                          "mu_init": MU_INIT, "max_wall_time": 0.5 * s.max_solve_time_s},
            }
        self.solver = ca.nlpsol("mpc", s.solver, nlp, opts)
        self._child: _SolverChild | None = None

    # ---- vectors -------------------------------------------------------------------------------

    def split(self, w) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(U (N, m) voltages / u_bound, E (N, 2n) fields / E_REF, X (N, nx) states) of w."""
        blk = np.asarray(w, dtype=float).reshape(self.N, self.nu + self.nx)
        return blk[:, : self.m], blk[:, self.m : self.nu], blk[:, self.nu :]

    def initial_guess(self, U, x0, theta0) -> np.ndarray:
        """Decision vector of the plan U (N, m), its fields and states simulated from x0."""
        E, X = (np.asarray(v).T for v in self.simulate(np.asarray(U).T, x0, theta0))
        return np.hstack([U, E, X]).ravel()

    # ---- solving -------------------------------------------------------------------------------

    def solve(self, w0, p, lam=None) -> dict:
        """One NLP solve from w0; the result as numpy values and the solver's verdict."""
        kw = dict(x0=w0, p=p, lbx=self.lbx, ubx=self.ubx, lbg=0.0, ubg=0.0)
        if lam is not None and self.s.solver == "ipopt":
            kw.update(lam_x0=lam[0], lam_g0=lam[1])
        res, st = self._run(kw)
        status = st.get("unified_return_status" if self.s.solver == "fatrop" else "return_status")
        return {
            "w": np.asarray(res["x"], dtype=float).ravel(),
            "lam": (np.asarray(res["lam_x"], dtype=float).ravel(),
                    np.asarray(res["lam_g"], dtype=float).ravel()),
            "cost": float(res["f"]),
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
        return self._child.solve(kw, self.s.max_solve_time_s, self.s.solver)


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

    def reset(self, scenario) -> None:
        # A scenario written for another controller (this one swapped in) gives the defaults.
        own = scenario.controller if scenario.controller.get("name") == self.name else {}
        self.settings = MPCSettings.from_controller(own)
        self.model = NominalModel(scenario)
        self.problem = MPCProblem(self.model, self.settings)
        t = scenario.targets_m() / UM
        self._targets = np.concatenate([t[:, 0], t[:, 1]])
        if self.settings.weighting == "mobility":
            w = np.mean(self.model.zeta_par) / self.model.zeta_par
        else:
            w = np.ones(self.model.n_wires)
        self._weights = w
        self._plan = None  # the last plan's voltages / u_bound, (N, m)
        self._lam = None

    def step(self, observation: Observation) -> Command:
        t0 = time.perf_counter()
        pr, ub = self.problem, self.model.u_bound
        if self._plan is None:
            plan = np.zeros((pr.N, pr.m))
        else:  # the last plan, one step on
            plan = np.vstack([self._plan[1:], self._plan[-1:]])
        extra: dict = {"solver": self.settings.solver}
        u_scaled, cost = None, None
        try:
            theta = np.asarray(observation.theta_rad, dtype=float).reshape(pr.n)
            x0 = np.concatenate([observation.x_m, observation.y_m]).astype(float) / UM
            if pr.full:
                x0 = np.concatenate([x0, theta])
            p = np.concatenate([x0, theta, self._targets, self._weights])
            if not np.all(np.isfinite(p)):
                raise ValueError("the observation is not finite")
            w0 = pr.initial_guess(plan, x0, theta)
            if not np.all(np.isfinite(w0)):  # NaN in fatrop's KKT system stalls it for good
                raise ValueError("the initial guess is not finite")
            r = pr.solve(w0, p, self._lam)
            extra["iterations"] = r["iterations"]
            if np.all(np.isfinite(r["w"])):
                U = pr.split(r["w"])[0]
                u_scaled = U[0]
                cost = r["cost"] if math.isfinite(r["cost"]) else None
                self._plan, self._lam = U, r["lam"]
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
        diag = Diagnostics(
            solve_time_s=time.perf_counter() - t0, cost=cost, status=status, extra=extra
        )
        ahead = None if self._plan is None else np.clip(np.nan_to_num(self._plan[1:] * ub), -ub, ub)
        return Command(u, 1.0, diag, plan_u_V=ahead)
