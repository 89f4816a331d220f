"""The twin service: steps the plant FMU, publishes State, applies the active controller's Commands.

Lockstep (default): publish State k, wait for the active controller's Command k, step, publish
State k+1. Realtime: step on the wall clock at dt with the latest valid command; a command older
than the timeout gives way to safe voltages (all zero).

One thread owns the plant and the run; Zenoh callbacks only put items into its inbox, except the
``control`` queryable, which answers status and switches under a lock.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from twin.bus import Keys
from twin.messages import CommandRejected, parse_command, state_dict
from twin.plant import open_plant
from twin.summary import RunSummary, all_within, position_errors_um

log = logging.getLogger("twin.service")

SAFE = "safe"  # controller name recorded for the twin's own safe-voltage commands
COLLISION_DISTANCE_M = 10e-6
LOCKSTEP_TIMEOUT_S = 10.0  # default lockstep watchdog


class TwinStartError(RuntimeError):
    """The run could not start (no controller came alive in time, ...)."""


@dataclass
class _Arbiter:
    """Who is alive and who is active; shared between the run thread and Zenoh callbacks."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    alive: set[str] = field(default_factory=set)
    active: str | None = None
    lost: set[str] = field(default_factory=set)  # controllers that died during this run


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
        on_state=None,
    ) -> None:
        self.scenario = scenario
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
        self.on_state = on_state
        self.mode = scenario.run.mode
        self.arb = _Arbiter()
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.step = 0
        self.running = False
        self.finished = False
        self._stop = threading.Event()
        self._solve_times: list[float] = []
        self._pubs: dict[str, object] = {}
        self._colliding: set[tuple[int, int]] = set()
        self._last_state: bytes | None = None
        self._t_s = 0.0

    # ---- bus plumbing ----

    def _put(self, key: str, message: dict, record: bool = True) -> None:
        payload = json.dumps(message, allow_nan=False).encode()
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(key)
        pub.put(payload)
        if record and self.recorder is not None:
            self.recorder.write_raw(key, payload)
        if key == self.keys.state:
            self._last_state = payload

    def _record(self, topic: str, message: dict, t_ns: int | None = None) -> None:
        if self.recorder is not None:
            self.recorder.write(topic, message, t_ns)

    def event(self, kind: str, **detail) -> None:
        self._put(self.keys.events, {"kind": kind, "step": self.step, "t_s": self._t_s, "detail": detail})
        log.info("event %s %s", kind, detail)

    def stop(self) -> None:
        """Ask the run to end (signal handlers call this); the recording is finished cleanly."""
        self._stop.set()
        self.inbox.put(("stop", None, 0.0))

    def _on_command(self, sample) -> None:
        self.inbox.put(("command", bytes(sample.payload), time.monotonic()))

    def _on_diagnostics(self, sample) -> None:
        # Only queue it: the run thread records it between steps, so this Zenoh thread does not
        # compete for the interpreter while a command is being applied.
        self.inbox.put(("diagnostics", (str(sample.key_expr), bytes(sample.payload)), time.time_ns()))

    def _handle_diagnostics(self, key: str, raw: bytes, t_ns: int) -> None:
        try:
            d = json.loads(raw)
        except (ValueError, UnicodeDecodeError):
            d = None
        if not isinstance(d, dict):
            self._record(key, {"malformed": raw.decode("utf-8", "replace")}, t_ns)
            return
        if self.recorder is not None:
            try:
                self.recorder.write_raw(key, json.dumps(d, allow_nan=False).encode(), t_ns)
            except ValueError:
                self._record(key, {"malformed": raw.decode("utf-8", "replace")}, t_ns)
        if d.get("controller") == self.arb.active and isinstance(d.get("solve_time_s"), (int, float)):
            self._solve_times.append(float(d["solve_time_s"]))

    def _on_liveliness(self, sample) -> None:
        import zenoh

        name = self.keys.controller_from_alive_key(sample.key_expr)
        with self.arb.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.arb.alive.add(name)
                self.arb.lost.discard(name)
            else:
                self.arb.alive.discard(name)
        self.inbox.put(("alive" if sample.kind == zenoh.SampleKind.PUT else "lost", name, time.monotonic()))

    def _on_scenario_query(self, query) -> None:
        query.reply(self.keys.scenario, json.dumps(self.scenario.to_dict()))

    def status(self) -> dict:
        with self.arb.lock:
            return {
                "twin": self.keys.twin,
                "scenario": self.scenario.name,
                "mode": self.mode,
                "step": self.step,
                "running": self.running,
                "finished": self.finished,
                "active": self.arb.active,
                "alive": sorted(self.arb.alive),
                "failover": self.failover,
            }

    def _on_control_query(self, query) -> None:
        raw = bytes(query.payload) if query.payload is not None else b""
        if not raw.strip():
            reply = self.status()
        else:
            reply = self._select_request(raw)
        query.reply(self.keys.control, json.dumps(reply))

    def _select_request(self, raw: bytes) -> dict:
        try:
            req = json.loads(raw)
        except (ValueError, UnicodeDecodeError):
            return {"ok": False, "error": 'payload must be JSON: {"select": NAME} or empty for status'}
        if not isinstance(req, dict) or set(req) != {"select"} or not isinstance(req["select"], str):
            return {"ok": False, "error": 'expected {"select": NAME}'}
        name = req["select"]
        with self.arb.lock:
            if name not in self.arb.alive:
                alive = ", ".join(sorted(self.arb.alive)) or "none"
                return {"ok": False, "error": f"controller {name!r} is not alive (alive: {alive})"}
            previous, self.arb.active = self.arb.active, name
            step = self.step
        self.inbox.put(("switched", (previous, name), time.monotonic()))
        return {"ok": True, "active": name, "previous": previous, "step": step}

    # ---- the run ----

    def run(self) -> RunSummary:
        keys, s = self.keys, self.session
        t0 = time.perf_counter()
        with open_plant(self.scenario, self.fmu_path) as plant:
            token = s.liveliness().declare_token(keys.alive_twin)
            subs = [
                s.declare_subscriber(keys.command, self._on_command),
                s.declare_subscriber(keys.all_diagnostics, self._on_diagnostics),
                s.liveliness().declare_subscriber(keys.alive_controllers, self._on_liveliness, history=True),
            ]
            queryables = [
                s.declare_queryable(keys.scenario, self._on_scenario_query),
                s.declare_queryable(keys.control, self._on_control_query),
            ]
            try:
                self.running = True
                summary = self._loop(plant, t0)
            finally:
                self.running = False
                self.finished = True
                for q in queryables:
                    q.undeclare()
                for sub in subs:
                    sub.undeclare()
                token.undeclare()
        return summary

    def _pick_initial(self, timed_out: bool) -> str | None:
        """The first preferred controller; another preferred one only with failover after the wait."""
        with self.arb.lock:
            if self.preferred[0] in self.arb.alive:
                return self.preferred[0]
            if timed_out and self.failover:
                return next((n for n in self.preferred if n in self.arb.alive), None)
        return None

    def _wait_for_start(self) -> None:
        deadline = time.monotonic() + self.start_timeout_s
        while not self._stop.is_set():
            name = self._pick_initial(time.monotonic() > deadline)
            if name:
                with self.arb.lock:
                    self.arb.active = name
                self.event("switch", active=name, previous=None, reason="start")
                return
            try:
                self.inbox.get(timeout=max(0.0, min(0.2, deadline - time.monotonic())))
            except queue.Empty:
                pass
            if time.monotonic() > deadline and self._pick_initial(True) is None:
                raise TwinStartError(
                    f"no controller of {', '.join(self.preferred)} came alive within {self.start_timeout_s:g} s; "
                    f"start one with 'twin controller --controller NAME'"
                )

    def _publish_state(self, plant, outputs) -> None:
        self._t_s = plant.time
        self._put(self.keys.state, state_dict(self.step, plant.time, outputs))
        if self.on_state:
            self.on_state(self.step, outputs)

    def _check_collisions(self, outputs) -> None:
        n = outputs.shape[1]
        for i in range(n):
            for j in range(i + 1, n):
                d = float(np.hypot(outputs[0, i] - outputs[0, j], outputs[1, i] - outputs[1, j]))
                pair = (i, j)
                if d < COLLISION_DISTANCE_M and pair not in self._colliding:
                    self._colliding.add(pair)
                    self.event("collision", wires=[i, j], distance_um=round(d * 1e6, 3))
                elif d >= COLLISION_DISTANCE_M:
                    self._colliding.discard(pair)

    def _reject(self, reason: str, raw: bytes, parsed=None) -> None:
        received: object
        try:
            received = json.loads(raw)
        except (ValueError, UnicodeDecodeError):
            received = raw.decode("utf-8", "replace")
        controller = parsed.controller if parsed else (received.get("controller") if isinstance(received, dict) else None)
        step = parsed.step if parsed else (received.get("step") if isinstance(received, dict) else None)
        rec = {
            "reason": reason,
            "received": _json_safe(received),
            "controller": controller if isinstance(controller, str) else None,
            "step": step if isinstance(step, int) and not isinstance(step, bool) else None,
        }
        self._record(self.keys.rejected, rec)
        self.event("rejection", reason=reason, controller=rec["controller"], command_step=rec["step"])

    def _apply(self, plant, u: np.ndarray, ac_scale: float, controller: str):
        cmd = {"controller": controller, "step": self.step, "u_V": u.tolist(), "ac_scale": ac_scale}
        self._record(self.keys.command, cmd)
        outputs = plant.step(u, self.scenario.run.dt_s, ac_scale)
        self.step += 1
        self._publish_state(plant, outputs)
        self._check_collisions(outputs)
        return outputs

    def _on_lockstep_timeout(self, plant):
        """No command within the timeout: one step of safe voltages at once. A controller that is
        still alive stays active (it may only be slow) unless failover can hand over to another."""
        name = self.arb.active
        self.event("timeout", controller=name, timeout_s=self.timeout_s)
        with self.arb.lock:
            alive = name in self.arb.alive
            others = bool(self.arb.alive - {name})
        if not alive or (self.failover and others):
            return self._lose_active(plant, f"no command within {self.timeout_s:g} s")
        outputs = self._apply(plant, np.zeros(self.scenario.n_electrodes), 1.0, SAFE)
        self.event("safe", controller=name, voltages="zero")
        return outputs

    def _lose_active(self, plant, why: str):
        """Safe voltages at once; then fail over or wait for a selection."""
        with self.arb.lock:
            lost = self.arb.active
            self.arb.active = None
            if lost:
                self.arb.lost.add(lost)
        self.event("controller_lost", controller=lost, reason=why)
        if self.mode == "realtime":  # the clock takes the next step, with safe voltages
            outputs = plant.outputs
        else:
            outputs = self._apply(plant, np.zeros(self.scenario.n_electrodes), 1.0, SAFE)
        self.event("safe", controller=lost, voltages="zero")
        if self.failover:
            with self.arb.lock:
                candidates = [n for n in self.preferred if n in self.arb.alive and n != lost]
                candidates += sorted(self.arb.alive - set(candidates) - {lost})
                new = candidates[0] if candidates else None
                self.arb.active = new
            if new:
                self.event("failover", active=new, previous=lost)
                self._republish()  # the standby learns it is active only now
                return outputs
        self.event("waiting", reason="no active controller; select one with 'twin switch NAME'")
        return outputs

    def _loop(self, plant, t0: float) -> RunSummary:
        sc = self.scenario
        targets, tol = sc.targets_m(), sc.run.tolerance_um
        m, bound = sc.n_electrodes, sc.device.u_bound_V
        self._wait_for_start()
        outputs = plant.outputs
        self._publish_state(plant, outputs)
        success = False
        realtime = self.mode == "realtime"
        latest = None  # realtime: (u, ac, t_received, controller)
        next_tick = time.monotonic() + sc.run.dt_s
        waited_since = time.monotonic()
        safe_announced = False
        while not self._stop.is_set():
            errors = position_errors_um(outputs[0], outputs[1], targets)
            if all_within(errors, tol):
                success = True
                break
            if self.step >= sc.run.max_steps:
                break
            if realtime:
                timeout = max(0.0, next_tick - time.monotonic())
            else:
                timeout = max(0.0, waited_since + self.timeout_s - time.monotonic())
            try:
                kind, item, t_recv = self.inbox.get(timeout=timeout)
            except queue.Empty:
                kind, item, t_recv = "tick", None, time.monotonic()
            if kind == "stop":
                break
            if kind == "diagnostics":
                self._handle_diagnostics(item[0], item[1], t_recv)
                continue
            if kind == "tick":
                if realtime:
                    fresh = latest is not None and time.monotonic() - latest[2] <= self.timeout_s
                    if fresh:
                        outputs = self._apply(plant, latest[0], latest[1], latest[3])
                        safe_announced = False
                    else:
                        if not safe_announced:
                            self.event("timeout", controller=self.arb.active, timeout_s=self.timeout_s)
                            self.event("safe", voltages="zero")
                            safe_announced = True
                        outputs = self._apply(plant, np.zeros(m), 1.0, SAFE)
                    next_tick += sc.run.dt_s
                elif self.arb.active is not None:
                    outputs = self._on_lockstep_timeout(plant)
                    waited_since = time.monotonic()
                else:
                    waited_since = time.monotonic()
                continue
            if kind == "lost":
                if item == self.arb.active:
                    outputs = self._lose_active(plant, "liveliness lost")
                    waited_since = time.monotonic()
                    latest = None
                continue
            if kind == "alive":
                if self.arb.active is None and self.failover:
                    with self.arb.lock:
                        self.arb.active = item
                    self.event("failover", active=item, previous=None)
                    self._republish()
                    waited_since = time.monotonic()
                continue
            if kind == "switched":
                previous, new = item
                self.event("switch", active=new, previous=previous, reason="request")
                self._republish()
                waited_since = time.monotonic()
                latest = None
                continue
            # a command
            try:
                cmd = parse_command(item, m, bound)
            except CommandRejected as exc:
                self._reject(str(exc), item)
                continue
            active = self.arb.active
            if cmd.controller != active:
                self._reject(f"controller {cmd.controller!r} is not active (active: {active})", item, cmd)
                continue
            if realtime:
                if cmd.step > self.step:
                    self._reject(f"step {cmd.step} is in the future (current step {self.step})", item, cmd)
                    continue
                latest = (cmd.u_V, cmd.ac_scale, t_recv, cmd.controller)
                continue
            if cmd.step != self.step:
                self._reject(f"step {cmd.step} is not the current step {self.step}", item, cmd)
                continue
            outputs = self._apply(plant, cmd.u_V, cmd.ac_scale, cmd.controller)
            waited_since = time.monotonic()
            if self.recorder is not None:
                self.recorder.maybe_flush()
        stopped = self._stop.is_set()
        errors = position_errors_um(outputs[0], outputs[1], targets)
        summary = RunSummary.build(
            sc.name, self.arb.active or SAFE, self.step, success, errors, plant.time,
            time.perf_counter() - t0, self._solve_times,
        )  # fmt: skip
        self.event("finish", success=success, steps=self.step, stopped=stopped)
        self._put(self.keys.summary, summary.to_dict())
        return summary

    def _republish(self) -> None:
        """Send the current State again (not recorded twice) for a newly active controller."""
        if self._last_state is not None:
            self._pubs[self.keys.state].put(self._last_state)


def _json_safe(value):
    """Make a received payload recordable: NaN and infinities become strings, nothing is lost."""
    if isinstance(value, float) and not np.isfinite(value):
        return repr(value)
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    return value
