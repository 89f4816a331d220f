"""Estimation: what a model-based controller does not know, learnt from what it sees.

Two objects over the one ``NominalModel``, as do-mpc keeps its estimator apart from the controller:

- an ``Estimator`` (registered by name, like the controllers) keeps per-wire estimates of
  zeta_par, zeta_perp, epsilon and kappa with their uncertainty. It is fed pairs of consecutive
  measured poses and the voltages the controller commanded between them; the field comes from
  the model and those voltages, never from the plant. ``rls`` is recursive least squares on the
  model's own one-step prediction (below).
- an ``Observer`` stands between the observations and the controller: it owns the estimator and,
  when the scenario's ``[sensing]`` says the poses are measured by a camera (noise, latency,
  dropouts), a filter for the poses themselves. The controller predicts from the observer's pose
  and with its parameters.

The ``rls`` estimator. A wire's pose one step on is x' = F(x, E; theta), F the model's RK4 step of
the full motion (``NominalModel.pose_step``: velocity along and across the wire, AC rotation and
DC alignment) with the field E = B(x) u held over the step. The velocity is linear in zeta_par and
zeta_perp for a given field and heading, and the heading rate linear in epsilon and kappa, so F is
nearly linear in theta = (zeta_par, zeta_perp, epsilon, kappa); the estimator linearises F at its
current estimate (H = dF/dtheta, 3 x 4, by CasADi) and updates theta and its covariance P by the
recursive least-squares (Kalman) step with the residual x'_measured - F(x_measured, E; theta):

    S = H P H' + R,   K = P H' S^-1,   theta += K r,   P = (I - K H) P (I - K H)' + K R K'

R is the step's noise: the plant's Brownian motion over dt (``physics.brownian_coefficients``) and
the camera's noise at both ends. With a camera the step starts from the observer's filtered pose: a noisy
measured heading at the start would read as a DC torque that did not happen. A residual beyond
``GATE_CHI2`` (a command the twin did not apply, a wire swapped for another in the camera's view)
is not learnt from. The prior is the nominal value with a standard deviation of ``prior`` times
it, and estimates stay within ``[1 / RANGE, RANGE]`` times the nominal value (kappa at most
KAPPA_RANGE times it), so that the controllers' fixed RK4 substeps stay stable.

A parameter only becomes known when the run excites it: zeta_perp needs a field across the wire,
kappa a field at an angle to it; until then its uncertainty stays at the prior.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from functools import lru_cache
from typing import ClassVar

import casadi as ca
import numpy as np

from controller_service.base import Observation
from controller_service.nominal import NominalModel
from nanowire_core.scenario import Sensing
from plant_fmu import physics

__all__ = ["ESTIMATED", "Estimate", "Estimator", "NoEstimator", "Observer", "RLSEstimator", "sensing_of"]

ESTIMATED = ("zeta_par", "zeta_perp", "epsilon", "kappa")
GATE_CHI2 = 50.0  # r' S^-1 r beyond this (3 degrees of freedom: p < 1e-10 for Gaussian noise) is not used
RANGE = 3.0  # estimates stay within nominal / RANGE .. nominal * RANGE
KAPPA_RANGE = 2.0  # kappa at most this times nominal: the RK4 substeps are chosen for it
MODEL_ERROR = 0.02  # relative error of one predicted step beyond the parameters (field model, Euler)
RESTART_SIGMA = 5.0  # a wire's pose filter restarts from a measurement this many sigma off its prediction


def sensing_of(scenario) -> Sensing:
    """The scenario's [sensing], or exact sensing when it has none."""
    return getattr(scenario, "sensing", None) or Sensing()


@dataclass
class Estimate:
    """Per-wire estimates (4, n) in the order of ESTIMATED, their standard deviations, and how
    many measured steps they have learnt from."""

    values: np.ndarray
    std: np.ndarray
    updates: int = 0

    def to_message(self) -> dict:
        """The JSON form that goes on the bus and into recordings (6 significant digits)."""
        out: dict = {"updates": int(self.updates)}
        for k, name in enumerate(ESTIMATED):
            out[name] = [float(f"{v:.6g}") for v in self.values[k]]
            out[f"{name}_std"] = [float(f"{v:.3g}") for v in self.std[k]]
        return out


class Estimator(ABC):
    """Base class: subclasses set ``name`` and implement reset and learn."""

    name: ClassVar[str] = ""

    @abstractmethod
    def reset(self, model: NominalModel, scenario, sensing: Sensing) -> None:
        """Start from the model's nominal parameters."""

    @abstractmethod
    def learn(self, before: np.ndarray, after: np.ndarray, fields: np.ndarray, ac_scale: float,
              wires: np.ndarray, before_var: np.ndarray | None = None) -> None:  # fmt: skip
        """One measured step of the wires in ``wires`` (bool mask, n): poses (n, 3) [x, y, theta]
        before and after it, in m and rad, in the fields (n, 2) V/m the model says were applied.
        ``before_var`` (n, 3): the variance of the poses before, when they are filtered ones
        (None: measured, with the camera's noise)."""

    @abstractmethod
    def estimate(self) -> Estimate:
        """The current estimates."""


class NoEstimator(Estimator):
    """The nominal parameters, never changed: what a controller without an estimator predicts with."""

    name = "none"

    def reset(self, model: NominalModel, scenario, sensing: Sensing) -> None:
        self._values = _nominal(model)

    def learn(self, before, after, fields, ac_scale, wires, before_var=None) -> None:
        pass

    def estimate(self) -> Estimate:
        return Estimate(self._values.copy(), np.zeros_like(self._values), 0)


def _nominal(model: NominalModel) -> np.ndarray:
    return np.vstack([np.broadcast_to(getattr(model, k), (model.n_wires,)) for k in ESTIMATED]).astype(float)


def step_noise(model: NominalModel, scenario) -> np.ndarray:
    """Per-wire variances (n, 3) that one step adds to x, y, theta: the plant's Brownian motion
    (when the scenario has noise), with a floor for exact runs."""
    p = scenario.plant_parameters(nominal=True)
    var = np.zeros((model.n_wires, 3))
    if scenario.run.noise:
        d_t, d_r = physics.brownian_coefficients(p["length"], p["diameter"], model.viscosity, p["temperature"])
        d_t, d_r = physics.as_array(d_t), physics.as_array(d_r)
        var += np.column_stack([2 * d_t * model.dt, 2 * d_t * model.dt, 2 * d_r * model.dt])
    return np.maximum(var, np.array([1e-18, 1e-18, 1e-10]))


def camera_noise(sensing: Sensing) -> np.ndarray:
    """Variances (3,) of one measured x, y, theta."""
    return np.array([(sensing.position_noise_um * 1e-6) ** 2] * 2 + [math.radians(sensing.heading_noise_deg) ** 2])


@lru_cache(maxsize=8)
def wire_step_function(model: NominalModel, substeps: int) -> ca.Function:
    """(pose (3, n), field (2, n), parameters (4, n), ac_scale) -> (pose one step on (3, n),
    d pose / d parameters (12, n), column-major 3 x 4 per wire, and d pose_k / d pose_k (3, n)),
    from ``NominalModel.pose_step``; one per model, shared by its estimator and pose filter."""
    x, e, th, s_ac = ca.SX.sym("x", 3), ca.SX.sym("e", 2), ca.SX.sym("p", 4), ca.SX.sym("ac")
    wires = (th[0], th[1], th[2], th[3], model.eps_fluid, model.viscosity, model.omega_ac, s_ac)
    nxt = model.pose_step(x, e[0], e[1], substeps, wires=wires)
    f = ca.Function("wire_step", [x, e, th, s_ac],
                    [nxt, ca.vec(ca.jacobian(nxt, th)), ca.diag(ca.jacobian(nxt, x))])  # fmt: skip
    return f.map(model.n_wires)


class RLSEstimator(Estimator):
    """Recursive least squares on the model's one-step prediction (see the module docstring)."""

    name = "rls"

    def __init__(self, prior: float = 0.5) -> None:
        self.prior = prior

    def reset(self, model: NominalModel, scenario, sensing: Sensing) -> None:
        n = model.n_wires
        self.model = model
        self.nominal = _nominal(model)
        self.theta = self.nominal.copy()  # (4, n)
        sd = self.prior * np.abs(self.nominal) + 1e-9
        self.P = np.einsum("in,ij->nij", sd**2, np.eye(4))  # (n, 4, 4)
        self.noise = step_noise(model, scenario)
        self.camera = camera_noise(sensing)
        # a zeta or epsilon may be negative (the wire's charge, its sense of rotation): the range
        # keeps the sign, and a parameter whose nominal value is 0 stays 0
        wide = np.vstack([self.nominal[:3] * RANGE, self.nominal[3:] * KAPPA_RANGE])
        self.lo = np.minimum(self.nominal / RANGE, wide)
        self.hi = np.maximum(self.nominal / RANGE, wide)
        self.step_fn = wire_step_function(model, model.stable_substeps(KAPPA_RANGE))
        self.updates = np.zeros(n, dtype=int)

    def learn(self, before, after, fields, ac_scale, wires, before_var=None) -> None:
        wires = np.asarray(wires, dtype=bool) & np.all(np.isfinite(before), axis=1) & np.all(np.isfinite(after), axis=1)
        wires &= np.all(np.isfinite(fields), axis=1)
        if not np.any(wires):
            return
        pred, jac, _ = self.step_fn(np.nan_to_num(before).T, np.nan_to_num(fields).T, self.theta, float(ac_scale))
        pred = np.asarray(pred).T  # (n, 3)
        H = np.asarray(jac).T.reshape(-1, 4, 3).transpose(0, 2, 1)  # (n, 3, 4)
        r = np.nan_to_num(after) - pred
        r[:, 2] = _wrap(r[:, 2])
        # the step's noise, the camera's at the end, the start's (a filtered pose's variance, or
        # the camera's again), and what the model misses of the step itself
        moved = np.abs(pred - np.nan_to_num(before))
        start = self.camera if before_var is None else np.nan_to_num(np.asarray(before_var, dtype=float))
        R = self.noise + self.camera + start + (MODEL_ERROR * moved) ** 2
        Rm = np.einsum("ni,ij->nij", R, np.eye(3))
        S = H @ self.P @ H.transpose(0, 2, 1) + Rm
        Sinv = np.linalg.inv(S)
        chi2 = np.einsum("ni,nij,nj->n", r, Sinv, r)
        use = wires & (chi2 < GATE_CHI2) & np.isfinite(chi2)
        K = self.P @ H.transpose(0, 2, 1) @ Sinv  # (n, 4, 3)
        dtheta = np.einsum("nij,nj->ni", K, r).T  # (4, n)
        I_KH = np.eye(4)[None] - K @ H
        P_new = I_KH @ self.P @ I_KH.transpose(0, 2, 1) + K @ Rm @ K.transpose(0, 2, 1)
        self.theta = np.where(use[None, :], np.clip(self.theta + dtheta, self.lo, self.hi), self.theta)
        self.P = np.where(use[:, None, None], 0.5 * (P_new + P_new.transpose(0, 2, 1)), self.P)
        self.updates += use

    def estimate(self) -> Estimate:
        std = np.sqrt(np.maximum(np.einsum("nii->in", self.P), 0.0))
        return Estimate(self.theta.copy(), std, int(self.updates.min()) if self.updates.size else 0)


def _wrap(a: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):  # a non-finite angle stays non-finite; its wire is not used
        return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


class Observer:
    """The poses and parameters a model-based controller predicts with (module docstring).

    Call ``see`` with each observation, then ``commanded`` with the voltages answered to it. With
    exact sensing and no estimator it returns every observation unchanged.
    """

    def __init__(self, model: NominalModel, scenario, estimator: Estimator | None = None) -> None:
        self.model = model
        self.sensing = sensing_of(scenario)
        self.estimator = estimator
        if estimator is not None:
            estimator.reset(model, scenario, self.sensing)
        self.filtering = not self.sensing.exact
        self.latency = self.sensing.latency_steps
        self._commands: dict[int, tuple[np.ndarray, float]] = {}
        self._last_measured: tuple[int, np.ndarray, np.ndarray] | None = None  # step, poses, detected
        n = model.n_wires
        self._noise = step_noise(model, scenario)
        self._camera = np.maximum(camera_noise(self.sensing), 1e-20)
        self._post: np.ndarray | None = None  # filtered poses (n, 3) at the measurement's step
        self._post_cov = np.zeros((n, 3))
        self._post_step = -1
        self._step_fn = wire_step_function(model, model.stable_substeps(KAPPA_RANGE)) if self.filtering else None
        self.learning = estimator is not None and not isinstance(estimator, NoEstimator)

    @property
    def active(self) -> bool:
        return self.learning or self.filtering

    def parameters(self) -> np.ndarray:
        """Per-wire parameters (4, n) to predict with, in the order of ESTIMATED."""
        return self.estimator.estimate().values if self.estimator is not None else _nominal(self.model)

    def estimate(self) -> Estimate | None:
        return self.estimator.estimate() if self.learning else None

    def commanded(self, step: int, u_V: np.ndarray, ac_scale: float, extra: dict | None = None) -> None:
        """The voltages the controller answered at ``step`` (applied from step to step + 1); the
        estimates, if any, go into ``extra`` (its diagnostics) as ``"estimate"``."""
        self._commands[int(step)] = (np.asarray(u_V, dtype=float).copy(), float(ac_scale))
        for k in [k for k in self._commands if k < step - self.latency - 4]:
            del self._commands[k]
        estimate = self.estimate()
        if extra is not None and estimate is not None:
            extra["estimate"] = estimate.to_message()

    def see(self, obs: Observation) -> Observation:
        """The observation the controller should act on: the poses it believes now."""
        if not self.active:
            return obs
        n = self.model.n_wires
        try:
            poses = np.column_stack([obs.x_m, obs.y_m, obs.theta_rad]).astype(float)
            detected = np.ones(n, dtype=bool) if obs.detected is None else np.asarray(obs.detected, dtype=bool)
        except (TypeError, ValueError):
            return obs  # not poses at all: the controller's own checks say what is wrong
        if poses.shape != (n, 3) or detected.shape != (n,):
            return obs
        detected = detected & np.all(np.isfinite(poses), axis=1)
        measured_step = obs.step - self.latency  # the step these poses were taken at
        if self.learning:
            self._learn(measured_step, poses, detected)
        self._last_measured = (measured_step, poses, detected)
        if not self.filtering:
            return obs
        now = self._filter(measured_step, poses, detected, obs.step)
        return Observation(obs.step, obs.t_s, now[:, 0].copy(), now[:, 1].copy(), now[:, 2].copy(), None)

    # ---- learning ----

    def _learn(self, step: int, poses: np.ndarray, detected: np.ndarray) -> None:
        """Learn from the step into this measurement. With a camera the step starts from the
        filtered pose before it: a noisy measured heading there would read as a torque that did
        not happen (the DC alignment pulls a heading back within a step), and bias kappa and the
        rest; the filtered one is close to the truth and independent of this measurement's noise."""
        last = self._last_measured
        if last is None or last[0] != step - 1 or (step - 1) not in self._commands:
            return
        u, ac = self._commands[step - 1]
        if self.filtering and self._post is not None and self._post_step == step - 1:
            before, var, seen = self._post, self._post_cov, np.ones(len(poses), dtype=bool)
        else:
            before, var, seen = last[1], None, last[2]
        self.estimator.learn(before, poses, self._fields(before, u), ac, detected & seen, var)

    def _fields(self, poses: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The field (n, 2) the model says voltages u make at the wires' positions."""
        pos = np.nan_to_num(poses[:, :2])
        return np.einsum("nim,m->ni", self.model.gains(pos), u)

    # ---- the poses ----

    def _predict(self, poses: np.ndarray, step: int, cov: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Poses one step on from ``step`` with the voltages commanded then (zero if none), and
        their variance (n, 3): ``cov`` carried through the step (per coordinate, by the step's
        own derivative: the DC alignment shrinks a heading's uncertainty towards the field, and
        grows it near the orientation across the field, from which a heading may turn either
        way) plus what the step adds."""
        u, ac = self._commands.get(step, (np.zeros(self.model.n_electrodes), 1.0))
        est = self.estimator.estimate() if self.estimator is not None else None
        theta = est.values if est is not None else _nominal(self.model)
        nxt, jac, dpose = self._step_fn(poses.T, self._fields(poses, u).T, theta, ac)
        nxt = np.asarray(nxt).T
        var = self._noise + (MODEL_ERROR * np.abs(nxt - poses)) ** 2
        if cov is not None:
            var = var + np.asarray(dpose).T ** 2 * cov
        if est is not None:
            H = np.asarray(jac).T.reshape(-1, 4, 3).transpose(0, 2, 1)
            var = var + np.einsum("nij,jn->ni", H**2, est.std**2)
        return nxt, var

    def _filter(self, step: int, poses: np.ndarray, detected: np.ndarray, now: int) -> np.ndarray:
        """Kalman filter per wire and coordinate at the measurement's step, then the model's
        prediction through the latency to ``now``."""
        if self._post is None or step <= self._post_step or step - self._post_step > 50:
            start = np.where(detected[:, None], poses, self._post if self._post is not None else poses)
            self._post, self._post_cov, self._post_step = start, np.broadcast_to(self._camera, poses.shape).copy(), step
        else:
            x, cov = self._post, self._post_cov
            for k in range(self._post_step, step):  # normally one step
                x, cov = self._predict(x, k, cov)
            gain = cov / (cov + self._camera)
            r = poses - x
            r[:, 2] = _wrap(r[:, 2])
            # a measurement far outside the prediction (a heading that turned the other way round
            # the field, a wire the model lost) restarts that wire's filter from the measurement
            with np.errstate(over="ignore", invalid="ignore"):  # a measurement of 1e300 m is lost too
                lost = detected & np.any(~(r**2 <= RESTART_SIGMA**2 * (cov + self._camera)), axis=1)
            upd = np.where(detected[:, None], x + gain * np.nan_to_num(r), x)
            cov = np.where(detected[:, None], (1 - gain) * cov, cov)
            upd[lost], cov[lost] = poses[lost], self._camera
            self._post, self._post_cov, self._post_step = upd, cov, step
        x = self._post
        for k in range(step, now):
            x, _ = self._predict(x, k)
        return x
