"""A shadow's estimate of each wire's pose: the camera's measurements fused with the model's prediction.

A measured pose carries the camera's noise (0.5 um per axis, 3 degrees on the rig), and a prediction
started from it carries that noise for its whole horizon: with a good model it is most of a
one-second prediction's error. The estimate is a Kalman filter per wire and coordinate (x, y, heading)
over the shadow's own model: the prior is the shadow's FMU started from the last estimate and stepped
through the commands the device applied since (so a lost State or command is bridged as a longer
prediction), its variance the estimate's plus the plant's Brownian motion over those steps plus the
model's own error,

    P- = P + m q + s^2 d^2,   K = P- / (P- + c),   x = x- + K (z - x-),   P = (1 - K) P-

with q the Brownian variance of one step (``step_noise``), c the camera's (``camera_noise``), d the
displacement the model predicts and s the model's relative error of one step. A wire not detected
keeps its prior.

The model's error is what keeps the filter on the measurements when the model is wrong (an
uncalibrated twin is up to 30 % off the device). A filter that trusted a wrong model would lag
behind a wire by many times the camera's noise; so s is not assumed but matched, per wire and for
positions and heading apart, to the innovations: over the last 1 / ADAPT_RATE measured steps
(moving averages over the drift test's window) the mean squared innovation is what the noise
explains (m q + P + c) plus s^2 times the mean squared predicted displacement, which gives s^2. It stays within [MODEL_ERROR, MODEL_ERROR_MAX]:
at least the relative error of a model with the right parameters. A matched model thus gets a small
gain and an estimate well inside the camera's noise; a wrong one a larger gain, and an estimate
that follows the measurements. An innovation beyond RESTART_SIGMA standard deviations (a wire the
model lost, a heading that turned the other way round the field) restarts that wire from the
measurement, as the controllers' pose filter does.
"""

from __future__ import annotations

import numpy as np

from controller_service.estimation import MODEL_ERROR, RESTART_SIGMA
from twin.drift import WINDOW

# the innovations' moments are averaged over the drift test's window (50 measured steps, 5 s): the
# time the shadow takes to judge its model either way (over 20 steps the calibrated estimate was noisier)
ADAPT_RATE = 1 / WINDOW
MODEL_ERROR_MAX = 1.0  # a model error of the motion itself: the prior is then little more than a guess


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _pooled(a: np.ndarray) -> np.ndarray:
    """(n, 3) per coordinate to (n, 2): positions summed, heading apart."""
    return np.column_stack([a[:, 0] + a[:, 1], a[:, 2]])


class PoseFilter:
    """The estimate of n wires' poses (module docstring). ``start`` it on a measurement, then
    ``update`` it with each later one and the model's prediction of it from ``pose``."""

    def __init__(self, camera_var: np.ndarray, step_var: np.ndarray) -> None:
        """camera_var (3,): one measured x, y, heading's variance; step_var (n, 3): what one step
        of the plant's Brownian motion adds to each wire's."""
        self.camera = np.maximum(np.asarray(camera_var, dtype=float), 1e-20)
        self.noise = np.asarray(step_var, dtype=float)
        self.n = len(self.noise)
        self.step: int | None = None
        self.pose = np.zeros((self.n, 3))
        self.var = np.zeros((self.n, 3))
        self.restarts = 0
        self._moments: np.ndarray | None = None  # (3, n, 2): innovation^2, what the noise explains, displacement^2

    @property
    def model_error(self) -> np.ndarray:
        """(n, 2): the matched relative error s of one step, for positions and heading."""
        if self._moments is None:
            return np.full((self.n, 2), MODEL_ERROR)
        seen, explained, moved = self._moments
        s2 = (seen - explained) / np.maximum(moved, 1e-30)
        return np.sqrt(np.clip(s2, MODEL_ERROR**2, MODEL_ERROR_MAX**2))

    def start(self, step: int, poses: np.ndarray) -> np.ndarray:
        """Start every wire from the measured poses (n, 3), as uncertain as the camera."""
        self.step = int(step)
        self.pose = np.array(poses, dtype=float)
        self.var = np.tile(self.camera, (self.n, 1))
        self._moments = None
        return self.pose

    def update(self, step: int, prior: np.ndarray, measured: np.ndarray, detected: np.ndarray) -> np.ndarray:
        """The estimate at step, given the model's prediction there (n, 3) from ``pose`` at
        ``self.step`` and the poses measured at step (n, 3), used where detected (n,)."""
        if self.step is None or step <= self.step:
            raise ValueError(f"the filter is at step {self.step}; it cannot be updated at {step}")
        moved = prior - self.pose
        moved[:, 2] = wrap(moved[:, 2])
        explained = self.var + (step - self.step) * self.noise
        s = self.model_error[:, [0, 0, 1]]
        var_prior = explained + (s * moved) ** 2
        r = measured - prior
        r[:, 2] = wrap(r[:, 2])
        seen = detected & np.all(np.isfinite(r), axis=1)
        r = np.where(seen[:, None], r, 0.0)
        self._match(seen, r, explained + self.camera, moved)
        var_innovation = var_prior + self.camera
        gain = var_prior / var_innovation
        pose = prior + gain * r
        var = np.where(seen[:, None], (1 - gain) * var_prior, var_prior)
        lost = seen & np.any(r**2 > RESTART_SIGMA**2 * var_innovation, axis=1)
        pose[lost], var[lost] = measured[lost], self.camera
        self.restarts += int(lost.sum())
        pose[:, 2] = wrap(pose[:, 2])
        self.step, self.pose, self.var = int(step), pose, var
        return pose

    def _match(self, seen: np.ndarray, r: np.ndarray, explained: np.ndarray, moved: np.ndarray) -> None:
        """The moving averages the model's error is matched from, over the detected wires."""
        now = np.stack([_pooled(r**2), _pooled(explained), _pooled(moved**2)])
        if self._moments is None:
            self._moments = np.where(seen[None, :, None], now, now[[1, 1, 2]])  # a wire unseen: as explained
            return
        self._moments = np.where(seen[None, :, None], (1 - ADAPT_RATE) * self._moments + ADAPT_RATE * now,
                                 self._moments)  # fmt: skip
