"""What a run looks like in Foxglove: the chip, the wires and their targets as a 3D scene.

Three channels are derived from the messages of a run, for recordings and for the live view, never
for the bus (``Keys.scene``, ``Keys.log``, ``Keys.errors``):

- ``scene``: Foxglove's well-known ``foxglove.SceneUpdate`` in JSON. The DC electrodes as disks
  coloured by their voltage (blue negative, red positive, white 0 V), the four AC electrodes, each
  wire as a rod coloured per wire with a fading trail and its number, each target with its
  tolerance ring, and an arrow along the field at each wire; from a shadow's recording, its
  predicted wires as faint rods beside the measured ones (``SceneBuilder.ghosts``).
- ``log``: every event as a ``foxglove.Log`` line (warnings for timeouts, rejections, collisions).
- ``errors``: each wire's distance to its target per step, for a plot.

Scene units are millimetres in the frame ``chip`` (x right, y up, z out of the chip; the wires at
the device height above the electrodes). Rods are drawn at their true length; their thickness is
raised to a tenth of the length so that they can be seen. The messages' structs, from which their
JSON Schemas are made, are in ``twin.recording.foxglove``; a test validates the messages against
those and against Foxglove's own schema package.
"""

from __future__ import annotations

import json
import math
from collections import deque
from typing import Any, Iterator

import numpy as np

from twin.recording.schemas import SCHEMAS as _SCHEMAS

FRAME = "chip"
MM_PER_M = 1e3
MM_PER_UM = 1e-3

# Wire colours: the ten of matplotlib's "tab10", so the scene and ``twin plot`` agree.
WIRE_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd",
                "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf")  # fmt: skip
POSITIVE_COLOUR, NEGATIVE_COLOUR = (0.84, 0.19, 0.15), (0.15, 0.32, 0.84)  # electrodes at +bound, -bound
DEFAULT_SCENE_RATE_HZ = 50.0  # scene frames per second at most
TRAIL_PARTS = 4  # strips per trail, each fainter than the next
GHOST_ALPHA = 0.35  # a shadow's predicted wires: the measured ones' colours, faint
AC_COLOUR = (0.36, 0.48, 0.69, 0.85)
FIELD_COLOUR = (0.15, 0.15, 0.15, 0.8)

# foxglove.LogLevel
INFO, WARNING, ERROR = 2, 3, 4
WARNING_EVENTS = frozenset({"timeout", "safe", "rejection", "rejections_suppressed", "collision",
                            "controller_lost", "overload", "waiting", "diagnostics_muted",
                            "commands_muted", "commands_flooded"})  # fmt: skip


# The channels' JSON Schemas, made from their messages' structs (twin.recording.foxglove).
SCENE_SCHEMA: dict = _SCHEMAS["scene"]
LOG_SCHEMA: dict = _SCHEMAS["log"]
ERRORS_SCHEMA: dict = _SCHEMAS["errors"]


# ---- building blocks ---------------------------------------------------------------------------


def stamp(t_ns: int) -> dict:
    t_ns = max(int(t_ns), 0)
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _rgba(hex_colour: str, a: float = 1.0) -> dict:
    h = hex_colour.lstrip("#")
    return {"r": round(int(h[0:2], 16) / 255, 3), "g": round(int(h[2:4], 16) / 255, 3),
            "b": round(int(h[4:6], 16) / 255, 3), "a": a}


def _colour(c: tuple[float, float, float, float]) -> dict:
    return {"r": c[0], "g": c[1], "b": c[2], "a": c[3]}


_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw: float = 0.0) -> dict:
    # a rotation by yaw about z; identity for yaw 0
    if yaw == 0.0:
        return {"position": {"x": x, "y": y, "z": z}, "orientation": _IDENTITY}
    return {"position": {"x": x, "y": y, "z": z},
            "orientation": {"x": 0.0, "y": 0.0, "z": round(math.sin(yaw / 2), 5), "w": round(math.cos(yaw / 2), 5)}}  # fmt: skip


def _text(x: float, y: float, z: float, text: str, colour: dict, size: float = 12.0) -> dict:
    return {"pose": _pose(x, y, z), "billboard": True, "font_size": size, "scale_invariant": True,
            "color": colour, "text": text}  # fmt: skip


def _line(points: list[dict], colour: dict, thickness: float, kind: int = 0, colours: list | None = None) -> dict:
    return {"type": kind, "pose": _pose(), "thickness": thickness, "scale_invariant": True, "points": points,
            "color": colour, "colors": colours or [], "indices": []}  # fmt: skip


def entity(entity_id: str, t_ns: int, **primitives: list) -> dict:
    """A SceneEntity in the chip frame that stays until replaced; unset primitive lists are empty."""
    out = {"timestamp": stamp(t_ns), "frame_id": FRAME, "id": entity_id, "lifetime": {"sec": 0, "nsec": 0},
           "frame_locked": False, "metadata": []}  # fmt: skip
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        out[kind] = primitives.pop(kind, [])
    if primitives:
        raise TypeError(f"unknown primitive lists: {', '.join(primitives)}")
    return out


def voltage_colour(u: float, bound: float) -> dict:
    """White at 0 V, towards red for positive and blue for negative voltages, full at the bound."""
    s = max(-1.0, min(1.0, u / bound)) if bound > 0 else 0.0
    end = POSITIVE_COLOUR if s >= 0 else NEGATIVE_COLOUR
    a = abs(s)
    return {"r": round(1 + a * (end[0] - 1), 3), "g": round(1 + a * (end[1] - 1), 3),
            "b": round(1 + a * (end[2] - 1), 3), "a": 0.9}


# ---- the scene of one run ------------------------------------------------------------------------


class SceneBuilder:
    """Scene messages of one scenario, fed with its states and commands in order.

    :param trail_points: how many past positions each wire's trail keeps.
    :param trail_stride: steps between two trail points.
    :param static_every: the chip and the targets are sent again every this many frames, so a
        viewer that joins late, or seeks in a recording, draws them soon.
    """

    def __init__(self, scenario, trail_points: int = 40, trail_stride: int = 5, static_every: int = 20):
        d = scenario.device
        self.scenario = scenario
        self.u_bound = float(d.u_bound_V)
        self.z_wires = d.height_um * MM_PER_UM
        self.centres = (d.electrode_centres_um() * MM_PER_UM).tolist()
        self.targets = scenario.targets_m() * MM_PER_M
        self.tolerance = scenario.run.tolerance_um * MM_PER_UM
        self.lengths = np.array([w.length_um for w in scenario.wires]) * MM_PER_UM
        self.colours = [_rgba(WIRE_COLOURS[i % len(WIRE_COLOURS)]) for i in range(scenario.n_wires)]
        self.trail_stride = max(1, int(trail_stride))
        self.static_every = max(1, int(static_every))
        self.trails = [deque(maxlen=max(2, int(trail_points))) for _ in range(scenario.n_wires)]
        self._states = 0
        self._last_u: np.ndarray = np.zeros(d.n_electrodes)

    # -- the parts that do not move

    def chip(self, t_ns: int) -> dict:
        """The AC electrodes, the targets with their tolerance rings, and the DC electrodes at the
        last commanded voltages."""
        d = self.scenario.device
        ac = []
        for x, y, w, h in d.ac_electrodes_um():
            ac.append({"pose": _pose((x + w / 2) * MM_PER_UM, (y + h / 2) * MM_PER_UM, 0.0),
                       "size": {"x": w * MM_PER_UM, "y": h * MM_PER_UM, "z": 0.002}, "color": _colour(AC_COLOUR)})  # fmt: skip
        ac_texts = [_text((x + w / 2) * MM_PER_UM, (y + h / 2) * MM_PER_UM, 0.004, f"AC{k + 1}", _colour(AC_COLOUR))
                    for k, (x, y, w, h) in enumerate(d.ac_electrodes_um())]  # fmt: skip
        rings, marks = [], []
        for i, (tx, ty) in enumerate(self.targets.tolist()):
            ring = [{"x": tx + self.tolerance * math.cos(a), "y": ty + self.tolerance * math.sin(a), "z": self.z_wires}
                    for a in np.linspace(0, 2 * math.pi, 32, endpoint=False)]  # fmt: skip
            rings.append(_line(ring, self.colours[i], 2.0, kind=1))
            marks.append(_text(tx, ty, self.z_wires, f"T{i + 1}", self.colours[i], 10.0))
        numbers = [_text(cx, cy, 0.004, f"{j + 1}", {"r": 0.45, "g": 0.35, "b": 0.1, "a": 1.0}, 10.0)
                   for j, (cx, cy) in enumerate(self.centres)]  # fmt: skip
        return {"deletions": [], "entities": [
            self._electrodes(t_ns),
            entity("electrode_numbers", t_ns, texts=numbers),
            entity("ac_electrodes", t_ns, cubes=ac, texts=ac_texts),
            entity("targets", t_ns, lines=rings, texts=marks),
        ]}  # fmt: skip

    def _electrodes(self, t_ns: int) -> dict:
        r = self.scenario.device.electrode_radius_um * MM_PER_UM
        disks = [{"pose": _pose(cx, cy, 0.0), "size": {"x": 2 * r, "y": 2 * r, "z": 0.002}, "bottom_scale": 1.0,
                  "top_scale": 1.0, "color": voltage_colour(float(u), self.u_bound)}
                 for (cx, cy), u in zip(self.centres, self._last_u)]  # fmt: skip
        return entity("dc_electrodes", t_ns, cylinders=disks)

    # -- the parts that move

    def command(self, u_V, t_ns: int | None = None) -> dict | None:
        """Note the voltages just applied; with t_ns, the DC electrodes recoloured for them."""
        u = np.asarray(u_V, dtype=float)
        if u.shape == self._last_u.shape and np.all(np.isfinite(u)):
            self._last_u = u
        return None if t_ns is None else {"deletions": [], "entities": [self._electrodes(t_ns)]}

    def state(self, x_m, y_m, theta_rad, field_V_per_m, step: int, t_ns: int, trails: bool = True) -> dict:
        """Rods, numbers and field arrows for one State, and (trails) the trails as noted so far."""
        x = np.round(np.asarray(x_m, dtype=float) * MM_PER_M, 6)
        y = np.round(np.asarray(y_m, dtype=float) * MM_PER_M, 6)
        th = np.asarray(theta_rad, dtype=float)
        field = np.asarray(field_V_per_m, dtype=float).reshape(-1, 2)
        z = self.z_wires
        rods, labels, arrows = [], [], []
        for i in range(x.size):
            xi, yi, length = float(x[i]), float(y[i]), float(self.lengths[i])
            rods.append({"pose": _pose(xi, yi, z, float(th[i])),
                         "size": {"x": length, "y": 0.1 * length, "z": 0.1 * length}, "color": self.colours[i]})  # fmt: skip
            labels.append(_text(xi, yi + 0.6 * length, z, f"{i + 1}", self.colours[i]))
            ex, ey = field[i] if i < len(field) else (0.0, 0.0)
            if math.hypot(ex, ey) > 0:
                arrows.append({"pose": _pose(xi, yi, z + 0.001, math.atan2(ey, ex)),
                               "shaft_length": 1.2 * length, "shaft_diameter": 0.08 * length,
                               "head_length": 0.4 * length, "head_diameter": 0.25 * length,
                               "color": _colour(FIELD_COLOUR)})  # fmt: skip
        wires = entity("wires", t_ns, cubes=rods, texts=labels)
        wires["metadata"] = [{"key": "step", "value": str(int(step))}]
        entities = [wires, entity("field", t_ns, arrows=arrows)]
        if trails:
            entities.append(entity("trails", t_ns, lines=self._trail_lines()))
        return {"deletions": [], "entities": entities}

    def ghosts(self, x_m, y_m, theta_rad, step: int, horizon: int, t_ns: int) -> dict:
        """A shadow's predicted wires (twin shadow) as faint rods beside the measured ones: where
        the model says the device's wires are at step, from the poses horizon steps before."""
        x, y = np.asarray(x_m, dtype=float) * MM_PER_M, np.asarray(y_m, dtype=float) * MM_PER_M
        th = np.asarray(theta_rad, dtype=float)
        rods = [{"pose": _pose(float(x[i]), float(y[i]), self.z_wires, float(th[i])),
                 "size": {"x": float(self.lengths[i]), "y": 0.06 * float(self.lengths[i]),
                          "z": 0.06 * float(self.lengths[i])},
                 "color": {**self.colours[i], "a": GHOST_ALPHA}} for i in range(min(x.size, len(self.lengths)))]  # fmt: skip
        ghosts = entity("predicted_wires", t_ns, cubes=rods)
        ghosts["metadata"] = [{"key": "step", "value": str(int(step))}, {"key": "horizon", "value": str(int(horizon))}]
        return {"deletions": [], "entities": [ghosts]}

    def note_trail(self, x_m, y_m, step: int) -> bool:
        """Add the positions to the trails on every trail_stride-th step; True if they were."""
        if step % self.trail_stride and self.trails[0]:
            return False
        for i, trail in enumerate(self.trails):
            trail.append({"x": round(float(x_m[i]) * MM_PER_M, 6), "y": round(float(y_m[i]) * MM_PER_M, 6),
                          "z": self.z_wires})  # fmt: skip
        return True

    def _trail_lines(self) -> list[dict]:
        """Each trail as a few strips, older ones fainter: a fade without a colour per point."""
        lines = []
        for i, trail in enumerate(self.trails):
            points = list(trail)
            n = len(points)
            parts = min(TRAIL_PARTS, max(1, n - 1))
            bounds = np.linspace(0, n - 1, parts + 1).round().astype(int)
            for p in range(parts):
                strip = points[bounds[p]: bounds[p + 1] + 1]
                if len(strip) >= 2:
                    lines.append(_line(strip, dict(self.colours[i], a=round(0.15 + 0.75 * (p + 1) / parts, 3)), 1.5))
        return lines

    def errors(self, x_m, y_m, step: int, t_s: float) -> dict:
        d = np.hypot(np.asarray(x_m, dtype=float) * MM_PER_M - self.targets[:, 0],
                     np.asarray(y_m, dtype=float) * MM_PER_M - self.targets[:, 1]) / MM_PER_UM  # fmt: skip
        return {"step": int(step), "t_s": float(t_s), "error_um": [round(float(e), 4) for e in d],
                "max_error_um": round(float(d.max()), 4), "tolerance_um": self.scenario.run.tolerance_um}  # fmt: skip

    def static_due(self) -> bool:
        """True on the first frame and every static_every frames after it."""
        due = self._states % self.static_every == 0
        self._states += 1
        return due


def log_message(event: dict, t_ns: int) -> dict:
    """A twin event as a foxglove.Log line."""
    kind = str(event.get("kind", "?"))
    detail = event.get("detail") or {}
    level = WARNING if kind in WARNING_EVENTS else INFO
    if kind == "finish" and not detail.get("success", True):
        level = WARNING
    text = ", ".join(f"{k}={json.dumps(v, separators=(',', ':'))}" for k, v in detail.items())
    return {"timestamp": stamp(t_ns), "level": level, "message": f"step {event.get('step', '?')}: {kind}"
            + (f" ({text})" if text else ""), "name": "twin", "file": "", "line": 0}  # fmt: skip


# ---- the derived channels, from the run's own messages ---------------------------------------------


class SceneChannels:
    """Turns the messages of a run into its Foxglove channels: feed it what is recorded, in order.

    ``derive(topic, message, t_ns)`` yields ``(topic, message)`` pairs for the scene, log and
    errors channels; topics it does not know yield nothing. Messages are the twin's own (already
    checked), but a malformed one is skipped rather than allowed to stop a run.

    The scene is drawn at most ``max_rate_hz`` times per second of the messages' clock (0: every
    State). A screen shows no more, and a lockstep run of a thousand steps a second would
    otherwise spend a third of its time drawing; at 10 steps a second (realtime) every State is
    drawn. The trails still gain their points from every State, and the errors are every State's.
    """

    def __init__(self, scenario, keys, max_rate_hz: float = DEFAULT_SCENE_RATE_HZ, shadow=None,
                 ghost_horizon: int = 1, **scene_options: Any):  # fmt: skip
        """shadow: a shadow's Keys, whose predictions of ghost_horizon steps (the scenario's
        parameters) are drawn as ghost rods in this scene."""
        self.keys = keys
        self.shadow, self.ghost_horizon = shadow, ghost_horizon
        self.builder = SceneBuilder(scenario, **scene_options)
        self.min_gap_ns = int(1e9 / max_rate_hz) if max_rate_hz > 0 else 0
        self._last_frame_ns: int | None = None
        self._framed = False  # the last State was drawn: its command is drawn too
        self._trails_changed = False

    def _frame_due(self, t_ns: int) -> bool:
        last = self._last_frame_ns
        if last is None or t_ns - last >= self.min_gap_ns or t_ns < last:  # (a looped replay starts over)
            self._last_frame_ns = t_ns
            return True
        return False

    def derive(self, topic: str, message: dict, t_ns: int) -> Iterator[tuple[str, dict]]:
        b = self.builder
        n = b.scenario.n_wires
        try:
            if topic == self.keys.state:
                x, y, th = (_finite(message[k], n) for k in ("x_m", "y_m", "theta_rad"))
                field = _finite(message["field_V_per_m"], 2 * n)
                step, t_s = int(message["step"]), float(message["t_s"])
                self._trails_changed |= b.note_trail(x, y, step)
                self._framed = self._frame_due(t_ns)
                if self._framed:
                    if b.static_due():
                        yield self.keys.scene, b.chip(t_ns)
                    yield self.keys.scene, b.state(x, y, th, field, step, t_ns, trails=self._trails_changed)
                    self._trails_changed = False
                yield self.keys.errors, b.errors(x, y, step, t_s)
            elif topic == self.keys.command:
                u = _finite(message["u_V"], b.scenario.n_electrodes)
                scene = b.command(u, t_ns if self._framed else None)
                if scene is not None:
                    yield self.keys.scene, scene
            elif topic == self.keys.events:
                yield self.keys.log, log_message(message, t_ns)
            elif self.shadow is not None and topic == self.shadow.shadow_prediction:
                if message["horizon"] == self.ghost_horizon and message["model"] == "nominal":
                    x, y, th = (_finite(message[k], n) for k in ("x_m", "y_m", "theta_rad"))
                    yield self.keys.scene, b.ghosts(x, y, th, int(message["step"]), self.ghost_horizon, t_ns)
        except (KeyError, TypeError, ValueError):
            return


def _finite(values, size: int) -> np.ndarray:
    """values as a flat float array of the given size, all finite; ValueError otherwise."""
    a = np.asarray(values, dtype=float).reshape(-1)
    if a.size != size or not np.all(np.isfinite(a)):
        raise ValueError("not the expected finite values")
    return a
