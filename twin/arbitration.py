"""Who is alive and who is active: the twin's arbitration as a state machine, without the bus.

The twin service feeds it what liveliness tokens, selections and its own clocks say, and carries
out what it decides (events, safe steps, a republished State). Only the run thread changes
``active``; liveliness callbacks change ``alive`` under the lock, status queries read both under it.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

from nanowire_core.messages import Refused, Switched


@dataclass(frozen=True)
class Decision:
    """What the service is to do: make ``active`` active (``kind``: switch, failover), or nothing."""

    active: str | None = None
    previous: str | None = None
    kind: str | None = None
    reason: str | None = None


@dataclass
class Arbiter:
    preferred: list[str]
    failover: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)
    alive: set[str] = field(default_factory=set)
    active: str | None = None
    selected: str | None = None  # chosen before the start

    # ---- what the service hears ----

    def seen(self, name: str, alive: bool) -> None:
        """A liveliness token appeared or went."""
        with self.lock:
            (self.alive.add if alive else self.alive.discard)(name)

    def snapshot(self) -> tuple[list[str], str | None]:
        with self.lock:
            return sorted(self.alive), self.active

    def is_alive(self, name: str) -> bool:
        with self.lock:
            return name in self.alive

    # ---- decisions ----

    def initial(self, timed_out: bool) -> Decision:
        """The start: a selection made before it, else the first preferred controller; another
        preferred one only with failover after the start timeout."""
        with self.lock:
            for name in (self.selected, self.preferred[0]):
                if name is not None and name in self.alive:
                    return self._activate(name, None, "switch", "selected" if name == self.selected else "start")
            if timed_out and self.failover:
                name = next((n for n in self.preferred if n in self.alive), None)
                if name is not None:
                    return self._activate(name, None, "switch", "start")
        return Decision()

    def came_alive(self, name: str, running: bool) -> Decision:
        """A controller appeared: with failover it takes over a run that has nobody active."""
        if running and self.active is None and self.failover:
            with self.lock:
                return self._activate(name, None, "failover", None)
        return Decision()

    def lose(self) -> tuple[str | None, Decision]:
        """The active controller is gone (or silent past the watchdog): it is no longer active;
        with failover the next live one takes over (preferred ones first, then the rest by name)."""
        with self.lock:
            lost, self.active = self.active, None
            if self.failover:
                candidates = [n for n in self.preferred if n in self.alive and n != lost]
                candidates += sorted(self.alive - set(candidates) - {lost})
                if candidates:
                    return lost, self._activate(candidates[0], lost, "failover", None)
        return lost, Decision()

    def on_timeout(self) -> bool:
        """The watchdog fired: True when the active controller is to be lost (gone, or failover
        can hand over to another live one), False when it gets a safe step and stays active."""
        with self.lock:
            alive = self.active in self.alive
        return not alive or self.can_hand_over()

    def can_hand_over(self) -> bool:
        """Whether failover has another live controller to make active in the active one's place."""
        with self.lock:
            return self.failover and bool(self.alive - {self.active})

    def select(self, name: str, phase: str, step: int) -> tuple[Switched | Refused, Decision]:
        """A selection query: the reply, and what the run thread is to do."""
        with self.lock:
            alive = name in self.alive
            names = ", ".join(sorted(self.alive)) or "none"
            if not alive:
                return Refused(False, f"controller {name!r} is not alive (alive: {names})"), Decision()
            if phase == "starting":
                self.selected = name
                return Switched(True, name, None, 0), Decision()
            if phase != "running":
                return Refused(False, "the run is finished"), Decision()
            previous = self.active
            if name == previous:
                return Switched(True, name, name, step), Decision()
            # The new controller answers the State of this step, republished just now.
            decision = self._activate(name, previous, "switch", "request")
            return Switched(True, name, previous, step), decision

    def _activate(self, name: str, previous: str | None, kind: str, reason: str | None) -> Decision:
        self.active = name  # the caller holds the lock
        return Decision(name, previous, kind, reason)
