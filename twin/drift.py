"""When the residuals are larger than the noise model explains: a drift test per wire.

A shadow predicts each measured pose one step ahead from the pose measured before it, so a wire's
one-step innovation r_j = z_{j+1} - F(z_j, u_j) is, for a model that matches the device,

    r_j = e_{j+1} - e_j + w_j          (to first order in dt; F's Jacobian in the pose is about I)

with e the camera's noise of one measured pose (variance c, per coordinate) and w the plant's
Brownian increment over the step (variance q, per coordinate): a stream of variance 2c + q whose
neighbours are correlated (-c between r_j and r_{j+1}). Two chi-square statistics over a sliding
window of W innovations, per wire, each with a false-alarm probability of ``alpha / 2`` per step:

- **bias** (positions): the window's summed position innovation. The camera's noise telescopes in
  the sum, so its covariance is exact and small (the noise of the frames at the ends of runs of
  consecutive innovations, plus q per innovation), while a model error (a zeta changed by 20 %)
  adds up over the window: s' V^-1 s is chi-square with 2 degrees of freedom.
- **spread** (x, y, heading): the sum of the squared normalised innovations. Its neighbours are
  correlated, so it is matched by a scaled chi-square (Satterthwaite: the mean and variance the
  correlation gives) rather than chi-square with 3W degrees of freedom.

An innovation whose wire was not detected at either end is left out (a held pose is no new
measurement). A wire alarms when either statistic passes its threshold, once per excursion: it
alarms again only after both have been below their thresholds for a whole window.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy import stats

ALPHA = 1e-7  # false alarms per wire and step: none expected in 5,000 steps of 12 wires on each of 10 runs
WINDOW = 50  # innovations per window: 5 s at 10 steps/s, the time a drift has to be found in


@dataclass(frozen=True)
class DriftVerdict:
    """One wire's test after an innovation: its statistics, their thresholds, and whether this
    innovation starts an alarm."""

    wire: int
    bias: float
    bias_threshold: float
    spread: float
    spread_threshold: float
    alarm: bool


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
        self.bias_threshold = float(stats.chi2.isf(alpha / 2, 2))
        # lag-one correlation of each normalised coordinate, and the spread's scaled chi-square
        rho = -self.c / self.var
        mean = 3.0 * window
        var = 2.0 * 3 * window + 4.0 * float(np.sum(rho**2)) * (window - 1)
        scale, dof = var / (2 * mean), 2 * mean**2 / var
        self.spread_threshold = float(scale * stats.chi2.isf(alpha / 2, dof))
        self._r: deque[tuple[int, np.ndarray, float]] = deque(maxlen=window)  # (step, innovation (3,), extra)
        self._alarmed = False
        self._quiet = 0

    def reset(self) -> None:
        self._r.clear()
        self._alarmed = False
        self._quiet = 0

    def add(self, step: int, innovation, extra_var: float = 0.0) -> DriftVerdict | None:
        """The innovation from step to step + 1 (x, y, theta; heading wrapped); None until the
        window is full. ``extra_var``: what this step adds to each position coordinate beyond the
        noise model (a shadow's: the predicted displacement turned by the camera's heading error)."""
        self._r.append((int(step), np.asarray(innovation, dtype=float), float(extra_var)))
        if len(self._r) < self.window:
            return None
        bias, spread = self._statistics()
        over = bias > self.bias_threshold or spread > self.spread_threshold
        alarm = over and not self._alarmed
        if over:
            self._alarmed, self._quiet = True, 0
        else:  # re-armed after a whole window below the thresholds: one alarm per excursion
            self._quiet += 1
            self._alarmed = self._alarmed and self._quiet < self.window
        return DriftVerdict(self.wire, bias, self.bias_threshold, spread, self.spread_threshold, alarm)

    def _statistics(self) -> tuple[float, float]:
        steps = np.array([s for s, _, _ in self._r])
        r = np.array([v for _, v, _ in self._r])
        extra = np.array([e for _, _, e in self._r])
        var = np.tile(self.var, (len(steps), 1))
        var[:, :2] += extra[:, None]
        spread = float(np.sum(r**2 / var))
        # the summed position innovation: a frame inside a run of consecutive innovations cancels,
        # each run's two end frames stay, each innovation adds its step's Brownian increment
        runs = 1 + int(np.count_nonzero(np.diff(steps) != 1))
        v = 2 * runs * self.c[:2] + len(steps) * self.q[:2] + extra.sum()
        s = r[:, :2].sum(axis=0)
        bias = float(np.sum(s**2 / v))
        return bias, spread


class DriftTest:
    """One WireDriftTest per wire; ``add`` takes every wire's innovation of one step."""

    def __init__(self, camera_var, step_var, window: int = WINDOW, alpha: float = ALPHA) -> None:
        """camera_var (3,) and step_var (n, 3): the noise model (module docstring)."""
        step_var = np.atleast_2d(step_var)
        self.wires = [WireDriftTest(i, camera_var, step_var[i], window, alpha) for i in range(len(step_var))]

    def add(self, step: int, innovations: np.ndarray, valid: np.ndarray,
            extra_var: np.ndarray | None = None) -> list[DriftVerdict]:  # fmt: skip
        """innovations (n, 3) from step to step + 1; valid (n,): which wires were measured at both
        ends; extra_var (n,): as WireDriftTest.add's. The verdicts of the wires whose window is full."""
        out = []
        extra = np.zeros(len(self.wires)) if extra_var is None else np.asarray(extra_var, dtype=float)
        for test, r, ok, e in zip(self.wires, innovations, valid, extra):
            if ok:
                verdict = test.add(step, r, e)
                if verdict is not None:
                    out.append(verdict)
        return out
