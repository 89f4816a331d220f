"""The twin's inbox: what Zenoh callbacks hand to the run thread, and the budgets of what the run
thread takes from Zenoh's own channels.

Commands and diagnostics never pass through here: they wait in Zenoh's channels (the service's
command FIFO, the diagnostics rings), which the run thread drains itself, so a flood on any of
those keys costs Zenoh's threads and the run thread's own time, never a Python callback per message
contending with the run for the interpreter. What comes here is few and small:

- control: stop, liveliness changes and selections, taken before anything else; bounded only as
  a last guard. Each rings a bell that the service's clock thread waits on (``wait``), which then
  wakes the run thread on the command channel.
- deferred: foreign commands and wrong steps to be recorded whole, which the run thread found
  in the command channel and handles when it has time (a few after each step, more when its clock
  wakes it), so that refusing them never delays the active controller's command; bounded (256).
- the budgets of what the run thread takes from the channels (token buckets): foreign commands
  and deferred refusals 2,000 a second; the active controller's diagnostics 10,000 a second; those of every other
  controller 20 a second per name and 256 KiB a second together, so that a standby with valid
  credentials that floods its own key can neither slow the run nor fill the disk; bursts of 256.
  Beyond, what arrives is dropped and counted (per controller for diagnostics).
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from typing import Any, NamedTuple


class Item(NamedTuple):  # a tuple: cheap to make on the run thread's path
    kind: str  # "command", "wrong_step", "diagnostics", "alive", "lost", "select", "stop", "wake"
    name: str | None = None  # controller (from the key)
    payload: Any = None
    t: float = 0.0  # monotonic arrival (ns since the epoch for diagnostics)


class _Bucket:
    """A token bucket: rate per second, bursts of burst. Callers hold the inbox's lock."""

    def __init__(self, rate: float, burst: float) -> None:
        self.rate, self.burst = rate, float(burst)
        self.tokens, self.refilled = float(burst), time.monotonic()

    def take(self, amount: float = 1.0) -> bool:
        now = time.monotonic()
        self.tokens = min(self.burst, self.tokens + (now - self.refilled) * self.rate)
        self.refilled = now
        if self.tokens < amount:
            return False
        self.tokens -= amount
        return True


COUNTED_NAMES = 64  # controllers whose dropped diagnostics are counted by name; the rest as "*"
BURST = 256


class Inbox:
    def __init__(self, control_max: int = 4096, other_max: int = 256, other_per_s: float = 2000.0, diagnostics_per_s: float = 10_000.0,
                 standby_diagnostics_per_s: float = 20.0,
                 standby_diagnostics_bytes_per_s: float = 256 * 1024) -> None:  # fmt: skip
        self._control: deque = deque()  # append and popleft are atomic
        # one bell per item put (SimpleQueue.put may be called from a signal handler)
        self._bell: queue.SimpleQueue = queue.SimpleQueue()
        self._control_max = control_max
        self._deferred: deque = deque()  # the run thread's own
        self._other_max = other_max
        self._lock = threading.Lock()  # for the counters and the buckets
        self.dropped = {"control": 0, "other": 0}
        self.commands_bucket = _Bucket(other_per_s, BURST)
        # the active controller's diagnostics come once a step, faster than foreign commands may
        self.diagnostics_bucket = _Bucket(diagnostics_per_s, BURST)
        self._standby_rate = standby_diagnostics_per_s
        self._standby_buckets: dict[str, _Bucket] = {}
        self._standby_bytes = _Bucket(standby_diagnostics_bytes_per_s, standby_diagnostics_bytes_per_s)
        self.dropped_diagnostics: dict[str, int] = {}  # by controller, since the last report

    def put_control(self, item: Item) -> bool:
        if len(self._control) >= self._control_max:
            with self._lock:
                self.dropped["control"] += 1
            return False
        self._control.append(item)
        self._bell.put(None)
        return True

    def take_control(self) -> Item | None:
        try:
            return self._control.popleft()
        except IndexError:
            return None

    def ring(self) -> None:
        """Wake whoever waits on the bell without an item (the run ends)."""
        self._bell.put(None)

    def wait(self, timeout: float) -> bool:
        """Until an item was put or timeout seconds passed (one waiter only); True for an item."""
        try:
            self._bell.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return False
        while True:  # one wake-up serves every item put meanwhile
            try:
                self._bell.get_nowait()
            except queue.Empty:
                return True

    def defer(self, item: Item) -> bool:
        """Keep an item for the run thread to handle when it has time; False, counted as dropped,
        when 256 wait already or beyond their rate (a token bucket), so that a flood on other
        controllers' keys can neither grow memory nor keep the run thread busy."""
        with self._lock:
            if len(self._deferred) < self._other_max and self.commands_bucket.take():
                self._deferred.append(item)
                return True
            self.dropped["other"] += 1
            return False

    def take_deferred(self) -> Item | None:
        try:
            return self._deferred.popleft()
        except IndexError:
            return None

    def diagnostics_full(self, name: str, size: int, active: bool) -> bool:
        """Whether diagnostics of this controller are taken no more now: the budget is spent (the
        active controller's own rate; any other's rate and their bytes together). A refusal is
        counted, by controller."""
        with self._lock:
            if active:
                if self.diagnostics_bucket.take():
                    return False
            else:
                bucket = self._standby_buckets.get(name)
                if bucket is None and len(self._standby_buckets) < COUNTED_NAMES:
                    bucket = self._standby_buckets[name] = _Bucket(self._standby_rate, self._standby_rate)
                if bucket is not None and bucket.take() and self._standby_bytes.take(size):
                    return False
            self.dropped["other"] += 1
            counted = name if name in self.dropped_diagnostics or len(self.dropped_diagnostics) < COUNTED_NAMES else "*"
            self.dropped_diagnostics[counted] = self.dropped_diagnostics.get(counted, 0) + 1
            return True

    def take_dropped_diagnostics(self) -> dict[str, int]:
        with self._lock:
            out, self.dropped_diagnostics = self.dropped_diagnostics, {}
            return out

    @property
    def total_dropped(self) -> int:
        with self._lock:
            return sum(self.dropped.values())
