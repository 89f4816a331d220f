"""The twin on the bus: a Zenoh adapter around the run core (``twin.run``) and the arbiter.

Lockstep (default): publish State k, wait for the active controller's Command k, step, publish
State k+1. Realtime: step on the wall clock at dt with the latest valid command; a command older
than the timeout gives way to safe voltages (all zero).

The run thread owns the run (``Run``: plant, checks, records), the arbitration (``Arbiter``) and the
recording's order. Commands and diagnostics reach it through Zenoh's own channels, never through a
Python callback per message: it waits on the command channel (every controller's key, in arrival
order) and drains the diagnostics rings itself, so a flood on any of those keys costs Zenoh's
threads and the run thread's own time, not an interpreter shared with a callback thread. The few
callbacks left (liveliness, queries) put into the inbox (``twin.inbox``), and a clock thread wakes
the run thread on the command channel for them and for its clocks. Items are handed one at a time
to the one handler of their kind; anything a handler raises is the rejection of that item, never
the end of the run.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from nanowire_core.bus import JSON, Keys, is_replayed
from nanowire_core.messages import (
    DEFAULT_LIMITS, NAME_PATTERN, Limits, MessageRejected, Refused, Status, Switched, decode_command, decode_diagnostics, decode_select,
    encode_json,
)  # fmt: skip
from twin.arbitration import Arbiter, Decision
from twin.command_channel import CommandChannel
from twin.inbox import MUTE_BYTES, MUTE_MESSAGES, MUTE_WINDOW_S, Hearing, Inbox, Item
from twin.plant import open_plant
from twin.run import SAFE, Run, bounded_name, peek_step, reject_key
from twin.summary import RunSummary

log = logging.getLogger("twin.service")

LOCKSTEP_TIMEOUT_S = 10.0  # default lockstep watchdog
IDLE_S = 0.1  # the run thread wakes at least this often: flushes the recording, checks its clocks
RESEND_S = 1.0  # lockstep shows the current State again after this long without its command
# Commands wait for the run thread in Zenoh, in arrival order, and none is ever pushed out by later
# ones (a flood of wrong steps once pushed the current command out of a bounded lane, and lockstep
# waited for its watchdog); when the channel is full, Zenoh holds the sender's link until there is room.
COMMANDS_FIFO = 256
COMMANDS_PER_WAKE = 1024  # commands taken in a row before the run thread looks at anything else
OTHERS_PER_WAKE = 256  # deferred refusals the run thread handles when its clock wakes it
OTHERS_PER_STEP = 4  # ... and after each command it took
ACTIVE_DIAGNOSTICS_RING = 256  # the active controller's diagnostics waiting; beyond, Zenoh drops the oldest
STANDBY_DIAGNOSTICS_RING = 8  # another controller's, by name (a standby sends none but the tail of a switch)
DIAGNOSTICS_RING = 64  # every controller's diagnostics waiting for the run thread; beyond, Zenoh drops
HEARD_NAMES = 16  # standbys heard by name; the diagnostics of any more only through the wildcard
MIN_WAKE_S = 0.001  # the clock thread's shortest wait, so that it never spins on a deadline being served
SELECT_TIMEOUT_S = 2.0  # how long a selection query waits for the run thread
FLOOD_TOLD_S = 10.0  # an active controller flooding its key that is kept: said again after this long
OTHERS = "*"  # the window of every command key but the active controller's (a standby sends none)

STARTING, RUNNING, FINISHED = "starting", "running", "finished"


class TwinStartError(RuntimeError):
    """The run could not start (no controller came alive in time, ...)."""


@dataclass
class _Selection:
    """A selection query waiting for the run thread's answer."""

    name: str
    lock: threading.Lock = field(default_factory=threading.Lock)
    done: threading.Event = field(default_factory=threading.Event)
    cancelled: bool = False
    reply: Switched | Refused | None = None


@dataclass
class _Held:
    """Realtime: the newest valid command, applied at each tick until it is stale."""

    u_V: list
    ac_scale: float
    t: float  # monotonic arrival
    controller: str
    step: int


class TwinService:
    def __init__(
        self,
        scenario,
        session,
        keys: Keys,
        *,
        controllers: list[str] | None = None,
        failover: bool = False,
        recorder=None,
        fmu_path=None,
        command_timeout_s: float | None = None,
        start_timeout_s: float = 60.0,
        limits: Limits = DEFAULT_LIMITS,
        inbox: Inbox | None = None,
        published_scenario=None,
        publish_applied: bool = False,
        start_gate=None,
    ) -> None:
        """start_gate: a callable; the run does not start while it returns False (a viewer to wait
        for), and the start timeout counts from when it first returns True."""
        self.scenario = scenario
        # what controllers are told: a device's twin steps the hidden truth, and says the nominal
        self.published_scenario = published_scenario or scenario
        self.publish_applied = publish_applied
        self.session = session
        self.keys = keys
        self.preferred = list(controllers or [scenario.controller["name"]])
        self.failover = failover
        self.recorder = recorder
        self.fmu_path = fmu_path
        if command_timeout_s is None:
            # Lockstep waits for its controller (a slow solve is no fault); realtime holds a deadline.
            command_timeout_s = (
                scenario.run.command_timeout_s if scenario.run.mode == "realtime" else LOCKSTEP_TIMEOUT_S
            )
        self.timeout_s = command_timeout_s
        self.start_timeout_s = start_timeout_s
        self.limits = limits
        self.mode = scenario.run.mode
        self.arb = Arbiter(self.preferred, failover)
        self.inbox = inbox or Inbox()
        self.phase = STARTING
        self.run_core: Run | None = None
        self._stop = threading.Event()
        self._pubs: dict[str, object] = {}
        self._command_chunk = len(keys.command) + 1  # where the controller's name starts in its key
        self._keyed_for: str | None = None  # the active controller whose command key is _active_key
        self._active_key: str | None = None
        self._active_rejected_as: str | None = None  # its key as a refusal records it
        self._handlers = {
            "command": self._handle_command,
            "wrong_step": self._handle_wrong_step,
            "diagnostics": self._handle_diagnostics,
            "alive": self._handle_alive,
            "lost": self._handle_lost,
            "select": self._handle_select,
            "stop": lambda item: self._stop.set(),
            "wake": lambda item: None,
        }
        self._run_lock = threading.Lock()  # the run's state: the run thread, or a command callback
        self._start_deadline = 0.0
        self._waited_since = 0.0
        self._resent_at = 0.0  # when lockstep last showed its State again
        self._next_tick = 0.0
        self._latest: _Held | None = None
        self._safe_announced = False
        self._dropped_reported = 0
        self.replayed = 0
        self._commands = CommandChannel(session, keys, COMMANDS_FIFO)  # controllers' commands, in Zenoh's FIFO
        self._flood_told: dict[str, float] = {}  # when a kept flooding controller may be told of again
        self._applied = b""  # lockstep: the payload of the command applied last (a copy of it is no fault)
        # the clock thread's wake-up: put on the command channel within this process only, and
        # told apart by a mark no peer can know
        self._wake_token = secrets.token_bytes(16)
        self._clock_running = False
        self._diagnostics_ring = None  # every controller's diagnostics, dropped in Zenoh beyond the ring
        self._active_diagnostics = None
        self._diagnostics_of: str | None = None
        self._standby: dict[str, object] = {}  # a subscriber per live controller other than the active
        self.hearing = Hearing()  # which of those, and the wildcard ("*"), are muted
        self._start_gate = start_gate

    # ---- what the run core and the status see ----

    @property
    def step(self) -> int:
        return self.run_core.step if self.run_core is not None else 0

    @property
    def rejected(self) -> int:
        return self.run_core.rejected if self.run_core is not None else 0

    @property
    def _done(self) -> bool:
        return self.run_core is not None and self.run_core.done

    def _publish(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(key, encoding=JSON)
        pub.put(payload)

    def event(self, kind: str, **detail) -> None:
        self.run_core.event(kind, **detail)

    def stop(self) -> None:
        """Ask the run to end (signal handlers call this); the recording is finished cleanly."""
        self._stop.set()
        self.inbox.put_control(Item("stop"))

    # ---- commands, as the run thread takes them from Zenoh's channel ----

    def _take_commands(self, sample, n: int = COMMANDS_PER_WAKE) -> bool:
        """This command and up to n - 1 waiting behind it: the active controller's handled at
        once, the rest refused from what is cheap to see or deferred. True when the clock thread's
        wake-up was among them. A command on the active key is told from the rest by its key
        alone, and in lockstep refused from its step alone (a flood on that key is taken here, one
        message at a time, and each costs the run what this loop spends on it, until the key's
        refusals pass their budget: ``_commands_flooded``). The loop ends where the active
        controller changes, so that nothing is taken as the one that was active."""
        commands, woken, run, stop = self._commands, False, self.run_core, self._stop
        active = self.arb.active
        if active != self._keyed_for:
            self._keyed_for = active
            self._active_key = None if active is None else self.keys.command_for(active)
            self._active_rejected_as = None if active is None else reject_key(self.keys, "command", active)
        active_key, lockstep = self._active_key, self._checking_steps()
        for i in range(n):
            if i:
                sample = commands.try_recv()
            if sample is None or run.done or stop.is_set():  # the run's end comes first
                break
            try:
                if sample.attachment is None and str(sample.key_expr) == active_key:
                    payload = sample.payload.to_bytes()
                    if not (lockstep and self._refused_step(payload)):
                        self._take_active(Item("command", active, payload, time.monotonic()))
                    else:
                        self._count_refused(active, len(payload))
                else:
                    woken = self._take_command(sample) or woken
            except Exception:  # one bad sample must not end the run
                log.exception("taking a command")
            if self.arb.active != active:
                break
        return woken

    def _take_command(self, sample) -> bool:
        """A command not plainly the active controller's (another key, or an attachment)."""
        attachment = sample.attachment
        if attachment is not None:
            if attachment.to_bytes() == self._wake_token:
                return True  # the clock thread's wake-up
            if self._replayed_here(sample):  # an operator's replay: no fault of the controller named
                self._count_refused(OTHERS, len(sample.payload))
                return False
        name = str(sample.key_expr)[self._command_chunk:]
        if name == self.arb.active:
            item = Item("command", name, sample.payload.to_bytes(), time.monotonic())
            if not self._wrong_step(item):
                self._take_active(item)
            else:
                self._count_refused(name, len(item.payload))
        else:  # foreign commands: refused when the run thread has time, at a bounded rate
            payload = sample.payload.to_bytes()
            self.inbox.defer(Item("command", name, payload, time.monotonic()))
            self._count_refused(OTHERS, len(payload))
        return False

    def _count_refused(self, who: str, size: int) -> None:
        """One refused command of who's window (the active controller's name, or OTHERS)."""
        if self._commands.count(who, size, time.monotonic()):
            self._commands_flooded(who)

    def _commands_flooded(self, who: str) -> None:
        """who's command keys (the active controller's, or OTHERS: every other) brought more
        refused commands in a second than a working controller ever sends (one command a State,
        and a standby none): not heard for a hold-off, the active controller failed over first.
        An active controller nobody can take over from is kept and heard (a slow run, not a
        stopped one, as the watchdog keeps a slow one), and said so every FLOOD_TOLD_S."""
        now, active = time.monotonic(), self.arb.active
        if who == active and not self.arb.can_hand_over():
            if now >= self._flood_told.get(who, 0.0):
                self._flood_told[who] = now + FLOOD_TOLD_S
                window = self._commands.hearing.window(who, now)
                self.event("commands_flooded", controller=who, key=self.keys.command_for(who), messages=window.messages,
                           bytes=window.bytes, window_s=round(window.window_s, 3),
                           reason=f"the active controller's key brought {window.messages} refused commands in "
                                  f"{window.window_s:.2f} s, over the budget of {MUTE_MESSAGES}; it is kept and heard, "
                                  f"since no other live controller can take over (run the twin with --failover "
                                  f"and a standby controller)")  # fmt: skip
            return
        m = self._commands.mute(who, now)
        named = who != OTHERS
        self._say_muted("commands_muted", m, named, self.keys.command_for(who) if named else self.keys.commands,
                        "refused commands",
                        f"commands of {who}" if named else "commands of every controller but the active one",
                        "only the active controller's commands reach the twin")  # fmt: skip
        if who == active:
            self._lose_active(f"flooded its command key: at least {m.messages} refused commands in {m.window_s:.2f} s")
        else:
            self.inbox.drop_commands(self._commands.follow(active))

    def _take_active(self, item: Item) -> None:
        # its diagnostics of the steps before first: several steps may be taken in one drain of
        # the channel, and an answer to the final State must not be taken after the last
        self._take_active_diagnostics()
        self._dispatch(item)

    def _checking_steps(self) -> bool:
        """Lockstep, running: a command for another step than the current one is refused from its step."""
        return self.mode == "lockstep" and self.phase == RUNNING and self.run_core is not None

    def _wrong_step(self, item: Item) -> bool:
        return self._checking_steps() and self._refused_step(item.payload)

    def _refused_step(self, payload: bytes) -> bool:
        """Lockstep: a command on the active key for another step than the current one, refused
        from its step alone, so that a flood on the active key costs the run little; the first of
        each second are recorded whole (with the steps compared), the rest only counted."""
        step, current = peek_step(payload), self.run_core.step
        if step is None or step == current:
            return False  # not a number, or the current step: the full check decides
        if step == current - 1 and payload == self._applied:
            # the very command applied last, again: the controller sends its answer again when it
            # sees its State shown again, and one that arrived late is no fault (it counts towards
            # the key's flood budget all the same, so that copies cannot flood unseen)
            return True
        if not self.run_core.count_rejection(self._active_rejected_as):
            self.inbox.defer(Item("wrong_step", self._keyed_for, (payload, step, current), time.monotonic()))
        return True

    def _replayed_here(self, sample) -> bool:
        """A message `twin replay` put on this twin's keys: counted, never applied nor recorded as
        live (a replay onto a live twin used to put its diagnostics into the live recording). The
        mark proves nothing of the sender: it only ever makes a message count for less."""
        if not is_replayed(sample):
            return False
        self.replayed += 1
        return True

    def _wake(self) -> None:
        """Wake the run thread waiting on the command channel (from the clock thread only: the
        channel may be full, and then this waits until the run thread made room)."""
        import zenoh

        self.session.put(self._commands.wake_key, b"", attachment=self._wake_token,
                         allowed_destination=zenoh.Locality.SESSION_LOCAL)  # fmt: skip

    def _clock(self) -> None:
        """The clock thread: wakes the run thread for what does not come on the command channel,
        control items (stop, liveliness, selections) and its clocks (the realtime tick, the
        lockstep watchdog, at least every IDLE_S for the recording and the diagnostics)."""
        while self._clock_running:
            self.inbox.wait(max(MIN_WAKE_S, self._wait_s()))
            if not self._clock_running:
                return
            try:
                self._wake()
            except Exception:  # the session is closing
                if self._clock_running:
                    log.exception("waking the run thread")
                    time.sleep(IDLE_S)

    def _on_liveliness(self, sample) -> None:
        import zenoh

        try:
            name = self.keys.controller_from_alive_key(sample.key_expr)
            put = sample.kind == zenoh.SampleKind.PUT
            self.arb.seen(name, put)
            self.inbox.put_control(Item("alive" if put else "lost", name, None, time.monotonic()))
        except Exception:
            log.exception("liveliness callback")

    def _on_scenario_query(self, query) -> None:
        query.reply(self.keys.scenario, encode_json(self.published_scenario.to_dict()), encoding=JSON)

    def _on_control_query(self, query) -> None:
        raw = query.payload.to_bytes() if query.payload is not None else b""
        reply = self.status() if not raw.strip() else Refused(
            False, f"{self.keys.control} answers status only (an empty query); send {{\"select\": NAME}} to {self.keys.select}")
        query.reply(self.keys.control, encode_json(reply), encoding=JSON)

    def _on_select_query(self, query) -> None:
        raw = query.payload.to_bytes() if query.payload is not None else b""
        query.reply(self.keys.select, encode_json(self._select_request(raw)), encoding=JSON)

    def status(self) -> Status:
        alive, active = self.arb.snapshot()
        return Status(self.keys.twin, self.published_scenario.name, self.mode, self.phase, self.step, self.phase == RUNNING,
                      self.phase == FINISHED, active, alive, self.failover, self.rejected, self.inbox.total_dropped,
                      self.replayed, self.hearing.mutes, self.hearing.not_heard(), self._commands.hearing.mutes,
                      self._commands.hearing.not_heard())  # fmt: skip

    def _select_request(self, raw: bytes) -> Switched | Refused:
        try:
            name = decode_select(raw, self.limits)
        except MessageRejected as exc:
            return Refused(False, f'{exc}; expected {{"select": NAME}}')
        if self.phase == FINISHED:
            return Refused(False, "the run is finished")
        sel = _Selection(name)
        if not self.inbox.put_control(Item("select", name, sel)):
            return Refused(False, "the twin is overloaded; try again")
        if not sel.done.wait(SELECT_TIMEOUT_S):
            with sel.lock:
                if sel.reply is None:
                    sel.cancelled = True
                    if self.phase == FINISHED:
                        return Refused(False, "the run is finished")
                    return Refused(False, f"the twin did not take the selection within {SELECT_TIMEOUT_S:g} s")
        return sel.reply

    # ---- the run ----

    def run(self) -> RunSummary:
        keys, s = self.keys, self.session
        t0 = time.perf_counter()
        with open_plant(self.scenario, self.fmu_path) as plant:
            self.run_core = Run(self.scenario, plant, keys, record=self.recorder, publish=self._publish,
                                publish_applied=self.publish_applied)  # fmt: skip
            # Everything a controller may ask for exists before the token says the twin is here.
            # every controller's commands, in arrival order, for the run thread to take
            self._commands.open()
            declared = [
                s.liveliness().declare_subscriber(keys.alive_controllers, self._on_liveliness, history=True),
                s.declare_queryable(keys.scenario, self._on_scenario_query),
                s.declare_queryable(keys.select, self._on_select_query),
            ]
            # Status stays answerable until the session closes, so "finished" can be seen.
            s.declare_queryable(keys.control, self._on_control_query)
            # the diagnostics of names without a liveliness token (a controller's own come through
            # a subscriber by its name: _hear, _follow_active_diagnostics), into a ring that drops
            # in Zenoh, not in Python
            self._declare_wildcard()
            token = s.liveliness().declare_token(keys.alive_twin)
            try:
                self._loop()
            finally:
                with self._run_lock:
                    self._follow_active_diagnostics(None)
                    for name in list(self._standby):
                        self._standby.pop(name).undeclare()
                    if self._diagnostics_ring is not None:
                        self._diagnostics_ring.undeclare()
                        self._diagnostics_ring = None
                    self.phase = FINISHED
                token.undeclare()
                for d in declared:
                    d.undeclare()
                self._commands.close()
            self._report_overload()
            return self.run_core.finish(self.arb.active or SAFE, time.perf_counter() - t0, self._stop.is_set())

    def _loop(self) -> None:
        self._start_deadline = time.monotonic() + self.start_timeout_s
        self._clock_running = True
        clock = threading.Thread(target=self._clock, name="twin-clock", daemon=True)
        clock.start()
        try:
            while not self._stop.is_set():
                with self._run_lock:
                    try:
                        self._advance()
                    except TwinStartError:
                        raise
                    except Exception as exc:  # a clock's step failed: said, and the run goes on
                        log.exception("advancing the run")
                        self.run_core.safe_event("error", item="clock", reason=f"{type(exc).__name__}: {exc}")
                    if self._done:
                        return
                sample = self._commands.recv()  # a command, or the clock thread's wake-up
                with self._run_lock:
                    self._take_control()
                    if self._stop.is_set():
                        break
                    woken = self._take_commands(sample)
                    # refusals and other controllers' diagnostics wait for time the active
                    # controller does not need: a few per command taken, more when the clock woke
                    # the run thread
                    n = OTHERS_PER_WAKE if woken else OTHERS_PER_STEP
                    for _ in range(n):
                        item = self.inbox.take_deferred()
                        if item is None:
                            break
                        self._dispatch(item)
                    if not self._done:  # an answer to the final State is no step of the run
                        self._take_diagnostics(n)
                    self._housekeeping()
        finally:
            self._clock_running = False
            self.inbox.ring()
            for _ in range(COMMANDS_FIFO):  # room for a wake-up the clock thread may be waiting to put
                if self._commands.try_recv() is None:
                    break
            clock.join(1.0)

    def _take_control(self) -> None:
        # after a stop nothing more is carried out (a controller lost at the end of a run must not
        # become a safe step of it)
        while not self._stop.is_set() and (item := self.inbox.take_control()) is not None:
            self._dispatch(item)

    def _take_active_diagnostics(self) -> None:
        """The active controller's diagnostics waiting in their ring, under their budget."""
        active, ring = self._diagnostics_of, self._active_diagnostics
        for _ in range(ACTIVE_DIAGNOSTICS_RING if ring is not None else 0):
            sample = ring.try_recv()
            if sample is None:
                return
            self._admit_diagnostics(active, sample, len(sample.payload), True)

    def _take_diagnostics(self, n: int = DIAGNOSTICS_RING) -> None:
        """The active controller's diagnostics, and up to n from each other subscriber, under
        their budgets."""
        self._take_active_diagnostics()
        now = time.monotonic()
        for name, sub in list(self._standby.items()):
            self._take_others(name, sub, n, now)
        if self._diagnostics_ring is not None:
            self._take_others("*", self._diagnostics_ring, n, now)

    def _take_others(self, who: str, sub, n: int, now: float) -> None:
        """Up to n diagnostics from the subscriber of a controller other than the active one (who:
        its name) or from the wildcard ("*"); muted at once when they pass their budget."""
        for name, sample in self._waiting(who, sub, min(n, DIAGNOSTICS_RING)):
            size = len(sample.payload)
            if self.hearing.count(who, size, now):
                self.inbox.drop_diagnostics(name)
                self._mute(who, sub, now)
                return
            self._admit_diagnostics(name, sample, size, False)

    def _admit_diagnostics(self, name: str, sample, size: int, active: bool) -> None:
        """One of name's diagnostics into the run, unless a replay put it or it is over its budget."""
        if not (sample.attachment is not None and self._replayed_here(sample)) \
                and not self.inbox.diagnostics_full(name, size, active):  # fmt: skip
            self._dispatch(Item("diagnostics", name, sample.payload.to_bytes(), time.time_ns()))

    def _waiting(self, who: str, sub, n: int):
        """Up to n samples waiting in who's subscriber, each with the controller it is of (the
        wildcard's that a subscriber of its own takes passed over)."""
        for _ in range(n):
            sample = sub.try_recv()
            if sample is None:
                return
            name = self._heard_as(who, sample)
            if name is not None:
                yield name, sample

    def _heard_as(self, who: str, sample) -> str | None:
        """The controller a sample from who's subscriber is of; None when the wildcard brought
        what a subscriber of its own takes (the active controller's, or a heard standby's)."""
        if who != "*":
            return who
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        return None if name == self._diagnostics_of or name in self._standby else name

    def _mute(self, who: str, sub, now: float) -> None:
        """Stop hearing who (a controller other than the active one, or "*", the wildcard) for a
        hold-off: its subscriber undeclared, Zenoh no longer sends what it puts to the twin (a
        flood dropped here would still cost its transport and delivery), and it cannot be counted
        meanwhile. What still waits in the ring is counted as dropped first."""
        messages = size = 0
        # never more than a ring holds, while the flood goes on
        for name, sample in self._waiting(who, sub, ACTIVE_DIAGNOSTICS_RING):
            self.inbox.drop_diagnostics(name)
            messages, size = messages + 1, size + len(sample.payload)
        self.hearing.also(who, messages, size)
        sub.undeclare()
        if who == "*":
            self._diagnostics_ring = None
        else:
            del self._standby[who]
        m = self.hearing.mute(who, now)
        self._say_muted("diagnostics_muted", m, who != "*", self.keys.diagnostics(who), "messages",
                        f"diagnostics of {who}" if who != "*" else "diagnostics of names without a liveliness token",
                        "what it sends does not reach the twin and is not counted")  # fmt: skip

    def _say_muted(self, kind: str, m, named: bool, key: str, counted: str, heard: str, meanwhile: str) -> None:
        """One event for a mute, diagnostics' or commands': whose (named: a controller's, else a
        wildcard's), for how long, and at least what was counted before it against the budget."""
        self.event(kind, controller=m.who if named else None, key=key, muted_s=m.seconds, messages_at_least=m.messages,
                   bytes_at_least=m.bytes, window_s=round(m.window_s, 3),
                   budget={"messages": MUTE_MESSAGES, "bytes": MUTE_BYTES, "per_s": MUTE_WINDOW_S},
                   reason=f"{heard} muted for {m.seconds:g} s: at least {m.messages} {counted} / {m.bytes} bytes "
                          f"in the last {m.window_s:.2f} s, over the budget of {MUTE_MESSAGES} {counted} or "
                          f"{MUTE_BYTES // 1024} KiB in {MUTE_WINDOW_S:g} s; while muted, {meanwhile}")  # fmt: skip

    def _hear_again(self, now: float) -> None:
        """Subscribers whose hold-off is over, declared again."""
        for who in self.hearing.due(now):
            self.hearing.heard_again(who, now)
            if who == "*":
                self._declare_wildcard()
            else:
                self._hear(who)

    def _declare_wildcard(self) -> None:
        import zenoh

        if self._diagnostics_ring is None:
            self._diagnostics_ring = self.session.declare_subscriber(
                self.keys.all_diagnostics, zenoh.handlers.RingChannel(DIAGNOSTICS_RING))

    def _hear(self, name: str) -> None:
        """A subscriber of its own for a live controller other than the active one, unless it is
        muted or HEARD_NAMES are heard already (then only the wildcard hears it)."""
        import zenoh

        if (name == self._diagnostics_of or name in self._standby or len(self._standby) >= HEARD_NAMES
                or not NAME_PATTERN.fullmatch(name) or self.hearing.muted(name, time.monotonic())
                or not self.arb.is_alive(name)):  # fmt: skip
            return
        self._standby[name] = self.session.declare_subscriber(
            self.keys.diagnostics(name), zenoh.handlers.RingChannel(STANDBY_DIAGNOSTICS_RING))

    def _unhear(self, name: str) -> None:
        """A controller that is gone: what it sent taken, its subscriber undeclared."""
        sub = self._standby.get(name)
        if sub is not None:
            self._take_others(name, sub, STANDBY_DIAGNOSTICS_RING, time.monotonic())
            sub = self._standby.pop(name, None)  # (unless that muted it)
            if sub is not None:
                sub.undeclare()

    def _follow_active(self, name: str | None) -> None:
        """Hear the newly active controller (None: nobody is active): its diagnostics, and its
        commands even while other command keys are muted."""
        self._follow_active_diagnostics(name)
        self.inbox.drop_commands(self._commands.follow(name))

    def _follow_active_diagnostics(self, name: str | None) -> None:
        """A ring of the active controller's diagnostics alone (they come once a step and must not
        wait in the ring with the others', nor ever be muted), moved when the active one changes;
        what waits is taken first, unless the run is over (an answer to the final State is no step
        of the run). The one that was active is heard on as a standby in the ring it had."""
        import zenoh

        if name == self._diagnostics_of:
            return
        old, ring = self._diagnostics_of, self._active_diagnostics
        if name is not None:
            self._take_diagnostics()
            own = self._standby.pop(name, None)
            if own is not None:
                own.undeclare()
            self.hearing.forget(name)
        self._active_diagnostics, self._diagnostics_of = None, name
        if ring is not None:
            if name is not None and self.arb.is_alive(old) and len(self._standby) < HEARD_NAMES:
                self._standby[old] = ring
            else:
                ring.undeclare()
        if name is not None:
            self._active_diagnostics = self.session.declare_subscriber(
                self.keys.diagnostics(name), zenoh.handlers.RingChannel(ACTIVE_DIAGNOSTICS_RING))

    def _dispatch(self, item: Item) -> None:
        try:
            self._handlers[item.kind](item)
        except Exception as exc:  # one bad item must not end the run
            log.exception("handling %s from %s", item.kind, item.name)
            reason = f"internal error while handling it: {type(exc).__name__}: {exc}"
            try:
                if item.kind in ("command", "diagnostics"):
                    self._reject(reason, item)
                else:
                    self.event("error", item=item.kind, name=item.name, reason=reason)
            except Exception:  # the record or the event failed too (a full disk): logged above
                log.exception("reporting the error")

    def _wait_s(self) -> float:
        now = time.monotonic()
        if self.phase == RUNNING and self.mode == "realtime":
            return min(IDLE_S, max(0.0, self._next_tick - now))
        if self.phase == RUNNING and self.arb.active is not None:
            return min(IDLE_S, max(0.0, self._waited_since + self.timeout_s - now))
        return IDLE_S

    def _advance(self) -> None:
        """The clocks: start the run, take the realtime tick, fire the lockstep watchdog."""
        now = time.monotonic()
        if self.phase == STARTING:
            self._try_start(now)
        elif self.mode == "realtime":
            if now >= self._next_tick:
                self._realtime_tick(now)
        elif self.arb.active is not None and now >= self._waited_since + self.timeout_s:
            self._lockstep_timeout()
        elif self.arb.active is not None:
            self._resend_state(now)

    def _resend_state(self, now: float) -> None:
        """The current State again, every RESEND_S that lockstep waits: a State can be lost on its way
        (in open mode a flood of forged States overruns the ring a controller keeps them in), and
        the run would then wait for its watchdog and take a safe step. So can a command: a controller
        computes a step once, and sends the same answer again for a copy of a State it answered
        (a copy of the command applied last is no fault: ``_refused_step``)."""
        if now >= max(self._waited_since, self._resent_at) + RESEND_S:
            self._resent_at = now
            self.run_core.republish_state()

    def _housekeeping(self) -> None:
        now = time.monotonic()
        if now >= self.hearing.next_due:
            self._hear_again(now)
        if now >= self._commands.hearing.next_due:
            self._commands.hear_again(now, self.arb.active)
        if self.run_core.housekeeping(now):
            self._report_overload()
        if self.recorder is not None:
            self.recorder.maybe_flush()

    # ---- start ----

    def _try_start(self, now: float) -> None:
        if self._start_gate is not None:
            if not self._start_gate():
                self._start_deadline = now + self.start_timeout_s
                return
            self._start_gate = None
        decision = self.arb.initial(timed_out=now > self._start_deadline)
        if decision.active is None:
            if now > self._start_deadline:
                raise TwinStartError(
                    f"no controller of {', '.join(self.preferred)} came alive within {self.start_timeout_s:g} s; "
                    f"start one with 'twin controller --controller NAME'"
                )
            return
        self.phase = RUNNING
        self.event("switch", active=decision.active, previous=None, reason=decision.reason)
        self._follow_active(decision.active)
        self.run_core.start()
        self._waited_since = self._next_tick = time.monotonic()
        self._next_tick += self.scenario.run.dt_s

    # ---- handlers ----

    def _handle_command(self, item: Item) -> None:
        rejected = self.rejected
        self._judge_command(item)
        if self.rejected > rejected and item.name == self.arb.active:  # the active key's refusals count
            self._count_refused(item.name, len(item.payload))

    def _judge_command(self, item: Item) -> None:
        raw, name = item.payload, item.name
        if not NAME_PATTERN.fullmatch(name):
            self._reject("the key's last chunk is not a controller name", item)
            return
        if self.phase != RUNNING:
            self._reject("the run has not started", item)
            return
        try:
            cmd = decode_command(raw, self.limits)
            if cmd.controller != name:
                raise MessageRejected(f"payload names controller {cmd.controller!r} but came on the key of {name!r}")
            self.run_core.check(cmd)
        except MessageRejected as exc:
            self._reject(str(exc), item)
            return
        active = self.arb.active
        if name != active:
            self._reject(f"controller {name!r} is not active (active: {active})", item, cmd.step)
        elif self.mode == "realtime":
            self._hold(cmd, item)
        elif cmd.step != self.step:
            self._reject(f"step {cmd.step} is not the current step {self.step}", item, cmd.step)
        else:
            self._apply(cmd.u_V, cmd.ac_scale, cmd.controller)
            self._applied = raw

    def _handle_wrong_step(self, item: Item) -> None:
        """A command on the active key found in its callback to be for another step: refused with
        the steps it was compared at (it may never be applied later, whatever step comes)."""
        raw, step, current = item.payload
        self._reject(f"step {step} is not the current step {current}", Item("command", item.name, raw, item.t), step)

    def _hold(self, cmd, item: Item) -> None:
        """Realtime: keep the newest command for the next tick; refuse the future and the past."""
        held = self._latest
        if cmd.step > self.step:
            self._reject(f"step {cmd.step} is in the future (current step {self.step})", item, cmd.step)
        elif cmd.step < self.step - 1:
            self._reject(f"step {cmd.step} is stale (current step {self.step})", item, cmd.step)
        elif held is not None and cmd.step <= held.step and held.controller == cmd.controller:
            self._reject(f"step {cmd.step} is not newer than the held command's step {held.step}", item, cmd.step)
        else:
            self._latest = _Held(cmd.u_V, cmd.ac_scale, item.t, cmd.controller, cmd.step)

    def _handle_diagnostics(self, item: Item) -> None:
        if not NAME_PATTERN.fullmatch(item.name):
            self._reject("diagnostics: the key's last chunk is not a controller name", item)
            return
        try:
            d = decode_diagnostics(item.payload, self.limits)
            if d.controller != item.name:
                raise MessageRejected(f"payload names controller {d.controller!r} but came on the key of {item.name!r}")
        except MessageRejected as exc:
            self._reject(f"diagnostics: {exc}", item)
            return
        self.run_core.diagnostics(item.name, item.payload, d.solve_time_s, d.controller == self.arb.active, item.t)

    def _handle_alive(self, item: Item) -> None:
        self._carry_out(self.arb.came_alive(item.name, self.phase == RUNNING))
        self._hear(item.name)

    def _handle_lost(self, item: Item) -> None:
        if self.phase == RUNNING and item.name == self.arb.active:
            self._lose_active("liveliness lost")
        elif not self.arb.is_alive(item.name):  # (a token may come back before this is handled)
            self._unhear(item.name)

    def _handle_select(self, item: Item) -> None:
        sel: _Selection = item.payload
        with sel.lock:
            if sel.cancelled:
                return
            sel.reply, decision = self.arb.select(sel.name, self.phase, self.step)
            self._carry_out(decision)
            sel.done.set()

    def _carry_out(self, decision: Decision) -> None:
        """A controller made active during the run: said, and shown the current State again."""
        if decision.active is None:
            return
        detail = {} if decision.reason is None else {"reason": decision.reason}
        self._follow_active(decision.active)
        self.event(decision.kind, active=decision.active, previous=decision.previous, **detail)
        self.run_core.republish_state()  # the newly active controller learns it is active only now
        self._waited_since = time.monotonic()
        self._latest = None

    # ---- stepping ----

    def _reject(self, reason: str, item: Item, step: int | None = None) -> None:
        self.run_core.reject(reason, reject_key(self.keys, item.kind, item.name), bounded_name(item.name), step,
                             item.payload)  # fmt: skip

    def _apply(self, u, ac_scale: float, controller: str) -> None:
        self.run_core.apply(u, ac_scale, controller)
        self._waited_since = time.monotonic()

    def _apply_safe(self) -> None:
        self._apply(np.zeros(self.scenario.n_electrodes), 1.0, SAFE)

    def _realtime_tick(self, now: float) -> None:
        self._next_tick += self.scenario.run.dt_s  # first: a failing step must not retry at once
        if self._next_tick < now - self.scenario.run.dt_s:  # far behind (a pause): no burst of catch-up steps
            self._next_tick = now + self.scenario.run.dt_s
        held = self._latest
        if held is not None and now - held.t <= self.timeout_s:
            self._apply(held.u_V, held.ac_scale, held.controller)
            self._safe_announced = False
        else:
            self._latest = None
            if not self._safe_announced:
                self.event("timeout", controller=self.arb.active, timeout_s=self.timeout_s)
                self.event("safe", voltages="zero")
                self._safe_announced = True
            self._apply_safe()

    def _lockstep_timeout(self) -> None:
        """No command within the timeout: one step of safe voltages at once. A controller that is
        still alive stays active (it may only be slow) unless failover can hand over to another."""
        name = self.arb.active
        self.event("timeout", controller=name, timeout_s=self.timeout_s)
        if self.arb.on_timeout():
            self._lose_active(f"no command within {self.timeout_s:g} s")
            return
        self._apply_safe()
        self.event("safe", controller=name, voltages="zero")

    def _lose_active(self, why: str) -> None:
        """Safe voltages at once; then fail over or wait for a selection."""
        lost, decision = self.arb.lose()
        self._follow_active(decision.active)
        if lost is not None:
            self._hear(lost)  # still alive (only slow): heard on as a standby
        self.event("controller_lost", controller=lost, reason=why)
        self._latest = None
        if self.mode != "realtime":  # in realtime the clock takes the next step, with safe voltages
            self._apply_safe()
        self.event("safe", controller=lost, voltages="zero")
        if decision.active is not None:
            self._carry_out(decision)
            return
        self._waited_since = time.monotonic()
        self.event("waiting", reason="no active controller; select one with 'twin switch NAME'")

    def _report_overload(self) -> None:
        """What overload dropped since the last report, as one event."""
        dropped = self.inbox.total_dropped
        if dropped > self._dropped_reported:
            self.event("overload", dropped=dropped - self._dropped_reported, dropped_total=dropped,
                       lanes=dict(self.inbox.dropped), diagnostics=self.inbox.take_dropped_diagnostics())  # fmt: skip
            self._dropped_reported = dropped
