"""The run thread's one channel of commands, and the command keys it stops hearing.

Normally the channel is a subscriber on every controller's command key (the wildcard), so that a
command from anyone is heard and, unless it is the active controller's, refused and recorded.
A key whose refused commands pass the budget of ``twin.inbox.Hearing`` in a second is muted for a
hold-off: a flood refused in the twin still costs its transport and delivery, a third of a core at
20,000 a second, and Zenoh stops sending a key to the twin only when no subscriber of the twin
matches it. A key expression cannot leave one name out, so while any key is muted the channel
hears the active controller's key alone (and the twin's own wake-ups), and every other command
key goes unheard until the last hold-off is over. The active controller's key is the one key that
is always heard: the service fails a flooding active controller over before it mutes its key, or,
with nobody to hand over to, keeps hearing it (``twin.service``).

A change of subscriber declares the new one before the old one goes, so that no command put in
the instant of the change is lost (one put then may be heard twice; a second copy of the command
applied is no fault, any other is refused as not for the current step), and what waited in the
old one is taken first, in arrival order, but for
the commands of keys no longer heard: those are dropped at once, and counted by the caller.
"""

from __future__ import annotations

import threading
from collections import deque

from nanowire_core.bus import Keys
from twin.inbox import Hearing, Muted

# the twin's own wake-ups come on this name's key while every key is heard; a controller may not
# take the name (it is a twin's, not a controller's)
WAKE_NAME = "twin"


class CommandChannel:
    """The subscriber the run thread waits on, every command key or the active one's alone."""

    def __init__(self, session, keys: Keys, capacity: int) -> None:
        self.session, self.keys, self.capacity = session, keys, capacity
        self.hearing = Hearing()  # the command keys' windows and hold-offs, by controller name
        self._sub = None
        self._key: str | None = None  # what _sub hears
        self._draining: deque = deque()  # the old subscribers' samples, taken before _sub's
        self.wake_key = keys.command_for(WAKE_NAME)

    def open(self) -> None:
        self._listen(self.keys.commands)

    def close(self) -> None:
        if self._sub is not None:
            for _ in _undeclared(self._sub):  # what still waits is nobody's
                pass
            self._sub = None

    # ---- what the run thread takes ----

    def recv(self):
        """The next sample, waiting for it (the clock thread's wake-up ends every wait)."""
        if self._draining:
            return self._draining.popleft()
        return self._sub.recv()

    def try_recv(self):
        if self._draining:
            return self._draining.popleft()
        return self._sub.try_recv()

    # ---- which keys are heard ----

    @property
    def exclusive(self) -> bool:
        """Whether only the active controller's key is heard (some key is muted)."""
        return bool(self.hearing.not_heard())

    def count(self, name: str, size: int, now: float) -> bool:
        """One refused command of name's key; True when the key is over its budget."""
        return self.hearing.count(name, size, now)

    def mute(self, name: str, now: float) -> Muted:
        """Stop hearing name's key for a hold-off; the caller then follows the active controller
        (``follow``), which is never name."""
        return self.hearing.mute(name, now)

    def hear_again(self, now: float, active: str | None) -> list[str]:
        """Keys whose hold-off is over: heard again (every key, once none is muted)."""
        due = self.hearing.due(now)
        for name in due:
            self.hearing.heard_again(name, now)
        self.follow(active)
        return due

    def follow(self, active: str | None) -> int:
        """Hear the key the channel is to hear now: every key, or the active controller's alone;
        the number of commands that waited on keys no longer heard, dropped."""
        if not self.exclusive:
            key = self.keys.commands
        else:
            key = self.keys.command_for(active if active is not None else WAKE_NAME)
        return self._listen(key) if key != self._key else 0

    def _listen(self, key: str) -> int:
        import zenoh

        old = self._sub
        self._sub = self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(self.capacity))
        self._key = key
        # the clock thread's wake-ups go where they are heard: the wildcard hears the twin's name,
        # a single key only itself (a wake-up put on the old key meanwhile is lost: the clock wakes
        # the run thread again within its idle interval)
        self.wake_key = self.keys.command_for(WAKE_NAME) if key == self.keys.commands else key
        dropped = 0
        if old is not None:
            every = key == self.keys.commands
            for sample in _undeclared(old):
                # the twin's own wake-ups and marked replays are kept whatever their key
                if (every or str(sample.key_expr) == key or sample.attachment is not None) \
                        and len(self._draining) < self.capacity:  # fmt: skip
                    self._draining.append(sample)
                else:
                    dropped += 1
        return dropped


def _undeclared(sub):
    """Undeclare sub, and yield what waited in it and what came until it was gone.

    Zenoh's undeclaration waits for a delivery in progress, and a delivery into a full FIFO
    waits for room: with a flood filling the channel, undeclaring from the thread that empties
    it would wait for ever. So another thread undeclares while this one empties the channel."""
    waiting = sub.handler  # (an undeclared subscriber refuses its own try_recv; its handler not)
    done = threading.Thread(target=sub.undeclare, name="undeclare-commands", daemon=True)
    done.start()
    while done.is_alive():
        sample = _try(waiting)
        if sample is not None:
            yield sample
        else:
            done.join(0.001)
    while (sample := _try(waiting)) is not None:  # the rest: never more than the channel held
        yield sample


def _try(handler):
    try:
        return handler.try_recv()
    except Exception:  # empty and closed: nothing more comes
        return None
