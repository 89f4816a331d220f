"""Run any registered controller on the bus, one run after another.

For each run the service waits for the twin, takes the scenario from its ``scenario`` queryable,
resets its controller, declares its liveliness token and, while it is the active controller,
answers each State with a Command on ``command/<name>`` and publishes its diagnostics.

Nothing it receives is obeyed unchecked. States and events are decoded strictly (garbage is
logged and ignored); an event only makes the service ask the twin's ``status`` queryable who is
active or whether the run is over, so a forged event changes nothing. Each step has a time
budget (``controller_service.worker``): the twin always hears an answer in time.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import zenoh

from controller_service.base import Command, Diagnostics, Observation
from controller_service.diagnostics import checked_command, diagnostics_payload
from controller_service.worker import StepResult, SupervisedController, WorkerError
from nanowire_core.bus import JSON, Keys
from nanowire_core.ratelog import RateLimitedLog
from nanowire_core.messages import (
    DEFAULT_LIMITS, Limits, MessageRejected, StateMessage, decode_event, decode_json,
    decode_state, encode_command,
)  # fmt: skip

log = logging.getLogger("controller_service")

LOCKSTEP_BUDGET_S = 2.0  # default step budget in lockstep; realtime takes REALTIME_BUDGET_FRACTION of dt
REALTIME_BUDGET_FRACTION = 0.5
QUERY_TIMEOUT_S = 1.0  # every wait is short, so that a stop request is heard within 2 s
# Samples of states and of events that wait for the service, the newest kept: it needs only the
# newest state, and an event only makes it ask the twin (at most 4 x 4 MiB, the bus's limit).
RING = 4


class ServiceError(RuntimeError):
    pass


def query_json(session, key: str, payload: str | bytes | None = None, timeout_s: float = 5.0,
               limit: int = DEFAULT_LIMITS.scenario_bytes):  # fmt: skip
    """The first well-formed JSON reply of a query on key, or None when nobody answered."""
    kwargs = {"timeout": timeout_s}
    if payload is not None:
        kwargs["payload"] = payload
        kwargs["encoding"] = JSON
    for reply in session.get(key, **kwargs):
        if reply.ok is not None:
            try:
                return decode_json(reply.ok.payload.to_bytes(), limit, f"reply on {key}")
            except MessageRejected as exc:
                log.warning("ignored a reply: %s", exc)
    return None


class ControllerService:
    def __init__(
        self,
        name: str,
        session,
        keys: Keys,
        *,
        twin_timeout_s: float | None = None,
        once: bool = False,
        step_budget_s: float | None = None,
        limits: Limits = DEFAULT_LIMITS,
        announce=None,
    ) -> None:
        """announce: told in a line when the service is live for a run (its first compile, if any,
        said before by the controller itself); None: logged at info."""
        self.name = name
        self._announce = announce or log.info
        self.session = session
        self.keys = keys
        self.twin_timeout_s = twin_timeout_s
        self.once = once
        self.step_budget_s = step_budget_s
        self.limits = limits
        self._done = threading.Event()
        self._inbox = _Inbox()
        self.controller = SupervisedController(name, stop=self._done.is_set)
        self._garbage = RateLimitedLog(log)
        self.commands_sent = 0
        self.runs = 0
        self._run: _Run | None = None

    def stop(self) -> None:
        self._done.set()
        self._inbox.put("stop")

    # ---- Zenoh callbacks: hand over, never raise ----

    def _on_state(self, sample) -> None:
        run = self._run
        if run is None:  # between runs: the next run starts from the twin's next state
            return
        try:
            if self.controller.inline:  # answered here: no hand-over between threads
                good = run.offer(sample.payload)
            elif good := run.note(sample.payload):
                # Decoded here, so that nothing queues while a step is being answered: the run
                # keeps the newest good state, the service's thread answers it when it is free.
                self._inbox.put("state")
            if good and run.shown_again and not run.active:
                # The twin shows a State again after a switch and while it waits for an answer;
                # the switch's event may have been pushed out of the events ring by a flood of
                # others (rejections), so a standby asks the twin whether it is active now.
                self._inbox.put("check", "state shown again")
        except Exception:  # nothing from the bus may take the service down
            log.exception("answering a state")

    def _on_event(self, sample) -> None:
        try:
            ev = decode_event(sample.payload.to_bytes(), self.limits)
        except MessageRejected as exc:
            self._garbage.warn("event", f"ignored an event: {exc}")
            return
        if ev.kind in ("switch", "failover", "controller_lost", "finish"):
            self._inbox.put("check", ev.kind)

    def _on_twin_liveliness(self, sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            self._inbox.put("twin_gone")

    # ---- runs ----

    def run(self) -> int:
        """Serve runs until stopped (or one run with ``once``)."""
        try:
            while not self._done.is_set():
                try:
                    self._serve_one_run()
                except ServiceError:
                    if self.once:
                        raise
                    log.exception("run failed; waiting for the next")
                    self._done.wait(1.0)
                if self.once:
                    break
        finally:
            self.controller.close()
        return 0

    def _wait_for_twin(self) -> bool:
        deadline = None if self.twin_timeout_s is None else time.monotonic() + self.twin_timeout_s
        said = False
        while not self._done.is_set():
            for reply in self.session.liveliness().get(self.keys.alive_twin, timeout=1.0):
                if reply.ok is not None:
                    return True
            if deadline is not None and time.monotonic() > deadline:
                raise ServiceError(
                    f"no twin '{self.keys.twin}' answered within {self.twin_timeout_s:g} s; start one with "
                    f"'twin serve' and check --connect / --twin-id"
                )
            if not said:
                log.info("waiting for twin %s", self.keys.twin)
                said = True
            self._done.wait(0.2)
        return False

    def _scenario(self):
        from nanowire_core.scenario import Scenario

        d = None
        for _ in range(5):
            d = query_json(self.session, self.keys.scenario, timeout_s=QUERY_TIMEOUT_S, limit=self.limits.scenario_bytes)
            if d is not None or self._done.is_set():
                break
        if d is None:
            raise ServiceError(f"the twin did not answer the query on {self.keys.scenario}")
        try:
            return Scenario.from_dict(d, source=self.keys.scenario)
        except Exception as exc:  # a scenario from the bus is input like any other
            raise ServiceError(f"the twin's scenario is not usable: {exc}") from None

    def _status(self) -> dict | None:
        st = query_json(self.session, self.keys.control, timeout_s=QUERY_TIMEOUT_S, limit=self.limits.query_bytes * 16)
        return st if isinstance(st, dict) else None

    def _serve_one_run(self) -> None:
        keys, s = self.keys, self.session
        if not self._wait_for_twin():
            return
        scenario = self._scenario()
        try:
            self.controller.reset(scenario)
        except WorkerError as exc:
            if self._done.is_set():
                return
            raise ServiceError(str(exc)) from None
        budget = self.step_budget_s
        if budget is None:
            budget = (REALTIME_BUDGET_FRACTION * scenario.run.dt_s if scenario.run.mode == "realtime"
                      else LOCKSTEP_BUDGET_S)  # fmt: skip
        if self._inbox.clear():
            self._done.set()
        pub_cmd = s.declare_publisher(keys.command_for(self.name), encoding=JSON)
        pub_diag = s.declare_publisher(keys.diagnostics(self.name), encoding=JSON)
        # The run exists before its subscribers, so that every state it hears has a place to go.
        self._run = run = _Run(self, scenario, budget, pub_cmd, pub_diag, active=False)
        subs = [
            _subscribe_newest(s, keys.state, self._on_state, RING),
            _subscribe_newest(s, keys.events, self._on_event, RING),
            s.liveliness().declare_subscriber(keys.alive_twin, self._on_twin_liveliness),
        ]
        token = s.liveliness().declare_token(keys.alive_controller(self.name))
        self._announce(f"live for scenario {scenario.name} on twin {keys.twin} (step budget {budget:g} s)")
        self.runs += 1
        try:
            self._loop(run)
        finally:
            token.undeclare()
            for sub in subs:
                sub.undeclare()
            pub_cmd.undeclare()
            pub_diag.undeclare()

    def _loop(self, run: _Run) -> None:
        try:
            st = self._status() or {}
            run.set_active(st.get("active") == self.name)
            self._serve(run)
        finally:
            self._run = None
            run.close()  # waits for an answer in progress, so the publishers can go

    def _serve(self, run: _Run) -> None:
        while not self._done.is_set():
            got = self._inbox.get(timeout_s=0.5)
            if got is None:
                continue
            kind, details = got
            if kind == "stop":
                return
            if kind == "twin_gone":
                log.info("twin gone")
                return
            if kind == "check":  # one status query for all the events that came since the last
                st = self._status()
                if st is None or st.get("phase") == "finished":
                    if "finish" in details:
                        return  # confirmed, or the twin is gone with its queryables
                elif "finish" in details:
                    self._garbage.warn("unconfirmed", "ignored a finish event the twin does not confirm")
                # unconfirmed (no answer): as before; either way the newest state is answered
                run.set_active(run.active if st is None else st.get("active") == self.name)
            elif kind == "state":
                try:
                    run.answer_newest()
                except Exception:  # e.g. the session closing under a put: this run is over, not the service
                    log.exception("answering a state")
                    return

    def _answer(self, state, run: _Run) -> None:
        obs = Observation(step=state.step, t_s=state.t_s, x_m=state.x_m, y_m=state.y_m, theta_rad=state.theta_rad,
                          detected=state.detected)  # fmt: skip
        result = self.controller.step(obs, run.budget)
        cmd = result.command
        # What goes on the bus is checked like anything the twin receives, by the twin's own rule: a
        # controller's NaN or wrong length would only be refused there, and lockstep would wait.
        try:
            checked_command(self.name, obs.step, cmd, run.n_electrodes, run.u_bound)
        except MessageRejected as exc:
            cmd = Command(np.zeros(run.n_electrodes), 1.0, Diagnostics(cmd.diagnostics.solve_time_s, None,
                          f"fallback: the controller's command is not valid ({exc}); zero volts"))  # fmt: skip
            result = StepResult(cmd, fallback=True)
        run.send_command(obs.step, encode_command(self.name, obs.step, cmd.u_V, cmd.ac_scale))
        self.commands_sent += 1
        run.pub_diag.put(diagnostics_payload(self.name, obs.step, cmd, result.fallback, self.controller.restarts))


class _Run:
    """One run's answering state: the newest state, whether this controller is active, the step
    answered last."""

    def __init__(self, service: ControllerService, scenario, budget: float, pub_cmd, pub_diag, active: bool) -> None:
        self.s = service
        self.n_wires = scenario.n_wires
        self.n_electrodes, self.u_bound = scenario.n_electrodes, scenario.device.u_bound_V
        self.lockstep = scenario.run.mode == "lockstep"
        self.budget = budget
        self.pub_cmd, self.pub_diag = pub_cmd, pub_diag
        self.active = active
        self.newest: StateMessage | None = None
        self.shown_again = False  # the newest State had the step of the one before it
        self.answered = -1
        self.sent: tuple[int, bytes] | None = None  # the last command put: its step and payload
        self.lock = threading.Lock()  # held while a state is answered
        self._newest_lock = threading.Lock()  # never held long: states keep arriving meanwhile

    def note(self, payload: zenoh.ZBytes) -> bool:
        """Keep a State as the newest if it is good; True if it was (``shown_again`` then says
        whether it is the step of the newest one before it)."""
        try:
            state = decode_state(_bounded_bytes(payload, self.s.limits.state_bytes), self.n_wires, self.s.limits)
        except MessageRejected as exc:  # the newest good state stays the one to answer
            self.s._garbage.warn("state", f"ignored a state: {exc}")
            return False
        with self._newest_lock:
            self.shown_again = self.newest is not None and self.newest.step == state.step
            self.newest = state
        return True

    def offer(self, payload: zenoh.ZBytes) -> bool:
        if not self.note(payload):
            return False
        self.answer_newest()
        return True

    def answer_newest(self) -> None:
        """Answer the newest state (older ones are already past)."""
        with self.lock:
            self._answer_newest()

    def set_active(self, active: bool) -> None:
        # States and events arrive on different subscribers, in either order: once active,
        # answer the newest state, unless it was answered already.
        with self.lock:
            self.active = active
            self._answer_newest()

    def close(self) -> None:
        with self.lock:
            self.active = False

    def send_command(self, step: int, payload: bytes) -> None:
        self.sent = (step, payload)
        self.pub_cmd.put(payload)

    def _answer_newest(self) -> None:
        with self._newest_lock:
            state, again = self.newest, self.shown_again
        if state is None or not self.active:
            return
        if state.step == self.answered:  # a step is answered once
            if again and self.lockstep and self.sent is not None and self.sent[0] == state.step:
                # Lockstep shows a State again only while it waits for its answer: the answer was
                # lost on its way (a congested link, or a subscriber of the twin's declared so
                # lately that this session did not know it yet), so the same answer goes again.
                # The twin applies one command a step, and takes a late copy of it as no fault.
                self.pub_cmd.put(self.sent[1])
            return
        self.answered = state.step
        self.s._answer(state, self)


def _subscribe_newest(session, key: str, on_sample, capacity: int):
    """A subscriber whose samples wait in a ring of capacity (the oldest dropped when it is full)
    for a thread of its own to hand them to on_sample. A Python callback instead would get
    zenoh-python's queue of 256 samples of up to 4 MiB each, filled while the service is busy."""
    sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))

    def pump() -> None:
        for sample in sub:  # ends when the subscriber is undeclared
            try:
                on_sample(sample)
            except Exception:  # nothing from the bus may end the subscription
                log.exception("handling a sample on %s", key)

    threading.Thread(target=pump, name=f"subscriber {key}", daemon=True).start()
    return sub


def _bounded_bytes(payload: zenoh.ZBytes, limit: int) -> bytes | zenoh.ZBytes:
    """Zenoh's payload as bytes when the decoder can take it; beyond limit, the payload itself,
    which the decoder refuses for its size unread. Copies of a flood of large forged messages
    would otherwise stay with the allocator long after they are refused."""
    return payload.to_bytes() if len(payload) <= limit else payload


class _Inbox:
    """What the service's thread has to do, bounded whatever arrives: each kind at most once,
    with the set of its details (a State waits in its run, so one "state" stands for any number)."""

    ORDER = ("stop", "twin_gone", "check", "state")

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._pending: dict[str, set] = {}

    def put(self, kind: str, detail: str | None = None) -> None:
        with self._cond:
            details = self._pending.setdefault(kind, set())
            if detail is not None:
                details.add(detail)
            self._cond.notify()

    def get(self, timeout_s: float) -> tuple[str, set] | None:
        """The most urgent kind pending and its details, or None after timeout_s."""
        with self._cond:
            if not self._pending:
                self._cond.wait(timeout_s)
            for kind in self.ORDER:
                if kind in self._pending:
                    return kind, self._pending.pop(kind)
            return None

    def clear(self) -> bool:
        """Forget what is pending (it belonged to the last run); True if a stop was among it."""
        with self._cond:
            stop = "stop" in self._pending
            self._pending.clear()
            return stop
