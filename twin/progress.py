"""A run's progress bar: steps against the run's expected end, and the worst wire's distance.

A run ends when every wire is within tolerance, usually long before ``max_steps``: a bar out of
``max_steps`` would finish at a fifth with a meaningless ETA. The expected end is re-estimated as
the run goes, from how fast the worst wire's distance to its target has been falling over the
last stretch of steps (``max_steps`` while it is not falling); at the end the bar shows the steps
actually run as 100 %.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np
from tqdm import tqdm

from twin.summary import position_errors_um

WINDOW_STEPS = 100  # the stretch over which the worst distance's rate of fall is measured
REFRESH_S = 0.1  # the bar is redrawn at most this often


def expected_end(history: deque, tolerance_um: float, limit: int) -> int:
    """Estimated last step from (step, worst distance um) pairs, oldest first; within [now+1, limit]."""
    (k0, e0), (k1, e1) = history[0], history[-1]
    if e1 <= tolerance_um:
        return min(limit, max(k1, 1))
    if k1 <= k0:
        return limit
    rate = (e0 - e1) / (k1 - k0)  # um per step
    if not np.isfinite(rate) or rate <= 0:
        return limit
    return int(min(limit, max(k1 + 1, np.ceil(k1 + (e1 - tolerance_um) / rate))))


class RunProgress:
    """tqdm over a run's steps; ``update(step, x_m, y_m)`` with the poses after that step.

    The bar appears with the first step, not before: until then the terminal is the startup's
    (a controller's first compile says what it compiles and counts its seconds there)."""

    def __init__(self, scenario, limit: int, enabled: bool) -> None:
        self._targets = np.asarray(scenario.targets_m(), dtype=float)
        self._tol = float(scenario.run.tolerance_um)
        self._limit = int(limit)
        self._history: deque = deque()
        self._name = scenario.name
        self._bar: tqdm | None = None
        self.enabled = enabled
        self._drawn = 0.0

    def _shown(self) -> tqdm:
        if self._bar is None:
            self._bar = tqdm(total=self._limit, unit="step", desc=self._name, leave=False)
        return self._bar

    def update(self, step: int, x_m, y_m) -> None:
        if not self.enabled:
            return
        worst = float(np.max(position_errors_um(x_m, y_m, self._targets)))
        self._history.append((step, worst))
        while len(self._history) > 2 and step - self._history[0][0] > WINDOW_STEPS:
            self._history.popleft()
        now = time.monotonic()
        if now - self._drawn < REFRESH_S:
            return
        self._drawn = now
        bar = self._shown()
        bar.total = expected_end(self._history, self._tol, self._limit)
        bar.n = step
        bar.set_postfix_str(f"worst wire {worst:.1f} um", refresh=False)
        bar.refresh()

    def close(self, steps: int | None = None) -> None:
        if steps is not None and self.enabled and self._history:
            bar = self._shown()
            bar.total = bar.n = max(steps, 1) if steps else 0
            bar.set_postfix_str(f"worst wire {self._history[-1][1]:.1f} um", refresh=False)
            bar.refresh()
        if self._bar is not None:
            self._bar.close()
