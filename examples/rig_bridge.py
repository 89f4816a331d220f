"""A lab rig on the twin's bus with plain Zenoh calls: the device side of docs/device.md.

Every dt: set the amplifier to the active controller's newest command (zero volts when there is
none, or it is older than the timeout), read the tracker, publish the measured State, and put the
command just applied on ``nanowire/<device>/command``. Around that: the liveliness token that says
the device is there, and the ``scenario`` and ``control`` queryables that controllers ask.

The tracker and the amplifier below are stand-ins: replace ``read_tracker`` and ``set_amplifier``
with the lab's camera and voltage driver. Only ``zenoh`` and the standard library are used, so the
file can be copied to the rig's machine as it is.

    python examples/rig_bridge.py SCENARIO.toml --controller mpc --listen tcp/127.0.0.1:7447
    twin controller --controller mpc --twin-id lab0 --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import json
import threading
import time
import tomllib

import zenoh

JSON = zenoh.Encoding.APPLICATION_JSON


# ---- the lab's hardware (stand-ins) ----


class StandIn:
    """A toy chip: each wire drifts along x by 0.1 um a step per 100 V of mean voltage."""

    def __init__(self, wires: list[dict]) -> None:
        self.x = [w["x_um"] * 1e-6 for w in wires]
        self.y = [w["y_um"] * 1e-6 for w in wires]
        self.theta = [0.0 for _ in wires]
        self.u = []

    def set_amplifier(self, u_V: list[float], ac_scale: float) -> None:
        self.u = u_V
        mean = sum(u_V) / len(u_V)
        self.x = [x + 1e-9 * mean for x in self.x]

    def read_tracker(self) -> tuple[list[float], list[float], list[float], list[bool], float]:
        """Poses (m, rad), which wires were found, and the frame's time (s, the rig's clock)."""
        return list(self.x), list(self.y), list(self.theta), [True] * len(self.x), time.monotonic()


# ---- the device protocol ----


class Bridge:
    def __init__(self, session: zenoh.Session, device: str, scenario: dict, controller: str, steps: int) -> None:
        self.session, self.p = session, f"nanowire/{device}"
        self.scenario = {**scenario, "run": {**scenario.get("run", {}), "mode": "realtime"}}
        self.device, self.controller, self.steps = device, controller, steps
        run = self.scenario["run"]
        self.dt, self.timeout = run.get("dt_s", 0.1), run.get("command_timeout_s", 0.5)
        self.n_electrodes = scenario["device"]["rows"] * scenario["device"]["cols"]
        self.chip = StandIn(scenario["wires"])
        self.step, self.phase, self.active = 0, "starting", None
        self.newest = None  # (command, arrival time) from the active controller
        self.lock = threading.Lock()

    def status(self) -> dict:  # what `control` answers: controllers learn from it that they are active
        return {"twin": self.device, "scenario": self.scenario["name"], "mode": "realtime", "phase": self.phase,
                "step": self.step, "running": self.phase == "running", "finished": self.phase == "finished",
                "active": self.active, "alive": [self.controller] if self.active else [], "failover": False,
                "rejected": 0, "dropped": 0}  # fmt: skip

    def event(self, kind: str, **detail) -> None:
        self.session.put(f"{self.p}/events", json.dumps({"kind": kind, "step": self.step, "t_s": self.step * self.dt,
                                                          "detail": detail}), encoding=JSON)  # fmt: skip

    def on_command(self, sample) -> None:
        try:
            cmd = json.loads(sample.payload.to_bytes())
            ok = (cmd["controller"] == self.controller and cmd["step"] in (self.step, self.step - 1)
                  and len(cmd["u_V"]) == self.n_electrodes)  # fmt: skip
        except (ValueError, KeyError, TypeError):
            ok = False  # a real rig checks voltages against its amplifier's bound here too
        if ok:
            with self.lock:
                self.newest = (cmd, time.monotonic())

    def publish_state(self) -> None:
        x, y, theta, detected, _frame_time = self.chip.read_tracker()
        state = {"step": self.step, "t_s": self.step * self.dt, "x_m": x, "y_m": y, "theta_rad": theta,
                 "field_V_per_m": [[0.0, 0.0] for _ in x], "detected": detected}  # the rig measures no field
        self.session.put(f"{self.p}/state", json.dumps(state), encoding=JSON)

    def tick(self) -> None:
        with self.lock:
            newest = self.newest
        fresh = newest is not None and time.monotonic() - newest[1] <= self.timeout
        cmd = newest[0] if fresh else {"controller": "safe", "u_V": [0.0] * self.n_electrodes, "ac_scale": 1.0}
        self.chip.set_amplifier(cmd["u_V"], cmd.get("ac_scale", 1.0))
        applied = {"controller": cmd["controller"], "step": self.step, "u_V": cmd["u_V"],
                   "ac_scale": cmd.get("ac_scale", 1.0)}  # fmt: skip
        self.step += 1
        self.publish_state()
        self.session.put(f"{self.p}/command", json.dumps(applied), encoding=JSON)

    def run(self) -> None:
        s, p = self.session, self.p
        s.declare_queryable(f"{p}/scenario", lambda q: q.reply(f"{p}/scenario", json.dumps(self.scenario), encoding=JSON))
        s.declare_queryable(f"{p}/control", lambda q: q.reply(f"{p}/control", json.dumps(self.status()), encoding=JSON))
        s.declare_subscriber(f"{p}/command/{self.controller}", self.on_command)
        alive = threading.Event()
        s.liveliness().declare_subscriber(f"{p}/alive/controller/{self.controller}", lambda _: alive.set(), history=True)
        token = s.liveliness().declare_token(f"{p}/alive/twin")
        print(f"bridge: device {self.device}, waiting for controller {self.controller}", flush=True)
        alive.wait()
        self.phase, self.active = "running", self.controller
        self.event("switch", active=self.controller, previous=None, reason="start")
        self.publish_state()
        next_tick = time.monotonic() + self.dt
        while self.step < self.steps:
            time.sleep(max(0.0, next_tick - time.monotonic()))
            next_tick += self.dt
            self.tick()
        self.phase = "finished"
        self.event("finish", success=False, steps=self.step, stopped=False)
        time.sleep(1.0)  # controllers confirm the finish with a status query
        token.undeclare()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", help="the nominal scenario (TOML) the controllers are told")
    ap.add_argument("--device-id", default="lab0")
    ap.add_argument("--controller", required=True, help="the controller whose commands the rig applies")
    ap.add_argument("--listen", default="tcp/127.0.0.1:7447")
    ap.add_argument("--steps", type=int, default=100)
    args = ap.parse_args()
    with open(args.scenario, "rb") as f:
        scenario = tomllib.load(f)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([args.listen]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as session:
        Bridge(session, args.device_id, scenario, args.controller, args.steps).run()


if __name__ == "__main__":
    main()
