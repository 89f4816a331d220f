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
- what is heard at all (``Hearing``): a controller other than the active one that sends more than
  several times its diagnostics budget in a second is muted, its subscriber undeclared for a hold-off,
  since a budget that drops in the twin still lets the flood cost its transport and delivery.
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
            self._count_dropped(name, 1)
            return True

    def drop_diagnostics(self, name: str, n: int = 1) -> None:
        """Diagnostics that reached the twin and are not taken (their subscriber is being muted)."""
        with self._lock:
            self._count_dropped(name, n)

    def drop_commands(self, n: int) -> None:
        """Commands that reached the twin on a key it stopped hearing before it took them."""
        if n:
            with self._lock:
                self.dropped["other"] += n

    def _count_dropped(self, name: str, n: int) -> None:
        self.dropped["other"] += n
        counted = name if name in self.dropped_diagnostics or len(self.dropped_diagnostics) < COUNTED_NAMES else "*"
        self.dropped_diagnostics[counted] = self.dropped_diagnostics.get(counted, 0) + n

    def take_dropped_diagnostics(self) -> dict[str, int]:
        with self._lock:
            out, self.dropped_diagnostics = self.dropped_diagnostics, {}
            return out

    @property
    def total_dropped(self) -> int:
        with self._lock:
            return sum(self.dropped.values())


# Muting (the service undeclares the subscriber, so that Zenoh stops sending the flood to the twin)
# in one window: five times the per-name rate budget (a few stray messages beyond the budget, as
# a hostile peer's odd burst or the tail of a switch, are dropped and counted, not muted)
MUTE_MESSAGES = 100
MUTE_BYTES = 512 * 1024  # in one window: twice the bytes budget of all standbys together
MUTE_WINDOW_S = 1.0
MUTE_FIRST_S = 1.0  # the first hold-off; doubled at each mute that follows a short hearing
MUTE_MAX_S = 16.0
MUTED_NAMES = 256  # hold-offs remembered: a peer dropping its token and coming back stays muted


class _Heard:
    __slots__ = ("messages", "bytes", "since", "hold_s", "until", "heard_again")

    def __init__(self, now: float) -> None:
        self.messages = self.bytes = 0
        self.since = now
        self.hold_s = 0.0  # the last hold-off; 0 before the first
        self.until = 0.0  # muted until then
        self.heard_again = now


class Muted(NamedTuple):
    """One mute: for how long, and what was counted before it (at least: a ring full of the flood
    drops the oldest in Zenoh, uncounted)."""

    who: str
    seconds: float
    messages: int
    bytes: int
    window_s: float


class Hearing:
    """The windows and hold-offs of the diagnostics subscribers that may be muted: one per
    controller name (announced by its liveliness token) and "*" for the wildcard that hears
    names without one. The run thread's alone. A subscriber is muted when what it brought in one
    window passes MUTE_MESSAGES or MUTE_BYTES; the hold-off starts at MUTE_FIRST_S and doubles up
    to MUTE_MAX_S while each hearing again ends in another mute within as long as the hold-off
    before it, and starts over once a hearing lasted that long."""

    def __init__(self) -> None:
        self._heard: dict[str, _Heard] = {}
        self.next_due = float("inf")  # the end of the earliest hold-off: nothing is due before
        self.mutes = 0  # subscribers muted so far: `twin status` shows it beside the counts it leaves out

    def count(self, who: str, size: int, now: float) -> bool:
        """One message of size bytes taken from who's subscriber; True when who is over its
        budget (to be muted)."""
        h = self._heard.get(who)
        if h is None:
            if len(self._heard) >= MUTED_NAMES:
                self._forget_one(now)
            h = self._heard[who] = _Heard(now)
        if now - h.since >= MUTE_WINDOW_S:
            h.messages = h.bytes = 0
            h.since = now
        h.messages += 1
        h.bytes += size
        return h.messages > MUTE_MESSAGES or h.bytes > MUTE_BYTES

    def also(self, who: str, messages: int, size: int) -> None:
        """What waited in who's subscriber when it was muted, counted with its window."""
        h = self._heard[who]
        h.messages += messages
        h.bytes += size

    def window(self, who: str, now: float) -> Muted:
        """What who's window counted so far (not a mute: no hold-off)."""
        h = self._heard[who]
        return Muted(who, 0.0, h.messages, h.bytes, max(0.0, now - h.since))

    def mute(self, who: str, now: float) -> Muted:
        h = self._heard[who]
        behaved = h.hold_s == 0.0 or now - h.heard_again >= h.hold_s
        h.hold_s = MUTE_FIRST_S if behaved else min(MUTE_MAX_S, 2 * h.hold_s)
        h.until = now + h.hold_s
        self.next_due = min(self.next_due, h.until)
        self.mutes += 1
        return Muted(who, h.hold_s, h.messages, h.bytes, max(0.0, now - h.since))

    def muted(self, who: str, now: float) -> bool:
        h = self._heard.get(who)
        return h is not None and now < h.until

    def not_heard(self) -> list[str]:
        """Those muted now: their hold-off not over, or over and not yet heard again. Status queries
        ask from Zenoh's thread while the run thread changes the windows: the items are copied at
        once (one step under the interpreter's lock), never iterated while they may change."""
        return sorted(w for w, h in list(self._heard.items()) if h.until)

    def due(self, now: float) -> list[str]:
        """Those whose hold-off is over and who are not heard again yet (heard_again marks it)."""
        if now < self.next_due:
            return []
        waiting = [h.until for h in self._heard.values() if now < h.until]
        self.next_due = min(waiting, default=float("inf"))
        return [w for w, h in self._heard.items() if h.until and now >= h.until]

    def heard_again(self, who: str, now: float) -> None:
        h = self._heard[who]
        h.until, h.heard_again = 0.0, now
        h.messages = h.bytes = 0
        h.since = now

    def forget(self, who: str) -> None:
        """who became active: never muted while it is, and its history starts over."""
        self._heard.pop(who, None)

    def _forget_one(self, now: float) -> None:
        # the one heard the longest ago that is not muted now (else the oldest)
        idle = [w for w, h in self._heard.items() if now >= h.until]
        del self._heard[min(idle or self._heard, key=lambda w: self._heard[w].since)]
