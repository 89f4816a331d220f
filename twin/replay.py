"""Replay a recording on the bus, and re-simulate it with its own FMU."""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nanowire_core.bus import JSON, REPLAY_ATTACHMENT, Keys
from twin.recording import read_recording

# Channels that exist only in recordings (and the Foxglove view): never published on the bus.
RECORDING_ONLY_SUFFIXES = ("/command/rejected", "/scene", "/log", "/errors", "/truth")
# A viewer subscribes channel by channel: the replay starts this long after the first, so that
# the first messages of the others are not sent before they are wanted.
SUBSCRIBE_GRACE_S = 0.5


def select_topics(all_topics: list[str], wanted: list[str] | None, recording_only: bool = False) -> list[str]:
    """Topics to replay: those matching wanted (full key or suffix), or all but the recording-only
    ones (all of them with recording_only)."""
    if not wanted:
        return [t for t in all_topics if recording_only or not t.endswith(RECORDING_ONLY_SUFFIXES)]
    chosen = [t for t in all_topics if any(t == w or t.endswith("/" + w.strip("/")) for w in wanted)]
    if not chosen:
        raise ValueError(f"no topic matches {', '.join(wanted)}; topics: {', '.join(sorted(all_topics))}")
    return chosen


def _timed(items: list[tuple[int, str, bytes]], send, rate: float, loop: bool, progress, stop) -> int:
    """Send (t_ns, topic, payload) items with their original spacing divided by rate."""
    if not items:
        return 0
    t_first = items[0][0]
    sent = 0
    while True:
        wall0 = time.monotonic()
        for t_ns, topic, payload in items:
            if stop is not None and stop():
                return sent
            delay = wall0 + (t_ns - t_first) / 1e9 / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            send(topic, payload, t_ns)
            sent += 1
            if progress:
                progress(sent)
        if not loop:
            return sent


def _items(rec, chosen: list[str], start_s: float) -> list[tuple[int, str, bytes]]:
    items = sorted(((t_ns, topic, msg) for topic in chosen for t_ns, msg in rec.messages[topic]), key=lambda x: x[0])
    if not items:
        return []
    t_from = items[0][0] + int(start_s * 1e9)
    return [(t, topic, json.dumps(msg).encode()) for t, topic, msg in items if t >= t_from]


def replay(path, session, rate: float = 1.0, loop: bool = False, topics: list[str] | None = None,
           start_s: float = 0.0, progress=None, stop=None) -> int:  # fmt: skip
    """Publish the recorded messages on the bus with their original timing divided by rate, each
    marked as replayed (REPLAY_ATTACHMENT); returns the count sent."""
    if not rate > 0:
        raise ValueError("--rate must be > 0")
    rec = read_recording(path)
    chosen = select_topics(list(rec.messages), topics)
    pubs = {topic: session.declare_publisher(topic, encoding=JSON) for topic in chosen}

    def send(topic: str, payload: bytes, t_ns: int) -> None:
        pubs[topic].put(payload, attachment=REPLAY_ATTACHMENT)

    return _timed(_items(rec, chosen, start_s), send, rate, loop, progress, stop)


def twin_keys(topics) -> Keys:
    """The key space a recording was made in, from its State topic."""
    for t in topics:
        parts = t.split("/")
        if len(parts) == 3 and parts[0] == "nanowire" and parts[2] == "state":
            return Keys(parts[1])
    raise ValueError("the recording has no State channel (nanowire/<twin>/state)")


def replay_to_foxglove(path, live, rate: float = 1.0, loop: bool = False, topics: list[str] | None = None,
                       start_s: float = 0.0, viewer_timeout_s: float = 300.0, progress=None, stop=None,
                       on_ready=None) -> int:  # fmt: skip
    """Send a recording to a Foxglove live view with its timing, once a viewer subscribes.

    A recording made before the scene channels existed gets them derived from its States,
    commands and events on the way, as a run would have recorded them.
    """
    from nanowire_core.scenario import Scenario
    from twin.outputs import RunOutputs

    if not rate > 0:
        raise ValueError("--rate must be > 0")
    rec = read_recording(path)
    keys = twin_keys(rec.messages)
    chosen = select_topics(list(rec.messages), topics, recording_only=True)
    items = _items(rec, chosen, start_s)
    send = live.write_raw
    if keys.scene not in rec.messages and not topics:
        if not rec.scenario:
            raise ValueError(f"{path}: the recording has no scenario metadata to draw its scene from")
        outputs = RunOutputs(Scenario.from_recorded(rec.scenario, source=f"{path} (scenario metadata)"), keys, [live])
        send = outputs.write_raw
        chosen += [keys.scene, keys.log, keys.errors]
    for topic in chosen:
        live.channel(topic)  # advertised before a viewer connects, so it can subscribe to all
    if on_ready is not None:
        on_ready()
    if not live.wait_for_viewer(viewer_timeout_s):
        raise TimeoutError(f"no Foxglove viewer subscribed within {viewer_timeout_s:g} s")
    time.sleep(SUBSCRIBE_GRACE_S)
    return _timed(items, send, rate, loop, progress, stop)


@dataclass
class Resimulation:
    steps: int
    max_position_deviation_m: float
    max_heading_deviation_rad: float
    max_field_deviation_V_per_m: float

    @property
    def identical(self) -> bool:
        return (self.max_position_deviation_m == 0.0 and self.max_heading_deviation_rad == 0.0
                and self.max_field_deviation_V_per_m == 0.0)  # fmt: skip

    def to_dict(self) -> dict:
        return {
            "steps": self.steps,
            "max_position_deviation_um": self.max_position_deviation_m * 1e6,
            "max_heading_deviation_rad": self.max_heading_deviation_rad,
            "max_field_deviation_V_per_m": self.max_field_deviation_V_per_m,
            "identical": self.identical,
        }


def resimulate(path) -> Resimulation:
    """Drive the recording's own FMU with its recorded commands; compare with its recorded states."""
    from twin.plant import PlantRunner, scenario_parameters
    from nanowire_core.scenario import Scenario

    rec = read_recording(path)
    if not rec.scenario:
        raise ValueError(f"{path}: the recording has no scenario metadata")
    fmus = [name for name in rec.attachments if name.endswith(".fmu")]
    if not fmus:
        raise ValueError(f"{path}: the recording has no FMU attachment; it was recorded without one")
    scenario = Scenario.from_recorded(rec.scenario, source=f"{path} (scenario metadata)")
    # with a camera the States are measured: the plant is compared with its recorded truth
    states = {s["step"]: s for s in (rec.truths() or rec.states())}
    commands = sorted(rec.commands(), key=lambda c: c["step"])
    dev_p = dev_th = dev_e = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        fmu_path = Path(tmp) / fmus[0]
        fmu_path.write_bytes(rec.attachments[fmus[0]])
        with PlantRunner(fmu_path, instance_name=scenario.name) as plant:
            # the recording's own FMU: one of an earlier version lacks the later parameters (the
            # field model, the AC electrodes, the cover), whose defaults are what it computed
            plant.initialize({k: v for k, v in scenario_parameters(scenario).items() if k in plant.variables})
            steps = 0
            for cmd in commands:
                out = plant.step(np.asarray(cmd["u_V"], dtype=float), scenario.run.dt_s, float(cmd["ac_scale"]))
                steps += 1
                recorded = states.get(cmd["step"] + 1)
                if recorded is None:
                    continue
                dev_p = max(dev_p, float(np.max(np.abs(out[0] - recorded["x_m"]))),
                            float(np.max(np.abs(out[1] - recorded["y_m"]))))  # fmt: skip
                dev_th = max(dev_th, float(np.max(np.abs(out[2] - recorded["theta_rad"]))))
                field = np.asarray(recorded["field_V_per_m"]).T
                dev_e = max(dev_e, float(np.max(np.abs(out[3:5] - field))))
    return Resimulation(steps, dev_p, dev_th, dev_e)
