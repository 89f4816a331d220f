"""The camera between the plant and the bus: measured poses from the plant's true ones.

A scenario's ``[sensing]`` table says how the rig sees its wires: Gaussian noise on each position
(``position_noise_um``, per axis) and heading (``heading_noise_deg``), a latency of whole steps
(the pose published at step k is the plant's at step k - latency), and the probability that a wire
is not found in a frame (``dropout``), when its last measured pose is published again and the
State says it was not detected. The noise has its own random stream, seeded from the run's seed,
so a run is reproduced exactly and the plant's Brownian motion is the same with or without the
camera. The first frame finds every wire.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

CAMERA_STREAM = 0x63616D  # the camera's random stream, apart from the plant's


class Camera:
    """Measures plant outputs (5, n): x, y, theta, E_x, E_y; the field rows pass unchanged."""

    def __init__(self, scenario) -> None:
        s = scenario.sensing
        self.position_sd = s.position_noise_um * 1e-6
        self.heading_sd = math.radians(s.heading_noise_deg)
        self.dropout = s.dropout
        self._frames: deque[np.ndarray] = deque(maxlen=s.latency_steps + 1)
        self._rng = np.random.default_rng([scenario.run.seed, CAMERA_STREAM])
        self._last: np.ndarray | None = None

    def measure(self, outputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The measured outputs of this frame and which wires were detected (n,)."""
        self._frames.append(np.array(outputs, dtype=float))
        seen = self._frames[0].copy()  # the oldest frame kept: latency steps ago (or the first)
        n = seen.shape[1]
        seen[0:2] += self.position_sd * self._rng.standard_normal((2, n))
        seen[2] += self.heading_sd * self._rng.standard_normal(n)
        detected = np.ones(n, dtype=bool)
        if self._last is not None and self.dropout > 0:
            detected = self._rng.random(n) >= self.dropout
            seen[:3, ~detected] = self._last[:3, ~detected]
        self._last = seen
        return seen, detected


def camera_for(scenario) -> Camera | None:
    """The scenario's camera, or None when the published poses are the plant's own."""
    s = getattr(scenario, "sensing", None)
    return None if s is None or s.exact else Camera(scenario)
