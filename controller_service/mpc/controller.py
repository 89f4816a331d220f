"""The MPC controller: each step, the problem's parameters from the observation, a warm start
from the last plan, one solve, and its first voltages; a failed solve falls back on the plan."""

from __future__ import annotations

import math
import time

import numpy as np

from controller_service.base import Command, Controller, Diagnostics, Observation
from controller_service.estimation import ESTIMATED, Observer
from controller_service.mpc.problem import UM, MPCProblem, compile_problems
from controller_service.mpc.rti import RTIProblem, compile_rti
from controller_service.mpc.separation import pair_gaps, separation_parameters, separations
from controller_service.mpc.settings import MPCSettings
from controller_service.nominal import WIRE_PARAMETERS, NominalModel
from controller_service.registry import create_estimator

__all__ = ["MPCController"]

REACH_SAFETY = 1.0  # a pair is near when it could close its gap at its fastest speeds (max |E| anywhere)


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
        kind, compile_all = (RTIProblem, compile_rti) if self.settings.scheme == "rti" else (MPCProblem, compile_problems)
        self.problem = kind(self.model, self.settings, compile_now=False)
        # the same problem with the pairs kept apart, solved only on steps where a pair could come
        # within its separation over the horizon: elsewhere it would cost a third more for nothing
        self.apart = None
        if self.settings.min_separation > 0 and self.model.n_wires > 1:
            self.apart = kind(self.model, self.settings, separation=True, compile_now=False)
            self._reach_per_mobility_um = REACH_SAFETY * self.model.max_field() * self.problem.N * self.model.dt / UM
        compile_all([self.problem] + ([self.apart] if self.apart is not None else []))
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

    # ---- a step --------------------------------------------------------------------------------

    def step(self, observation: Observation) -> Command:
        t0 = time.perf_counter()
        ub = self.model.u_bound
        asked, observation = observation, self._observe(observation)
        pr = self._problem_for(observation)
        if self._plan is None:
            plan = np.zeros((pr.N, pr.m))
        else:  # the last plan, one step on
            plan = np.vstack([self._plan[1:], self._plan[-1:]])
        extra: dict = {"solver": pr.solver_name, "compiled": pr.compiled == "yes", "apart": bool(pr.P)}
        try:
            u_scaled, cost, status = self._solve(pr, observation, plan, extra, t0)
        except Exception as exc:  # a solver failure must never take the control loop down
            u_scaled, cost, status = None, None, f"failed: {type(exc).__name__}: {exc}"
        fallback = u_scaled is None
        if fallback:
            u_scaled, status = self._fall_back(plan, pr.m, status)
        u = np.clip(np.nan_to_num(np.asarray(u_scaled, dtype=float) * ub), -ub, ub)
        self.observer.commanded(asked.step, u, 1.0, extra)
        diag = Diagnostics(solve_time_s=time.perf_counter() - t0, cost=cost, status=status, extra=extra,
                           fallback=fallback)  # fmt: skip
        ahead = None if self._plan is None else np.clip(np.nan_to_num(self._plan[1:] * ub), -ub, ub)
        return Command(u, 1.0, diag, plan_u_V=ahead)

    def _observe(self, observation: Observation) -> Observation:
        """The observer's view of the observation (filtered, predicted), its estimates taken."""
        try:
            observation = self.observer.see(observation)
            if self.observer.learning:
                self._set_parameters(self.observer.parameters())
        except Exception:  # a malformed observation: the step's solve says what is wrong with it
            pass
        return observation

    def _problem_for(self, observation: Observation) -> MPCProblem:
        """The kept-apart problem when a pair could come near over the horizon, else the plain one."""
        try:
            if self._near(np.column_stack([observation.x_m, observation.y_m]).astype(float) / UM):
                return self.apart
        except Exception:  # a malformed observation: the step's solve says what is wrong with it
            pass
        return self.problem

    def _solve(self, pr: MPCProblem, observation: Observation, plan: np.ndarray, extra: dict,
               started: float) -> tuple[np.ndarray | None, float | None, str]:  # fmt: skip
        """(the first voltages / u_bound or None, cost, status) of one solve warm-started from
        plan; the RTI's deadline counts from started, the step's start."""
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
        r = pr.solve(w0, p, self._lam if self._lam_of is pr else None, started)
        extra["iterations"] = r["iterations"]
        if not np.all(np.isfinite(r["w"])):
            return None, None, f"failed ({r['status']}): non-finite solution"
        U = pr.split(r["w"])[0]
        self._plan, self._lam, self._lam_of = U, r["lam"], pr
        cost = r["cost"] if math.isfinite(r["cost"]) else None
        # a finite iterate is used even unconverged: its voltages are within the NLP's variable bounds
        return U[0], cost, "ok" if r["success"] else f"not converged ({r['status']}): last iterate"

    def _fall_back(self, plan: np.ndarray, m: int, why: str) -> tuple[np.ndarray, str]:
        """No usable solve: the previous plan's next voltages, else zero volts; the status says so."""
        self._lam = None
        if self._plan is not None and np.all(np.isfinite(plan[0])):
            self._plan = plan
            return plan[0], f"fallback: {why}; previous plan"
        self._plan = None
        return np.zeros(m), f"fallback: {why}; zero volts"
