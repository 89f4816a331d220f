"""One run's semantics, whichever way it is driven: over the bus, in process, or as a campaign case.

``Run`` owns the plant and what a step means: the camera between the plant and what controllers
see, the check every command passes before it is applied, the safe voltages, the finish test,
collisions, events, and what is recorded (state, truth, applied command, rejections, events,
diagnostics, summary; the scene is derived by the sinks, ``twin.outputs``). It knows nothing of
Zenoh or of who is active: an adapter (``twin.service`` over the bus, ``twin.inprocess`` in one
process) decides which command to apply and when, and hands the core what it received.

Messages leave through two ports: ``publish(key, payload)`` (the bus; nothing in process) and
``record`` (anything with ``write_raw(topic, payload, log_time_ns)``: a recorder, the live view, or
both behind ``RunOutputs``). A plant step that fails ends the run at once with an ``error`` event
and the failure in the summary: a plant that refused one step would refuse every retry.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from typing import Callable, Protocol

import numpy as np

from nanowire_core.bus import Keys
from nanowire_core.messages import (
    CommandMessage, Event, MessageRejected, Received, Rejected, check_command, encode_command, encode_json,
    encode_state,
)  # fmt: skip
from nanowire_core.scenario import MIN_WIRE_DISTANCE_UM
from twin.camera import camera_for
from twin.summary import RunSummary, SolveTimes, all_within, position_errors_um

log = logging.getLogger("twin.run")

SAFE = "safe"  # controller name recorded for the run's own safe-voltage commands
COLLISION_DISTANCE_M = MIN_WIRE_DISTANCE_UM * 1e-6  # closer than two starts may be: a collision
REJECTION_EVENTS_PER_S = 100  # beyond this, rejections are recorded but announced as a count
# Beyond this many a second on one key, a refused payload is counted, not recorded whole: a peer
# that floods (even the active controller's own key) must not fill the disk or hold the run.
REJECTIONS_RECORDED_PER_KEY_PER_S = 100
COUNTED_KEYS = 64  # keys counted one by one in a second; the rest under "*"


class Sink(Protocol):
    def write_raw(self, topic: str, payload: bytes, log_time_ns: int | None = None) -> None: ...


class Run:
    """The run of one scenario on one plant. Not thread-safe: one thread (or lock) drives it."""

    def __init__(self, scenario, plant, keys: Keys | None = None, *, record: Sink | None = None,
                 publish: Callable[[str, bytes], None] | None = None, max_steps: int | None = None,
                 stop_on_success: bool = True, publish_applied: bool = False) -> None:  # fmt: skip
        self.scenario = scenario
        self.plant = plant
        self.keys = keys or Keys()
        self.record = record
        self._publish = publish
        self.max_steps = scenario.run.max_steps if max_steps is None else max_steps
        self.stop_on_success = stop_on_success
        # the applied command on the bus too, for a shadow that follows this run (a device's twin)
        self.publish_applied = publish_applied
        self.camera = camera_for(scenario)
        self.targets = scenario.targets_m()
        self.n_electrodes = scenario.n_electrodes
        self.step = 0
        self.t_s = 0.0
        self.outputs: np.ndarray = plant.outputs
        self.seen: np.ndarray = self.outputs  # what the controllers were shown of the current step
        self.detected: np.ndarray | None = None
        self.state_payload: bytes | None = None
        self.success = False
        self.done = False
        self.error: str | None = None  # why the plant failed, when it did
        self.rejected = 0
        self.solve_times = SolveTimes()
        self.colliding: set[tuple[int, int]] = set()
        self.collided: set[tuple[int, int]] = set()  # every pair that ever collided
        self._pairs = np.triu_indices(scenario.n_wires, 1)
        self._window_start = time.monotonic()
        self._window_events = 0
        self._suppressed = 0
        self._recorded_per_key: dict[str, int] = {}
        self._pending: dict[str, int] = {}  # passed on by count_rejection, to be recorded whole
        self._unrecorded: dict[str, int] = {}
        self._uncounted_events = 0  # rejections counted elsewhere, never announced one by one
        self._counts = threading.Lock()  # the counts above: a command callback counts beside the run

    # ---- ports ----

    def send(self, key: str, payload: bytes, record: bool = True, t_ns: int | None = None) -> None:
        if self._publish is not None:
            self._publish(key, payload)
        if record and self.record is not None:
            self.record.write_raw(key, payload, t_ns)

    def write(self, key: str, payload: bytes, t_ns: int | None = None) -> None:
        """Recorded only (truth, applied command, rejections, diagnostics)."""
        if self.record is not None:
            self.record.write_raw(key, payload, t_ns)

    def event(self, kind: str, **detail) -> None:
        self.send(self.keys.events, encode_json(Event(kind, self.step, self.t_s, detail)))
        log.info("event %s %s", kind, detail)

    def safe_event(self, kind: str, **detail) -> None:
        """An event that must not raise (reporting a failure while the disk is full, ...)."""
        try:
            self.event(kind, **detail)
        except Exception:
            log.exception("event %s", kind)

    # ---- the run ----

    def start(self) -> None:
        """State 0 out; the run may be over before the first step (every wire on its target)."""
        self.publish_state()
        self._check_done()

    @property
    def _heard(self) -> bool:
        """Whether anything takes the run's messages (a bus, a recording): else none is encoded."""
        return self._publish is not None or self.record is not None

    def publish_state(self) -> None:
        self.t_s = self.plant.time
        if self.camera is None:
            self.seen, self.detected = self.outputs, None
        else:  # controllers see what the camera measured; the truth is recorded beside it
            self.seen, self.detected = self.camera.measure(self.outputs)
        if not self._heard:
            return
        self.state_payload = encode_state(self.step, self.t_s, self.seen, self.detected)
        if self.camera is not None:
            self.write(self.keys.truth, encode_state(self.step, self.t_s, self.outputs))
        self.send(self.keys.state, self.state_payload)

    def republish_state(self) -> None:
        """The current State again, on the bus only (the recording keeps one State per step)."""
        if self.state_payload is not None:
            self.send(self.keys.state, self.state_payload, record=False)

    def check(self, cmd: CommandMessage) -> None:
        """Raises MessageRejected when the command cannot be applied to this device: the one rule."""
        check_command(cmd, self.n_electrodes, self.scenario.device.u_bound_V)

    def apply(self, u, ac_scale: float, controller: str) -> None:
        """Step the plant with checked voltages u (a list or an array), publish the next State."""
        applied_ns = time.time_ns()
        try:
            self.outputs = self.plant.step(u, self.scenario.run.dt_s, ac_scale)
        except Exception as exc:  # the plant refused: retrying would fail the same way
            self._fail(exc)
            return
        self.step += 1
        self.publish_state()
        if self._heard:  # recorded after the State is out, with the time it was applied
            applied = encode_command(controller, self.step - 1, u, ac_scale)
            if self.publish_applied:
                self.send(self.keys.command, applied, t_ns=applied_ns)
            else:
                self.write(self.keys.command, applied, applied_ns)
        self._check_collisions()
        self._check_done()

    def apply_safe(self) -> None:
        self.apply(np.zeros(self.n_electrodes), 1.0, SAFE)

    def _fail(self, exc: Exception) -> None:
        log.error("the plant failed at step %d", self.step, exc_info=exc)
        self.error = f"the plant failed at step {self.step}: {type(exc).__name__}: {exc}"[:2000]
        self.done = True
        self.safe_event("error", item="plant", reason=self.error)

    def _check_done(self) -> None:
        errors = position_errors_um(self.outputs[0], self.outputs[1], self.targets)
        self.success = all_within(errors, self.scenario.run.tolerance_um)
        self.done = self.done or (self.success and self.stop_on_success) or self.step >= self.max_steps

    def _check_collisions(self) -> None:
        i, j = self._pairs
        if i.size == 0:
            return
        x, y = self.outputs[0], self.outputs[1]
        d = np.hypot(x[i] - x[j], y[i] - y[j])
        near = np.flatnonzero(d < COLLISION_DISTANCE_M)  # in (i, j) order
        close = {(int(i[k]), int(j[k])): float(d[k]) for k in near}
        for pair, dist in close.items():
            if pair not in self.colliding:
                self.collided.add(pair)
                self.event("collision", wires=list(pair), distance_um=round(dist * 1e6, 3))
        self.colliding = set(close)

    # ---- what arrives from controllers ----

    def count_rejection(self, key: str) -> bool:
        """From another thread, without the run's lock: True when a refused payload on key is only
        counted (the key's budget of whole records is spent this second), False when it is to be
        rejected in full by the run's thread."""
        with self._counts:
            if self._recorded_per_key.get(key, 0) + self._pending.get(key, 0) < REJECTIONS_RECORDED_PER_KEY_PER_S:
                self._pending[key] = self._pending.get(key, 0) + 1
                return False
            self.rejected += 1
            self._uncounted_events += 1
            self._count_unrecorded(key)
            return True

    def _count_unrecorded(self, key: str) -> None:
        counted = key if key in self._unrecorded or len(self._unrecorded) < COUNTED_KEYS else "*"
        self._unrecorded[counted] = self._unrecorded.get(counted, 0) + 1

    def reject(self, reason: str, key: str, controller: str, step: int | None, raw: bytes) -> None:
        """Record a refused command or diagnostics message and announce it, at a bounded rate."""
        with self._counts:
            self.rejected += 1
            if key in self._pending:
                self._pending[key] = max(0, self._pending[key] - 1)
            recorded = self._recorded_per_key.get(key, 0)
            whole = recorded < REJECTIONS_RECORDED_PER_KEY_PER_S and (recorded or len(self._recorded_per_key) < COUNTED_KEYS)
            if whole:
                self._recorded_per_key[key] = recorded + 1
            else:
                self._count_unrecorded(key)
        if whole:
            self.write(self.keys.rejected, encode_json(Rejected(reason, key, controller, step, Received.of(raw))))
        if self._window_events < REJECTION_EVENTS_PER_S:
            self._window_events += 1
            self.event("rejection", reason=reason, controller=controller, command_step=step)
        else:
            self._suppressed += 1

    def diagnostics(self, controller: str, payload: bytes, solve_time_s: float, active: bool,
                    t_ns: int | None = None) -> None:  # fmt: skip
        """A controller's decoded diagnostics: recorded as received; the active one's solve time kept."""
        self.write(self.keys.diagnostics(controller), payload, t_ns)
        if active:
            self.solve_times.add(solve_time_s)

    def housekeeping(self, now: float | None = None) -> bool:
        """Once a second: the count of rejections not announced one by one. True when a second
        is over, so that an adapter reports its own counts at the same pace."""
        now = time.monotonic() if now is None else now
        if now - self._window_start < 1.0:
            return False
        self.report_suppressed()
        self._window_start, self._window_events = now, 0
        return True

    def report_suppressed(self) -> None:
        """The rejections not announced one by one, and per key those not recorded whole."""
        with self._counts:
            suppressed, self._uncounted_events = self._suppressed + self._uncounted_events, 0
            unrecorded, self._unrecorded = self._unrecorded, {}
            self._suppressed = 0
            self._recorded_per_key, self._pending = {}, {}
        if suppressed or unrecorded:
            self.event("rejections_suppressed", count=suppressed, per_s=REJECTION_EVENTS_PER_S,
                       unrecorded=unrecorded, recorded_per_key_per_s=REJECTIONS_RECORDED_PER_KEY_PER_S)

    # ---- the end ----

    def finish(self, controller: str, wall_s: float, stopped: bool = False) -> RunSummary:
        """The finish event and the summary, published and recorded."""
        self.report_suppressed()
        errors = position_errors_um(self.outputs[0], self.outputs[1], self.targets)
        summary = RunSummary.build(self.scenario.name, controller, self.step, self.success, errors,
                                   self.plant.time, wall_s, self.solve_times)  # fmt: skip
        summary.error = self.error
        detail = {"success": self.success, "steps": self.step, "stopped": stopped}
        if self.error is not None:
            detail["error"] = self.error
        self.event("finish", **detail)
        self.send(self.keys.summary, encode_json(summary))
        return summary


_STEP = re.compile(rb'"step"\s*:\s*(-?\d{1,16})\s*[,}]')


def peek_step(payload: bytes) -> int | None:
    """The step a command names, read without decoding it (None when it is not plainly there);
    only ever used to refuse, never to accept: an accepted command is decoded in full."""
    m = _STEP.search(payload, 0, 4096)
    return int(m.group(1)) if m else None


def bounded_name(name: str) -> str:
    """A key's last chunk as recorded: a key may be long."""
    return name if len(name) <= 64 else name[:64] + "..."


def reject_key(keys: Keys, kind: str, name: str) -> str:
    """The key a refused item came on, its name bounded."""
    name = bounded_name(name)
    return f"{keys.command}/{name}" if kind == "command" else keys.diagnostics(name)


__all__ = ["Run", "SAFE", "COLLISION_DISTANCE_M", "REJECTION_EVENTS_PER_S", "MessageRejected", "reject_key"]
