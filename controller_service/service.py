"""Run any registered controller on the bus.

The service takes the scenario from the twin's ``scenario`` queryable, resets its controller,
declares its liveliness token and, while it is the active controller, answers each State with a
Command and publishes its diagnostics. It learns who is active from the twin's events (and, on
joining, from the ``control`` queryable), so standby controllers stay quiet.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time

import numpy as np

from controller_service import registry
from controller_service.base import Observation
from twin.bus import Keys
from twin.messages import encode_command

log = logging.getLogger("controller_service")


class ServiceError(RuntimeError):
    pass


def query_json(session, key: str, payload: str | None = None, timeout_s: float = 5.0):
    """The first JSON reply of a query on key, or None when nobody answered."""
    kwargs = {"timeout": timeout_s}
    if payload is not None:
        kwargs["payload"] = payload
    for reply in session.get(key, **kwargs):
        if reply.ok is not None:
            return json.loads(bytes(reply.ok.payload))
    return None


def wait_for_twin(session, keys: Keys, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for reply in session.liveliness().get(keys.alive_twin, timeout=1.0):
            if reply.ok is not None:
                return
        time.sleep(0.1)
    raise ServiceError(
        f"no twin '{keys.twin}' answered within {timeout_s:g} s; start one with 'twin serve' "
        f"and check --connect / --twin-id"
    )


class ControllerService:
    def __init__(self, name: str, session, keys: Keys, twin_timeout_s: float = 30.0) -> None:
        self.name = name
        self.session = session
        self.keys = keys
        self.twin_timeout_s = twin_timeout_s
        self.controller = registry.create(name)
        self.active = False
        self._states: queue.SimpleQueue = queue.SimpleQueue()
        self._done = threading.Event()
        self._last_state: bytes | None = None
        self._answered_step = -1
        self.commands_sent = 0

    def stop(self) -> None:
        self._done.set()
        self._states.put(None)

    def _on_state(self, sample) -> None:
        self._last_state = bytes(sample.payload)
        self._states.put(self._last_state)

    def _on_event(self, sample) -> None:
        try:
            ev = json.loads(bytes(sample.payload))
        except ValueError:
            return
        kind, detail = ev.get("kind"), ev.get("detail") or {}
        if kind in ("switch", "failover"):
            was, self.active = self.active, detail.get("active") == self.name
            if self.active and not was and self._last_state is not None:
                # States and events arrive on different subscribers, in either order: answer the
                # newest state once we know we are active (a state already answered is skipped).
                self._states.put(self._last_state)
        elif kind == "controller_lost" and detail.get("controller") == self.name:
            self.active = False
        elif kind == "finish":
            self.stop()

    def _on_twin_liveliness(self, sample) -> None:
        import zenoh

        if sample.kind == zenoh.SampleKind.DELETE:
            log.info("twin gone")
            self.stop()

    def run(self) -> int:
        keys, s = self.keys, self.session
        wait_for_twin(s, keys, self.twin_timeout_s)
        scenario_dict = query_json(s, keys.scenario)
        if scenario_dict is None:
            raise ServiceError(f"the twin did not answer the query on {keys.scenario}")
        from twin.scenario import Scenario

        scenario = Scenario.from_dict(scenario_dict, source=keys.scenario)
        self.controller.reset(scenario)
        pub_cmd = s.declare_publisher(keys.command)
        pub_diag = s.declare_publisher(keys.diagnostics(self.name))
        subs = [
            s.declare_subscriber(keys.state, self._on_state),
            s.declare_subscriber(keys.events, self._on_event),
            s.liveliness().declare_subscriber(keys.alive_twin, self._on_twin_liveliness),
        ]
        status = query_json(s, keys.control) or {}
        self.active = status.get("active") == self.name
        token = s.liveliness().declare_token(keys.alive_controller(self.name))
        log.info("controller %s ready for scenario %s", self.name, scenario.name)
        try:
            while not self._done.is_set():
                try:
                    payload = self._states.get(timeout=0.5)
                except queue.Empty:
                    continue
                if payload is None:
                    break
                # answer only the newest state: older ones are already past
                while True:
                    try:
                        newer = self._states.get_nowait()
                    except queue.Empty:
                        break
                    if newer is None:
                        self._done.set()
                        break
                    payload = newer
                if self._done.is_set() or not self.active:
                    continue
                self._answer(payload, pub_cmd, pub_diag)
        finally:
            token.undeclare()
            for sub in subs:
                sub.undeclare()
        return 0

    def _answer(self, payload: bytes, pub_cmd, pub_diag) -> None:
        st = json.loads(payload)
        if st["step"] <= self._answered_step:
            return  # the twin sent it again (after a switch): answered already
        self._answered_step = st["step"]
        obs = Observation(
            step=int(st["step"]),
            t_s=float(st["t_s"]),
            x_m=np.asarray(st["x_m"], dtype=float),
            y_m=np.asarray(st["y_m"], dtype=float),
            theta_rad=np.asarray(st["theta_rad"], dtype=float),
        )
        cmd = self.controller.step(obs)
        pub_cmd.put(encode_command(self.name, obs.step, cmd.u_V, cmd.ac_scale))
        self.commands_sent += 1
        d = cmd.diagnostics
        cost = d.cost if d.cost is None or np.isfinite(d.cost) else None
        pub_diag.put(
            json.dumps(
                {
                    "controller": self.name,
                    "step": obs.step,
                    "solve_time_s": float(d.solve_time_s),
                    "cost": None if cost is None else float(cost),
                    "status": str(d.status),
                }
            )
        )
