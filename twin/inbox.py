"""The twin's bounded inbox: Zenoh callbacks put, the run thread takes.

Three lanes, taken in this order:

- control: stop, liveliness changes and selections. Few and small; bounded only as a last guard.
- active: payloads on the active controller's command key, first in, first out. A short lane:
  when it overflows the oldest goes (in lockstep only one command is current anyway).
- other: every other command, and diagnostics. Bounded in length and in rate (foreign commands
  2,000 a second; the active controller's diagnostics 10,000; those of every other controller
  20 a second per name and 256 KiB a second together, so that a standby with valid credentials
  that floods its own key can neither slow the run nor fill the disk; bursts of 256); beyond,
  what arrives is dropped and counted (per controller for diagnostics), so a flood on foreign
  keys can neither grow memory nor keep the run thread from the active lane. Putting here rings no bell: the run thread takes these items in batches whenever
  it is awake (at least every 0.1 s) and after each step.

A payload changes threads at most once: from the callback to the run thread, or not at all
when the twin handles it in the callback (``TwinService._handle_here``).
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from typing import Any, NamedTuple


class Item(NamedTuple):  # a tuple: cheap to make in a callback that may run 100,000 times a second
    kind: str  # "command", "diagnostics", "alive", "lost", "select", "stop"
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


class Inbox:
    def __init__(self, active_max: int = 64, other_max: int = 256, control_max: int = 4096,
                 other_per_s: float = 2000.0, diagnostics_per_s: float = 10_000.0,
                 standby_diagnostics_per_s: float = 20.0,
                 standby_diagnostics_bytes_per_s: float = 256 * 1024) -> None:  # fmt: skip
        # Lanes are deques (append and popleft are atomic); a SimpleQueue rings a bell per item
        # put, the cheapest wake-up between threads that Python has.
        self._lanes = {"control": deque(), "active": deque(), "other": deque()}
        self._order = [self._lanes["control"], self._lanes["active"], self._lanes["other"]]
        self._bell: queue.SimpleQueue = queue.SimpleQueue()
        self._max = {"control": control_max, "active": active_max, "other": other_max}
        self._lock = threading.Lock()  # for the counters and the bucket, off the fast path
        self.dropped = {"control": 0, "active": 0, "other": 0}
        self.commands_bucket = _Bucket(other_per_s, other_max)
        # the active controller's diagnostics come once a step, faster than foreign commands may
        self.diagnostics_bucket = _Bucket(diagnostics_per_s, other_max)
        self._standby_rate = standby_diagnostics_per_s
        self._standby_buckets: dict[str, _Bucket] = {}
        self._standby_bytes = _Bucket(standby_diagnostics_bytes_per_s, standby_diagnostics_bytes_per_s)
        self.dropped_diagnostics: dict[str, int] = {}  # by controller, since the last report

    def _drop(self, lane: str) -> None:
        with self._lock:
            self.dropped[lane] += 1

    def _put(self, name: str, item: Item, drop_oldest: bool, ring: bool = True) -> bool:
        lane = self._lanes[name]
        if len(lane) >= self._max[name]:
            self._drop(name)
            if not drop_oldest:
                return False
            try:
                lane.popleft()
            except IndexError:
                pass
        lane.append(item)
        if ring:
            self._bell.put(None)
        return True

    def put_control(self, item: Item) -> bool:
        return self._put("control", item, drop_oldest=False)

    def put_active(self, item: Item) -> bool:
        return self._put("active", item, drop_oldest=True)

    def put_other(self, item: Item) -> bool:
        """Into the other lane without waking the run thread: it takes these when it is awake
        anyway (``take_other``), so that traffic beside the active controller's commands costs
        the loop no wake-ups."""
        return self._put("other", item, drop_oldest=False, ring=False)

    def take_other(self) -> Item | None:
        try:
            return self._lanes["other"].popleft()
        except IndexError:
            return None

    def other_full(self, bucket: _Bucket | None = None) -> bool:
        """Whether the other lane takes no more now: it is full, or what arrives exceeds its
        rate (a token bucket: foreign commands by default, ``diagnostics_bucket`` for diagnostics),
        so a flood cannot keep the run thread busy. A callback asks first and spares itself the
        copy; a refusal is counted as dropped."""
        bucket = bucket or self.commands_bucket
        with self._lock:
            if len(self._lanes["other"]) < self._max["other"] and bucket.take():
                return False
            self.dropped["other"] += 1
            return True

    def diagnostics_full(self, name: str, size: int, active: bool) -> bool:
        """Whether diagnostics of this controller are taken no more now: the lane is full, or its
        budget is spent (the active controller's own rate; any other's rate and their bytes
        together). A refusal is counted, by controller."""
        with self._lock:
            # the active controller's have room beyond what a flood of other items may fill
            if len(self._lanes["other"]) < self._max["other"] * (2 if active else 1):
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

    def get(self, timeout: float) -> Item | None:
        """The next item by lane priority, or None after timeout seconds (one consumer only)."""
        deadline = time.monotonic() + max(0.0, timeout)
        while True:
            try:  # one bell per item put
                self._bell.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                return None
            for lane in self._order:
                if lane:
                    return lane.popleft()
            # a bell whose item was dropped as the active lane's oldest: wait on

    @property
    def total_dropped(self) -> int:
        with self._lock:
            return sum(self.dropped.values())
