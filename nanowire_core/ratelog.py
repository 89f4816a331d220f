"""Warnings that a flood cannot turn into a flood of log lines."""

from __future__ import annotations

import logging
import time


class RateLimitedLog:
    """At most one warning per kind per second, each with the count of its kind so far."""

    def __init__(self, logger: logging.Logger, interval_s: float = 1.0) -> None:
        self.logger = logger
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def warn(self, kind: str, text: str) -> None:
        self.counts[kind] = self.counts.get(kind, 0) + 1
        now = time.monotonic()
        if now - self._last.get(kind, -1e9) >= self.interval_s:
            self._last[kind] = now
            self.logger.warning("%s (%d so far)", text, self.counts[kind])
