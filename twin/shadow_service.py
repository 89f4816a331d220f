"""`twin shadow --follow DEVICE`: a shadow (``twin.shadow``) on the bus.

It takes the device's scenario from its ``scenario`` queryable (the nominal one a device tells),
subscribes to the device's States and to the commands it applied (``<device>/command``), and
publishes its predictions, residuals, estimates and drift events under its own id. Zenoh's
callbacks only queue what arrives; one thread decodes and handles it in order, so the queue's
depth is the shadow's backlog, measured with the wall time each State costs. A new run of the
device (its steps start again) starts the shadow afresh; with ``once`` it stops at the run's
``finish`` event. The recording holds the device's States, applied commands and events beside
everything the shadow published, and the Foxglove scene of the device's wires with the shadow's
predicted ones beside them as ghost rods.
"""

from __future__ import annotations

import logging
import queue
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import msgspec

from nanowire_core.bus import JSON, Keys
from nanowire_core.messages import (
    DEFAULT_LIMITS,
    MessageRejected,
    decode_command,
    decode_event,
    decode_state,
)
from twin.recording import _json_default

log = logging.getLogger("twin.shadow")
_encode = msgspec.json.Encoder(enc_hook=_json_default).encode  # the scene's numbers may be numpy's

QUERY_TIMEOUT_S = 2.0
QUEUE_BOUND = 10_000  # samples; far beyond any backlog a shadow that keeps up has


class ShadowError(RuntimeError):
    """The shadow cannot follow the device; the message says why."""


@dataclass
class ShadowSummary:
    shadow: str
    device: str
    scenario: str
    states: int
    predicted: int
    skipped: int
    drift_alarms: int
    restarts: int
    cost_ms: dict  # wall time of each State's handling
    cpu_ms: dict  # its CPU time
    backlog_max: int
    dropped: int
    recording: str | None = None

    def to_json(self) -> str:
        import json

        return json.dumps(self.__dict__)

    def table(self) -> str:
        c = self.cost_ms
        cost = "-" if c["median"] is None else f"median {c['median']:.2f} ms, p95 {c['p95']:.2f} ms, max {c['max']:.2f} ms"
        if self.cpu_ms["median"] is not None:
            cost += f" (CPU median {self.cpu_ms['median']:.2f} ms)"
        lines = [f"shadow {self.shadow} of {self.device} ({self.scenario}): {self.states} States, "
                 f"{self.predicted} steps predicted, {self.skipped} skipped, {self.drift_alarms} drift alarms",
                 f"cost per State: {cost}; largest backlog {self.backlog_max}"]  # fmt: skip
        if self.recording:
            lines.append(f"recording: {self.recording}")
        return "\n".join(lines)


def fetch_scenario(session, keys: Keys, timeout_s: float, stop: threading.Event):
    """The device's scenario from its queryable, asked until it answers or timeout_s passes."""
    from controller_service.service import query_json
    from nanowire_core.scenario import Scenario

    deadline = time.monotonic() + timeout_s
    while not stop.is_set():
        d = query_json(session, keys.scenario, timeout_s=QUERY_TIMEOUT_S, limit=DEFAULT_LIMITS.scenario_bytes)
        if d is not None:
            try:
                return Scenario.from_dict(d, source=keys.scenario)
            except Exception as exc:  # a scenario from the bus is input like any other
                raise ShadowError(f"the device's scenario is not usable: {exc}") from None
        if time.monotonic() > deadline:
            raise ShadowError(f"no device '{keys.twin}' answered on {keys.scenario} within {timeout_s:g} s; "
                              "check --follow, --connect and --secure")  # fmt: skip
        stop.wait(0.2)
    return None


class ShadowService:
    """Follows one device on a session until stopped (or, with once, until its run finishes)."""

    def __init__(self, session, device: str, shadow_id: str, horizon: int = 10, record: Path | None = None,
                 fmu_path: str | None = None, once: bool = False, device_timeout_s: float = 30.0,
                 estimator: str | None = "rls", model=None, live=None) -> None:  # fmt: skip
        """model: the scenario to predict with (a calibrated one, from twin calibrate) instead of
        the one the device tells; it must describe the same device and wires. live: a
        ``twin.live.FoxgloveLive`` that shows what the recording holds, as it happens."""
        self.session = session
        self.device = Keys(device)
        self.shadow_id = shadow_id
        self.horizon = horizon
        self.record_path = record
        self.fmu_path = fmu_path
        self.once = once
        self.device_timeout_s = device_timeout_s
        self.estimator = estimator
        self.model = model
        self.live = live
        self._inbox: queue.Queue = queue.Queue(maxsize=QUEUE_BOUND)
        self._stop = threading.Event()
        self.backlog_max = 0
        self.dropped = 0
        self.states = 0

    def stop(self) -> None:
        self._stop.set()

    def _on(self, kind: str):
        def callback(sample) -> None:
            try:
                self._inbox.put_nowait((kind, sample.payload.to_bytes(), time.time_ns()))
            except queue.Full:
                self.dropped += 1

        return callback

    def run(self) -> ShadowSummary:
        from twin.shadow import Shadow

        scenario = fetch_scenario(self.session, self.device, self.device_timeout_s, self._stop)
        if scenario is None:
            raise ShadowError("stopped before the device answered")
        if self.model is not None:
            if (self.model.structure, self.model.n_wires) != (scenario.structure, scenario.n_wires):
                raise ShadowError(f"the model {self.model.name!r} is not the device's: {self.model.n_wires} wires "
                                  f"on {self.model.structure}, the device {scenario.n_wires} on {scenario.structure}")  # fmt: skip
            scenario = self.model
        shadow = Shadow(scenario, self.shadow_id, self.device.twin, self.horizon, self.fmu_path, self.estimator)
        recorder = self._recorder(scenario, shadow)
        sinks = [x for x in (recorder, self.live) if x is not None]
        from twin.scene import SceneChannels

        self._scene = SceneChannels(scenario, self.device, shadow=shadow.keys, ghost_horizon=self.horizon)
        subs = [self.session.declare_subscriber(self.device.state, self._on("state")),
                self.session.declare_subscriber(self.device.command, self._on("command")),
                self.session.declare_subscriber(self.device.events, self._on("event"))]  # fmt: skip
        publishers: dict[str, object] = {}
        # said once subscribed: a State from now on is followed
        print(f"shadow {self.shadow_id} follows {self.device.twin} ({scenario.name}, {scenario.n_wires} wires)",
              file=sys.stderr, flush=True)  # fmt: skip
        try:
            while not self._stop.is_set():
                try:
                    kind, payload, t_ns = self._inbox.get(timeout=0.2)
                except queue.Empty:
                    continue
                self.backlog_max = max(self.backlog_max, self._inbox.qsize() + 1)
                if self._handle(shadow, kind, payload, t_ns, sinks, publishers):
                    break
        finally:
            for s in subs:
                s.undeclare()
            for p in publishers.values():
                p.undeclare()
            shadow.close()
            if recorder is not None:
                recorder.add_metadata("shadow", {"cost_ms": str(shadow.stats.cost_ms()),
                                                 "cpu_ms": str(shadow.stats.cost_ms(cpu=True)),
                                                 "backlog_max": str(self.backlog_max)})  # fmt: skip
                recorder.close()
        st = shadow.stats
        return ShadowSummary(self.shadow_id, self.device.twin, scenario.name, self.states, st.predicted, st.skipped,
                             st.alarms, st.restarts, st.cost_ms(), st.cost_ms(cpu=True), self.backlog_max, self.dropped,
                             str(self.record_path) if recorder is not None else None)  # fmt: skip

    def _recorder(self, scenario, shadow):
        if self.record_path is None:
            return None
        from twin.recording import Recorder
        meta = {"kind": "shadow", "shadow": self.shadow_id, "device": self.device.twin, "horizon": self.horizon,
                "window": shadow.drift.wires[0].window if shadow.drift.wires else 0}  # fmt: skip
        return Recorder(self.record_path, scenario, metadata=meta, fmu_path=shadow.plant.runner.fmu_path)

    def _handle(self, shadow, kind: str, payload: bytes, t_ns: int, sinks: list, publishers) -> bool:
        """One sample from the device; True when the shadow is done (once, the run finished)."""
        key = {"state": self.device.state, "command": self.device.command, "event": self.device.events}[kind]
        try:
            if kind == "state":
                out = shadow.state(decode_state(payload, shadow.n))
                self.states += 1
            elif kind == "command":
                c = decode_command(payload)
                out = shadow.command(c.step, c.u_V, c.ac_scale)
            else:
                e = decode_event(payload)
                self._record(sinks, key, payload, t_ns)
                return self.once and e.kind == "finish"
        except MessageRejected as exc:
            log.warning("ignored a %s from the device: %s", kind, exc)
            return False
        self._record(sinks, key, payload, t_ns)
        for out_key, out_payload in out:
            pub = publishers.get(out_key)
            if pub is None:
                pub = publishers[out_key] = self.session.declare_publisher(out_key, encoding=JSON)
            pub.put(out_payload)
            self._record(sinks, out_key, out_payload, time.time_ns())
            if out_key.endswith("/events"):
                log.warning("drift: %s", out_payload.decode())
        return False

    def _record(self, sinks: list, key: str, payload: bytes, t_ns: int) -> None:
        """The message, and the Foxglove channels drawn from it (the device's wires and the
        shadow's predicted ones as ghost rods), to the recording and the live view."""
        if not sinks:
            return
        message = msgspec.json.decode(payload)
        derived = [(topic, _encode(m)) for topic, m in self._scene.derive(key, message, t_ns)]
        for sink in sinks:
            sink.write_raw(key, payload, t_ns)
            for topic, data in derived:
                sink.write_raw(topic, data, t_ns)
