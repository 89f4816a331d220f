"""When the residuals are larger than the noise model explains: a drift test per wire.

A shadow predicts each measured pose one step ahead from the pose measured before it, so a wire's
one-step innovation r_j = z_{j+1} - F(z_j, u_j) is, for a model that matches the device,

    r_j = e_{j+1} - e_j + w_j          (to first order in dt; F's Jacobian in the pose is about I)

with e the camera's noise of one measured pose (variance c, per coordinate) and w the plant's
Brownian increment over the step (variance q, per coordinate): a stream of variance 2c + q whose
neighbours are correlated (-c between r_j and r_{j+1}); the position coordinates also get what the
camera's heading error makes of the predicted displacement d_j (``extra_var``). Over a sliding
window of W innovations, with that covariance C (tridiagonal: consecutive innovations share a
frame), three chi-square statistics per wire, each with a false-alarm probability of
``alpha / 3`` per step:

- **gain** (positions, 1 degree of freedom): a wire whose zeta changed moves by (1 + g) times its
  predicted displacement, so r_j = g d_j + noise. The generalised least-squares statistic
  (d' C^-1 r)^2 / (d' C^-1 d), summed over x and y, is chi-square with one degree of freedom
  for a matching model and grows with the distance the wire was predicted to move.
- **bias** (positions, 2): the window's summed position innovation, s' V^-1 s, for an error that
  does not scale with the motion. The camera's noise telescopes in the sum: V holds the noise of
  the frames at the ends of each run of consecutive innovations, plus q per innovation.
- **spread** (x, y, heading): the sum of the squared normalised innovations. Its neighbours are
  correlated, so it is matched by a scaled chi-square (Satterthwaite: the mean and variance the
  correlation gives) rather than chi-square with 3W degrees of freedom.

An innovation whose wire was not detected at either end is left out (a held pose is no new
measurement). A wire alarms when a statistic passes its threshold, once per excursion: it alarms
again only after all have been below their thresholds for a whole window.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy import stats

ALPHA = 1e-7  # false alarms per wire and step: none expected in 5,000 steps of 12 wires on each of 10 runs
WINDOW = 50  # innovations per window: 5 s at 10 steps/s, the time a drift has to be found in
STATISTICS = ("gain", "bias", "spread")


@dataclass(frozen=True)
class DriftVerdict:
    """One wire's test after an innovation: its statistics and their thresholds (by name, as in
    STATISTICS), the estimated gain (how much more than predicted the wire moved), and whether
    this innovation starts an alarm."""

    wire: int
    values: dict[str, float]
    thresholds: dict[str, float]
    gain: float
    alarm: bool

    @property
    def over(self) -> list[str]:
        return [k for k in STATISTICS if self.values[k] > self.thresholds[k]]


@dataclass(frozen=True)
class _Sample:
    step: int
    r: np.ndarray  # (3,) x, y, theta
    d: np.ndarray  # (2,) the predicted displacement
    extra: float  # variance added to each position coordinate


class WireDriftTest:
    """The drift test of one wire (module docstring). ``camera_var`` and ``step_var`` (3,) are the
    variances of one measured x, y, theta and of one step's Brownian increment."""

    def __init__(self, wire: int, camera_var, step_var, window: int = WINDOW, alpha: float = ALPHA) -> None:
        self.wire = wire
        self.c = np.maximum(np.asarray(camera_var, dtype=float), 0.0)
        self.q = np.maximum(np.asarray(step_var, dtype=float), 0.0)
        self.var = 2 * self.c + self.q
        if np.any(self.var <= 0):
            raise ValueError("the noise model must give every coordinate a positive variance")
        self.window = window
        a = alpha / len(STATISTICS)
        # lag-one correlation of each normalised coordinate, and the spread's scaled chi-square
        rho = -self.c / self.var
        mean = 3.0 * window
        var = 2.0 * 3 * window + 4.0 * float(np.sum(rho**2)) * (window - 1)
        self.spread_scale, self.spread_dof = var / (2 * mean), 2 * mean**2 / var
        self.thresholds = {"gain": float(stats.chi2.isf(a, 1)), "bias": float(stats.chi2.isf(a, 2)),
                           "spread": float(self.spread_scale * stats.chi2.isf(a, self.spread_dof))}  # fmt: skip
        self._samples: deque[_Sample] = deque(maxlen=window)
        self._alarmed = False
        self._quiet = 0

    def reset(self) -> None:
        self._samples.clear()
        self._alarmed = False
        self._quiet = 0

    def add(self, step: int, innovation, motion=None, extra_var: float = 0.0) -> DriftVerdict | None:
        """The innovation from step to step + 1 (x, y, theta; heading wrapped), the displacement
        (x, y) the model predicted for that step, and what this step adds to each position
        coordinate beyond the noise model; None until the window is full."""
        d = np.zeros(2) if motion is None else np.asarray(motion, dtype=float)[:2]
        self._samples.append(_Sample(int(step), np.asarray(innovation, dtype=float), d, float(extra_var)))
        if len(self._samples) < self.window:
            return None
        values, gain = self._statistics()
        over = any(values[k] > self.thresholds[k] for k in STATISTICS)
        alarm = over and not self._alarmed
        if over:
            self._alarmed, self._quiet = True, 0
        else:  # re-armed after a whole window below the thresholds: one alarm per excursion
            self._quiet += 1
            self._alarmed = self._alarmed and self._quiet < self.window
        return DriftVerdict(self.wire, values, self.thresholds, gain, alarm)

    def _statistics(self) -> tuple[dict[str, float], float]:
        s = self._samples
        steps = np.array([x.step for x in s])
        r = np.array([x.r for x in s])
        d = np.array([x.d for x in s])
        extra = np.array([x.extra for x in s])
        var = np.tile(self.var, (len(steps), 1))
        var[:, :2] += extra[:, None]
        spread = float(np.sum(r**2 / var))
        # the summed position innovation: a frame inside a run of consecutive innovations cancels,
        # each run's two end frames stay, each innovation adds its step's Brownian increment
        consecutive = np.diff(steps) == 1
        runs = 1 + int(np.count_nonzero(~consecutive))
        v = 2 * runs * self.c[:2] + len(steps) * self.q[:2] + extra.sum()
        total = r[:, :2].sum(axis=0)
        bias = float(np.sum(total**2 / v))
        # the gain: generalised least squares of the innovations on the predicted displacement
        num = den = 0.0
        for k in range(2):
            cov = np.diag(var[:, k]) - np.diag(np.where(consecutive, self.c[k], 0.0), 1) \
                - np.diag(np.where(consecutive, self.c[k], 0.0), -1)  # fmt: skip
            w = np.linalg.solve(cov, d[:, k])
            num += float(w @ r[:, k])
            den += float(w @ d[:, k])
        gain_stat, gain = (num**2 / den, num / den) if den > 0 else (0.0, 0.0)
        return {"gain": gain_stat, "bias": bias, "spread": spread}, gain


class DriftTest:
    """One WireDriftTest per wire; ``add`` takes every wire's innovation of one step."""

    def __init__(self, camera_var, step_var, window: int = WINDOW, alpha: float = ALPHA) -> None:
        """camera_var (3,) and step_var (n, 3): the noise model (module docstring)."""
        step_var = np.atleast_2d(step_var)
        self.wires = [WireDriftTest(i, camera_var, step_var[i], window, alpha) for i in range(len(step_var))]

    def add(self, step: int, innovations: np.ndarray, valid: np.ndarray, motion: np.ndarray | None = None,
            extra_var: np.ndarray | None = None) -> list[DriftVerdict]:  # fmt: skip
        """innovations (n, 3) from step to step + 1; valid (n,): which wires were measured at both
        ends; motion (n, 2) and extra_var (n,): as WireDriftTest.add's. The verdicts of the wires
        whose window is full."""
        n = len(self.wires)
        motion = np.zeros((n, 2)) if motion is None else np.asarray(motion, dtype=float)
        extra = np.zeros(n) if extra_var is None else np.asarray(extra_var, dtype=float)
        out = []
        for test, r, ok, d, e in zip(self.wires, innovations, valid, motion, extra):
            if ok:
                verdict = test.add(step, r, d, e)
                if verdict is not None:
                    out.append(verdict)
        return out
