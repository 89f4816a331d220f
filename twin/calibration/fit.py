"""The fit: nonlinear least squares on the controllers' own one-step prediction.

Each measured step of each wire gives three residuals, the measured pose after the step minus the
model's prediction from the measured pose before it: ``NominalModel.pose_step`` (the full motion:
velocity along and across the wire, AC rotation, DC alignment; RK4) in the field ``B(p) u`` the
controllers' field model says the applied voltages made at the measured position. The unknowns
are each wire's (zeta_par, zeta_perp, epsilon, kappa) and one ``ac_power``, the power of the
commanded AC scale s in the rotation rate (the model's 2: eps omega s^2); the model is given
s^(ac_power / 2), so the physics is not written again. ``scipy.optimize.least_squares`` (trust
region, bounds as the estimator's) with CasADi's exact Jacobian.

The residuals are weighted by each wire's noise, first from the camera and the Brownian motion
the scenario declares, then (a second round) from the residuals themselves, per wire, for
positions and heading apart: the standard errors are those of the Jacobian at the optimum,
scaled by the residual variance, sqrt(diag(s^2 (J'J)^-1)). A measured pose starts one step and
ends the one before, so the residuals of consecutive steps share its noise and are negatively
correlated; the sums that estimate a velocity telescope, so these standard errors are, if
anything, too large.

kappa is taken out of the bias the camera's heading noise gives it (the DC alignment torque is
evaluated at a measured heading) by simulation-extrapolation: ``_kappa_simex``.

The diffusion: what the residuals of the positions hold beyond the camera's noise (twice its
variance, one at each end), as a factor on the Brownian motion of the physics
(``physics.brownian_coefficients`` with the scenario's wires and fluid); known only when the
camera's noise does not drown it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np
from scipy.optimize import least_squares

from controller_service.estimation import ESTIMATED, RANGE, camera_noise, sensing_of, step_noise
from controller_service.nominal import NominalModel
from plant_fmu import physics
from twin.calibration.data import CalibrationError, Steps

AC_POWER = 2.0  # the model's: the rotation rate goes as the AC scale squared
AC_POWER_BOUNDS = (0.5, 4.0)
KAPPA_MAX = 4.0  # kappa at most this times nominal: the model's RK4 substeps are chosen for it
HEADING_FLOOR = 1e-5  # rad: noise floor of a heading (exact data)
POSITION_FLOOR = 1e-9  # m: ... of a position
HORIZON = 1  # steps ahead of each prediction: one step did best on the bench (docs/calibration.md)
MAX_HORIZON = 50
SMOOTH_HALF = 4  # frames either side averaged for the position the field is evaluated at
# kappa's bias from the camera's heading noise, taken out by simulation-extrapolation (_kappa_simex)
SIMEX_REPLICATES = 4
SIMEX_LAMBDA = 1.0  # the heading noise added, as a multiple of the camera's variance
SIMEX_SEED = 0x6B6170


@dataclass
class Fit:
    """The estimates (4, n) in the order of ESTIMATED with their standard errors, ac_power and
    the diffusion factor with theirs, the fit's Jacobian's singular values (of the parameters
    relative to their scale), and what it was fitted on."""

    values: np.ndarray
    std: np.ndarray
    ac_power: float
    ac_power_std: float
    diffusion: float
    diffusion_std: float
    singular_values: np.ndarray
    rms: np.ndarray  # (n, 2): each wire's residual rms, position (m) and heading (rad)
    used: np.ndarray  # (n,): measured steps of each wire
    ac_free: bool  # ac_power was fitted (the run held more than one AC scale)
    nominal: np.ndarray  # (4, n): the recording's nominal values, where the fit started


@lru_cache(maxsize=8)
def window_function(model: NominalModel, substeps: int, horizon: int) -> ca.Function:
    """(pose (3,), fields (2, K), parameters (4,), AC scales (1, K)) -> (the pose K steps on,
    d/d parameters (12, column-major 3 x 4), d/d each step's AC scale (3, K), d pose / d start
    pose (3,)): ``NominalModel.pose_step`` K times, each step in its own held field."""
    x0, e, th = ca.SX.sym("x", 3), ca.SX.sym("e", 2, horizon), ca.SX.sym("p", 4)
    s_ac = ca.SX.sym("ac", 1, horizon)
    x = x0
    for k in range(horizon):
        wires = (th[0], th[1], th[2], th[3], model.eps_fluid, model.viscosity, model.omega_ac, s_ac[k])
        x = model.pose_step(x, e[0, k], e[1, k], substeps, wires=wires)
    return ca.Function("window", [x0, e, th, s_ac],
                       [x, ca.vec(ca.jacobian(x, th)), ca.jacobian(x, s_ac), ca.diag(ca.jacobian(x, x0))])  # fmt: skip


class _Problem:
    """The residuals and their Jacobian over every used window of K consecutive steps of each
    wire (K = 1: every step), whitened."""

    def __init__(self, model: NominalModel, steps: Steps, nominal: np.ndarray, ac_free: bool, horizon: int) -> None:
        self.n, self.horizon = model.n_wires, horizon
        starts, wires = _windows(steps, horizon)
        rows = starts[:, None] + np.arange(horizon)[None, :]  # (M, K): the steps of each window
        self.wire, self.step = wires, steps.step[starts]
        self.x0 = steps.before[starts, wires].T  # (3, M)
        self.x1 = steps.after[rows[:, -1], wires].T
        fields = np.einsum("jnkm,jm->jnk", model.gains(smoothed_positions(steps)), steps.u)  # (N, n, 2)
        self.e = fields[rows, wires[:, None]].reshape(-1, 2).T  # (2, M K): window m's steps are columns m K + k
        self.ac = steps.ac[rows]  # (M, K)
        self.scale = np.where(nominal != 0, np.abs(nominal), 1.0)  # (4, n)
        self.ac_free = ac_free
        fn = window_function(model, model.stable_substeps(KAPPA_MAX), horizon)
        self.fn = fn.map(len(wires))
        self.blocks: list[tuple[np.ndarray, np.ndarray]] = []

    def unpack(self, q: np.ndarray) -> tuple[np.ndarray, float]:
        theta = q[: 4 * self.n].reshape(4, self.n) * self.scale
        return theta, float(q[4 * self.n]) if self.ac_free else AC_POWER

    def evaluate(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Raw residuals (3, M); d prediction / d q as (3, M, 4) per wire and (3, M) for ac_power;
        d prediction / d start pose (3, M)."""
        theta, power = self.unpack(q)
        s_eff = np.where(self.ac > 0, np.abs(self.ac) ** (power / 2), 0.0)  # (M, K)
        nxt, jac, jac_s, dpose = self.fn(self.x0, self.e, theta[:, self.wire], s_eff.reshape(1, -1))
        r = self.x1 - np.asarray(nxt)
        # the heading's residual modulo 2 pi, not pi: next to an electrode a wire may turn by more
        # than a right angle in a step, and folding such a step's residual hides how far off it is
        r[2] = (r[2] + np.pi) % (2 * np.pi) - np.pi
        H = np.asarray(jac).reshape(4, 3, -1).transpose(1, 2, 0) * self.scale[:, self.wire].T[None]  # (3, M, 4)
        log_ac = np.log(np.where(self.ac > 0, self.ac, 1.0))
        ds = np.where(self.ac > 0, s_eff * log_ac / 2, 0.0)  # (M, K)
        Hs = np.einsum("cmk,mk->cm", np.asarray(jac_s).reshape(3, -1, self.horizon), ds)
        return r, H, Hs, np.asarray(dpose)

    def whiten(self, v: np.ndarray) -> np.ndarray:
        """L^-1 v for rows (3 M, ...) ordered as the raveled (3, M) residuals."""
        out = np.empty_like(v)
        for idx, inv in self.blocks:
            out[idx] = inv @ v[idx]
        return out

    def residuals(self, q: np.ndarray) -> np.ndarray:
        return self.whiten(self.evaluate(q)[0].ravel())

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        _, H, Hs, _ = self.evaluate(q)
        M, n = len(self.wire), self.n
        J = np.zeros((3, M, 4 * n + (1 if self.ac_free else 0)))
        cols = np.arange(4)[None, :] * n + self.wire[:, None]  # (M, 4): q index of each wire's parameter
        J[:, np.arange(M)[:, None], cols] = -H
        if self.ac_free:
            J[:, :, 4 * n] = -Hs
        return self.whiten(J.reshape(3 * M, -1))

    def set_noise(self, camera: np.ndarray, process: np.ndarray, dpose: np.ndarray) -> None:
        """Whitening blocks from each wire's noise: camera (n, 3) at each measured pose and
        process (n, 3) over each step. A run of consecutive steps shares its measured poses:
        r_k = w_k + n_(k+1) - g_k n_k, so var r_k = q + c (1 + g_k^2) and cov(r_k, r_(k+1)) =
        -c g_(k+1), g the step's derivative by its start pose (1 for a position); over a
        window of K steps, q is K times a step's."""
        M = len(self.wire)
        self.blocks = []
        for w in range(self.n):
            cols = np.flatnonzero(self.wire == w)
            if not cols.size:
                continue
            breaks = np.flatnonzero(np.diff(self.step[cols]) != self.horizon) + 1
            for seg in np.split(cols, breaks):
                for c in range(3):
                    g = dpose[c, seg]
                    cov = np.diag(self.horizon * process[w, c] + camera[w, c] * (1 + g**2))
                    off = -camera[w, c] * g[1:]
                    cov[np.arange(1, seg.size), np.arange(seg.size - 1)] = off
                    cov[np.arange(seg.size - 1), np.arange(1, seg.size)] = off
                    self.blocks.append((c * M + seg, np.linalg.inv(np.linalg.cholesky(cov))))


def _windows(steps: Steps, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """The first row and the wire (M,) of each window of ``horizon`` consecutive measured steps
    of a wire, the windows of a run of such steps end to end (by start, then wire)."""
    out = []
    for w in range(steps.use.shape[1]):
        rows = np.flatnonzero(steps.use[:, w])
        for run in np.split(rows, np.flatnonzero(np.diff(steps.step[rows]) != 1) + 1):
            out += [(j, w) for j in run[: len(run) - len(run) % horizon: horizon]]
    if not out:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    starts, wires = np.array(sorted(out)).T
    return starts, wires


def smoothed_positions(steps: Steps, half: int = SMOOTH_HALF) -> np.ndarray:
    """(N, n, 2): each wire's measured position before each step, averaged over the frames
    within ``half`` steps either side (the measured ones): where the field is evaluated. At the
    measured position itself the field would carry that frame's noise, which the residual carries
    too (the step starts there), and the two together bias a zeta by about noise^2 / (step's
    displacement x the field's length scale), a few per cent for a camera of 0.5 um."""
    pos, seen = steps.before[:, :, :2], steps.use[:, :, None].astype(float)
    kernel = np.ones(2 * half + 1)
    num = np.apply_along_axis(lambda a: np.convolve(a, kernel, "same"), 0, np.nan_to_num(pos) * seen)
    den = np.apply_along_axis(lambda a: np.convolve(a, kernel, "same"), 0, seen)
    return np.where(den > 0, num / np.maximum(den, 1e-300), np.nan_to_num(pos))


def fit(model: NominalModel, scenario, steps: Steps, horizon: int = HORIZON) -> Fit:
    """Estimates and standard errors of every wire's parameters from the measured steps, on the
    model's predictions ``horizon`` steps ahead (over windows of as many consecutive steps)."""
    if isinstance(horizon, bool) or not isinstance(horizon, int) or not 1 <= horizon <= MAX_HORIZON:
        raise CalibrationError(f"horizon: must be a whole number of steps in 1..{MAX_HORIZON}, got {horizon!r}")
    n = model.n_wires
    nominal = np.vstack([np.broadcast_to(getattr(model, k), (n,)) for k in ESTIMATED]).astype(float)
    used = steps.use.sum(axis=0)
    if used.sum() < 4 * n + 1:
        raise CalibrationError(f"only {int(used.sum())} measured wire steps: too few for {4 * n} parameters")
    ac_free = len(np.unique(steps.ac[steps.ac > 0])) > 1
    prob = _Problem(model, steps, nominal, ac_free, horizon)
    floor = np.array([POSITION_FLOOR, POSITION_FLOOR, HEADING_FLOOR]) ** 2
    camera = np.broadcast_to(camera_noise(sensing_of(scenario)), (n, 3)).copy()
    process = np.maximum(step_noise(model, scenario), floor)
    lo, hi = _bounds(nominal, prob.scale, ac_free)
    q = np.clip(np.concatenate([(nominal / prob.scale).ravel(), [AC_POWER] if ac_free else []]), lo, hi)
    for _ in range(2):  # with the declared noise, then scaled to what the residuals hold
        prob.set_noise(camera, process, prob.evaluate(q)[3])
        res = least_squares(prob.residuals, q, jac=prob.jacobian, bounds=(lo, hi), method="trf", x_scale="jac",
                            xtol=1e-10, ftol=1e-10, max_nfev=100)  # fmt: skip
        q = res.x
        factor = _noise_factor(prob, q)
        camera, process = camera * factor, process * factor
    prob.set_noise(camera, process, prob.evaluate(q)[3])
    J, resid = prob.jacobian(q), prob.residuals(q)
    std, sv = _standard_errors(J, float(resid @ resid) / max(resid.size - J.shape[1], 1))
    theta, power = prob.unpack(q)
    heading_sd = float(np.sqrt(camera_noise(sensing_of(scenario))[2]))
    if heading_sd > 0 and SIMEX_REPLICATES > 0:
        kappa, spread = _kappa_simex(model, steps, nominal, ac_free, horizon, q, (lo, hi), camera, process,
                                     heading_sd)  # fmt: skip
        theta[3] = np.clip(kappa, lo[3 * n: 4 * n] * prob.scale[3], hi[3 * n: 4 * n] * prob.scale[3])
        kappa_std = std[3 * n: 4 * n] * prob.scale[3]
        std[3 * n: 4 * n] = np.sqrt(kappa_std**2 + spread**2 / SIMEX_REPLICATES) / prob.scale[3]
    r = prob.evaluate(q)[0]
    diffusion, diffusion_std = _diffusion(model, scenario, r, prob.wire, horizon)
    rms = np.array([[np.sqrt(np.mean(r[:2, prob.wire == w] ** 2)) if used[w] else np.nan,
                     np.sqrt(np.mean(r[2, prob.wire == w] ** 2)) if used[w] else np.nan] for w in range(n)])  # fmt: skip
    return Fit(theta, std[: 4 * n].reshape(4, n) * prob.scale, power, float(std[4 * n]) if ac_free else np.inf,
               diffusion, diffusion_std, sv, rms, used, ac_free, nominal)  # fmt: skip


def _kappa_simex(model: NominalModel, steps: Steps, nominal: np.ndarray, ac_free: bool, horizon: int, q: np.ndarray,
                 bounds, camera: np.ndarray, process: np.ndarray, heading_sd: float) -> tuple[np.ndarray, np.ndarray]:
    """kappa (n,) with the bias of the camera's heading noise taken out, and the spread (n,) of
    the replicates (simulation-extrapolation: refitted with as much heading noise again, the
    estimate moves by about its bias; the step back is extrapolated linearly to no noise)."""
    rng = np.random.default_rng(SIMEX_SEED)
    n = model.n_wires
    replicates = []
    for _ in range(SIMEX_REPLICATES):
        # one draw per frame: a frame ends one step and starts the next
        extra = heading_sd * np.sqrt(SIMEX_LAMBDA) * rng.standard_normal((int(steps.step.max()) + 2, n))
        before, after = steps.before.copy(), steps.after.copy()
        before[:, :, 2] += extra[steps.step]
        after[:, :, 2] += extra[steps.step + 1]
        noisier = Steps(steps.step, before, after, steps.u, steps.ac, steps.use)
        prob = _Problem(model, noisier, nominal, ac_free, horizon)
        cam = camera.copy()
        cam[:, 2] += SIMEX_LAMBDA * heading_sd**2
        prob.set_noise(cam, process, prob.evaluate(q)[3])
        res = least_squares(prob.residuals, q, jac=prob.jacobian, bounds=bounds, method="trf", x_scale="jac",
                            xtol=1e-10, ftol=1e-10, max_nfev=100)  # fmt: skip
        replicates.append(prob.unpack(res.x)[0][3])
    replicates = np.array(replicates)
    base = q[3 * n: 4 * n] * np.where(nominal[3] != 0, np.abs(nominal[3]), 1.0)
    kappa = base - (replicates.mean(axis=0) - base) / SIMEX_LAMBDA
    spread = replicates.std(axis=0, ddof=1) / SIMEX_LAMBDA if len(replicates) > 1 else np.zeros(n)
    return kappa, spread


def _noise_factor(prob: _Problem, q: np.ndarray) -> np.ndarray:
    """(n, 3): how much larger each wire's noise is than assumed, positions pooled (the whitened
    residuals' mean square, at least a floor so an exact run keeps a finite weight)."""
    wr = prob.residuals(q).reshape(3, -1)
    out = np.ones((prob.n, 3))
    for w in range(prob.n):
        mine = wr[:, prob.wire == w]
        if mine.shape[1]:
            out[w] = [np.mean(mine[:2] ** 2)] * 2 + [np.mean(mine[2] ** 2)]
    return np.maximum(out, 1e-6)


def _bounds(nominal: np.ndarray, scale: np.ndarray, ac_free: bool) -> tuple[np.ndarray, np.ndarray]:
    """The estimator's range (a sign kept, RANGE either way; kappa up to KAPPA_MAX), relative to scale."""
    wide = np.vstack([nominal[:3] * RANGE, nominal[3:] * KAPPA_MAX])
    lo = np.where(nominal != 0, np.minimum(nominal / RANGE, wide), -np.inf) / scale
    hi = np.where(nominal != 0, np.maximum(nominal / RANGE, wide), np.inf) / scale
    extra = [AC_POWER_BOUNDS] if ac_free else []
    return (np.concatenate([lo.ravel(), [b[0] for b in extra]]), np.concatenate([hi.ravel(), [b[1] for b in extra]]))


def _standard_errors(J: np.ndarray, s2: float) -> tuple[np.ndarray, np.ndarray]:
    """sqrt(diag(s^2 (J'J)^-1)) by the singular values, and the singular values: a parameter
    with a part in a direction the data do not see (singular value ~0) has an infinite one."""
    _, sv, vt = np.linalg.svd(J, full_matrices=False)
    seen = sv > sv[0] * 1e-12
    var = np.einsum("kj,k->j", vt[seen] ** 2, 1.0 / sv[seen] ** 2)
    blind = np.any(vt[~seen] ** 2 > 1e-12, axis=0)
    return np.where(blind, np.inf, np.sqrt(s2 * var)), sv


def _diffusion(model: NominalModel, scenario, r: np.ndarray, wire: np.ndarray, horizon: int) -> tuple[float, float]:
    """The factor on the physics' Brownian motion that the position residuals hold beyond the
    camera's noise, with its standard error."""
    p = scenario.plant_parameters(nominal=True)
    d_t, _ = physics.brownian_coefficients(p["length"], p["diameter"], model.viscosity, p["temperature"])
    d_t = np.broadcast_to(physics.as_array(d_t), (model.n_wires,))
    camera = camera_noise(sensing_of(scenario))[0]
    per_step = 2 * d_t[wire] * model.dt * horizon  # (M,) the variance a window adds per coordinate
    terms = ((r[:2] ** 2 - 2 * camera) / per_step[None]).ravel()
    if terms.size < 2:
        return np.nan, np.inf
    # consecutive residuals share a measured pose: their squares are correlated (rho^2 = 1/4)
    inflate = np.sqrt(1.5) if camera > 0 else 1.0
    return float(np.mean(terms)), float(np.std(terms) / np.sqrt(terms.size) * inflate)
