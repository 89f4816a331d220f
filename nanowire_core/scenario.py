"""Scenarios: one device, one fluid, one run set-up, one controller and the wires to steer.

A scenario is a TOML file (or the same structure as a dict, e.g. JSON from the bus)::

    name = "paper-mpc-4"                 # required; letters, digits, ".", "_", "-"; at most 100
    description = "..."                  # optional, default ""

    [device]                             # required
    rows, cols                           # electrode array, integers 1..20
    pitch_um                             # centre-to-centre distance, > 0
    electrode_radius_um                  # 0 < radius < pitch / 2
    height_um                            # suspension height of the wires, > 0
    u_bound_V                            # electrode voltage bound, > 0
    field = "array"                      # optional: "array" (the conductors solved together) or
                                         # "superposition" (isolated disks summed, the old model)
    ac_electrodes = false                # optional: the four AC electrodes as conductors at 0 V DC
    ac_electrode_radius_um = 150.0       # ... as disks of this radius,
    ac_electrode_gap_um = 75.0           # ... their edges this far beyond the wires' region
    cover = "none"                       # optional: the channel's cover, "grounded" or "insulating"
    cover_height_um = 300.0              # ... this far above the array, above the wires

    [fluid]                              # optional, default mineral oil (docs/physics.md section 6)
    viscosity_Pa_s = 0.217, relative_permittivity = 2.17, temperature_K = 298.0

    [ac]                                 # optional
    omega_rad_s = 1.0                    # nominal AC rotation rate

    [run]                                # optional, every key has a default
    dt_s = 0.1                           # control step, > 0
    max_steps = 1000                     # >= 1
    tolerance_um = 5.0                   # a wire within this of its target has arrived, > 0
    noise = false                        # Brownian motion in the plant
    seed = 0                             # integer >= 0
    mode = "lockstep"                    # "lockstep" | "realtime"

    [controller]                         # required
    name = "mpc"                         # non-empty string; every other key is a setting of that
                                         # controller (numbers, strings, booleans, arrays, tables)

    [[wires]]                            # required, one table per wire, 1 to 99
    x_um, y_um, theta_deg                # start (the plant's truth from here on)
    target_x_um, target_y_um
    zeta_par_V, zeta_perp_V, epsilon
    length_um, diameter_um               # length > diameter > 0

    [nominal]                            # optional: what the controller believes, one per wire
    zeta_par_V = [...], epsilon = [...]  # keys: zeta_par_V, zeta_perp_V, epsilon, kappa, length_um,
                                         # diameter_um; a missing key defaults to the truth
    field = "superposition"              # optional: the controllers' field model (default: the
                                         # device's; "superposition" ignores the AC electrodes)

Positions are relative to the centre of electrode (row 0, col 0); x along columns, y along rows.
Starts and targets must lie inside the array's bounding box extended by one pitch on every side, the
starts of any two wires at least 10 um apart, and so the targets. Every other number has a physical
range (``nanowire_core.limits``: e.g. pitch_um 1..10000, viscosity_Pa_s 1e-4..1e4, u_bound_V
1e-3..1e4), which an error names with what the number is.

Extensions beyond the design's key list:

- ``[run] substeps`` (integer, default 10): the fewest RK4 substeps of the plant per ``dt_s``; a
  step takes more where the field makes the headings stiff.
- ``[run] command_timeout_s`` (s, default 0.5): in realtime mode a command older than this gives
  way to the safe state (all electrodes at zero).
- ``[[wires]] kappa`` (default 1.0): the wire's DC alignment factor (docs/physics.md section 3).

Loading validates every value and fails with ``ScenarioError`` naming the file, the dotted key
(``device.rows``, ``wires[2].epsilon`` with wires counted from 0, ``nominal.epsilon[1]``), the
problem and a hint. Values are kept in the file's units (um, V, degrees); the ``plant_parameters``,
``initial_state`` and ``targets_m`` helpers give SI for the plant and the controllers.
"""

from __future__ import annotations

import copy
import dataclasses
import datetime
import difflib
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from nanowire_core import limits
from nanowire_core.limits import MAX_NAME_LENGTH, MAX_WIRES, Range
from plant_fmu import chip
from plant_fmu.chip import AC_ELECTRODES, COVERS, MAX_SOLVED_CONDUCTORS

__all__ = [
    "AC",
    "DEFAULT_SCENARIO",
    "Device",
    "Fluid",
    "Run",
    "Scenario",
    "ScenarioError",
    "Wire",
    "bundled_scenarios",
    "bundled_names",
    "load_scenario",
    "SCENARIO_DIR",
]

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
DEFAULT_SCENARIO = "paper-mpc-4"

MODES = ("lockstep", "realtime")
MIN_WIRE_DISTANCE_UM = 10.0
UM = 1e-6

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


class ScenarioError(ValueError):
    """A scenario that cannot be used; the message names the file, the key and the problem."""

    def __init__(self, source: str, key: str | None, problem: str, hint: str | None = None):
        self.source = source
        self.key = key
        self.problem = problem
        self.hint = hint
        where = f"{source}: {key}: " if key else f"{source}: "
        message = where + problem
        if hint:
            message += f"; {hint}"
        super().__init__(message)

    def __reduce__(self):
        return (type(self), (self.source, self.key, self.problem, self.hint))


# --------------------------------------------------------------------------------------------
# The scenario's parts
# --------------------------------------------------------------------------------------------


FIELD_MODELS = ("array", "superposition")


@dataclass(frozen=True)
class Device:
    rows: int
    cols: int
    pitch_um: float
    electrode_radius_um: float
    height_um: float
    u_bound_V: float
    field: str = "array"
    ac_electrodes: bool = False
    ac_electrode_radius_um: float = 150.0
    ac_electrode_gap_um: float = 75.0
    cover: str = "none"
    cover_height_um: float = 300.0

    @property
    def n_electrodes(self) -> int:
        return self.rows * self.cols

    @property
    def n_conductors(self) -> int:
        """The conductors of the DC problem: the electrodes and, with ``ac_electrodes``, the AC ones."""
        return self.n_electrodes + (len(AC_ELECTRODES) if self.ac_electrodes else 0)

    def electrode_centres_um(self) -> np.ndarray:
        """Electrode centres, row-major (index = row * cols + col), shape (rows*cols, 2), um."""
        p = self.pitch_um
        return np.array(
            [(c * p, r * p) for r in range(self.rows) for c in range(self.cols)], dtype=float
        )

    def ac_electrodes_um(self) -> list[tuple[float, float, float, float]]:
        """The four quadrupole electrodes as (x, y, width, height) rectangles, um, for drawing:
        west, south, east and north of the array, beyond the region starts and targets may use.

        With ``ac_electrodes`` they are conductors of the DC field, disks of their radius (the
        rectangles are the squares around them, ``plant_fmu.chip.ac_electrode_centres``).
        Otherwise they are schematic: the model takes the quadrupole's rotating field as a rotation
        rate of each wire, so their size and place here only show where they are.
        """
        if self.ac_electrodes:
            r = self.ac_electrode_radius_um
            centres = chip.ac_electrode_centres(self.rows, self.cols, self.pitch_um, r, self.ac_electrode_gap_um)
            return [(float(x) - r, float(y) - r, 2 * r, 2 * r) for x, y in centres]
        x0, x1, y0, y1 = self.bounds_um()
        gap = t = 0.25 * self.pitch_um
        return [
            (x0 - gap - t, y0, t, y1 - y0),  # west
            (x0, y0 - gap - t, x1 - x0, t),  # south
            (x1 + gap, y0, t, y1 - y0),  # east
            (x0, y1 + gap, x1 - x0, t),  # north
        ]

    def bounds_um(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) allowed for starts and targets: the array plus one pitch."""
        return tuple(float(v) for v in chip.region_bounds(self.rows, self.cols, self.pitch_um))


@dataclass(frozen=True)
class Fluid:
    viscosity_Pa_s: float = 0.217
    relative_permittivity: float = 2.17
    temperature_K: float = 298.0


@dataclass(frozen=True)
class AC:
    omega_rad_s: float = 1.0


@dataclass(frozen=True)
class Run:
    dt_s: float = 0.1
    max_steps: int = 1000
    tolerance_um: float = 5.0
    noise: bool = False
    seed: int = 0
    mode: str = "lockstep"
    substeps: int = 10
    command_timeout_s: float = 0.5


@dataclass(frozen=True)
class Sensing:
    """How the twin measures the poses it publishes: a microscope camera's noise, its latency in
    steps, and the probability that a wire is not detected in a frame (its last pose is held)."""

    position_noise_um: float = 0.0
    heading_noise_deg: float = 0.0
    latency_steps: int = 0
    dropout: float = 0.0

    @property
    def exact(self) -> bool:
        """The measured poses are the plant's."""
        return not (self.position_noise_um or self.heading_noise_deg or self.latency_steps or self.dropout)


@dataclass(frozen=True)
class Wire:
    x_um: float
    y_um: float
    theta_deg: float
    target_x_um: float
    target_y_um: float
    zeta_par_V: float
    zeta_perp_V: float
    epsilon: float
    length_um: float
    diameter_um: float
    kappa: float = 1.0


# Wire keys a [nominal] table may override: the wire's physical parameters (plant_fmu.parameters
# maps each to the plant's).
NOMINAL_KEYS = ("zeta_par_V", "zeta_perp_V", "epsilon", "kappa", "length_um", "diameter_um")

_TOP_KEYS = (
    "name", "description", "device", "fluid", "ac", "run", "controller", "wires", "nominal", "sensing",
)


def _field_names(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


def _defaults(cls: type) -> dict[str, Any]:
    return {
        f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING
    }


# --------------------------------------------------------------------------------------------
# Validation helpers
# --------------------------------------------------------------------------------------------


def _type_name(value: Any) -> str:
    if isinstance(value, bool):
        return f"boolean {str(value).lower()}"
    if isinstance(value, int):
        return f"integer {value}"
    if isinstance(value, float):
        return f"float {value!r}"
    if isinstance(value, str):
        return f"string {value!r}"
    if isinstance(value, (list, tuple)):
        return "array"
    if isinstance(value, Mapping):
        return "table"
    if isinstance(value, (datetime.datetime, datetime.date, datetime.time)):
        return f"date/time {value}"
    return type(value).__name__


def _num(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


class _Checker:
    """Validation with the source named in every error."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str | None, problem: str, hint: str | None = None) -> None:
        raise ScenarioError(self.source, key, problem, hint)

    def table(self, value: Any, key: str, header: str) -> Mapping:
        if not isinstance(value, Mapping):
            self.fail(key, f"expected a table, got {_type_name(value)}", f"write it as {header}")
        return value

    def keys(
        self, table: Mapping, key: str, allowed: tuple[str, ...], required: tuple[str, ...]
    ) -> None:
        prefix = f"{key}." if key else ""
        for k in table:
            if not isinstance(k, str):
                self.fail(f"{prefix}{k!r}", "keys must be strings")
            if k not in allowed:
                close = difflib.get_close_matches(k, allowed, n=1, cutoff=0.6)
                hint = (
                    f"did you mean {close[0]!r}?"
                    if close
                    else "allowed keys: " + ", ".join(allowed)
                )
                if not key:
                    where = "at the top level"
                elif key.startswith("wires["):
                    where = f"in {key}"
                else:
                    where = f"in [{key}]"
                self.fail(f"{prefix}{k}", f"unknown key {where}", hint)
        for k in required:
            if k not in table:
                if not key:
                    where = "at the top of the file"
                elif key.startswith("wires["):
                    where = "to this [[wires]] table"
                else:
                    where = f"under [{key}]"
                self.fail(f"{prefix}{k}", "missing", f"add {k} = ... {where}")

    def number(self, value: Any, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(key, f"expected a number, got {_type_name(value)}")
        x = float(value)
        if not math.isfinite(x):
            self.fail(key, f"must be a finite number, got {value!r}")
        return x

    def integer(self, value: Any, key: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            hint = None
            if isinstance(value, float) and math.isfinite(value) and value == int(value):
                hint = f"write {int(value)} without a decimal point"
            self.fail(key, f"expected an integer, got {_type_name(value)}", hint)
        return int(value)

    def boolean(self, value: Any, key: str) -> bool:
        if not isinstance(value, bool):
            self.fail(key, f"expected a boolean (true or false), got {_type_name(value)}")
        return value

    def string(self, value: Any, key: str) -> str:
        if not isinstance(value, str):
            self.fail(key, f"expected a string, got {_type_name(value)}")
        return value

    def within(self, x: float, key: str, r: Range) -> None:
        """x in the physical range r (nanowire_core.limits), else an error that gives the range."""
        if r.lo <= x <= r.hi:
            return
        if x > r.hi:
            problem = f"must be <= {_num(r.hi)}, got {_num(x)}"
        elif x <= 0 < r.lo and isinstance(r.lo, float):
            problem = f"must be > 0, got {_num(x)}"
        else:
            problem = f"must be >= {_num(r.lo)}, got {_num(x)}"
        unit = f" {r.unit}" if r.unit else ""
        self.fail(key, problem, f"use a value in {_num(r.lo)}..{_num(r.hi)}{unit} ({r.what})")

    def free_value(self, value: Any, key: str) -> Any:
        """A controller setting: numbers, strings, booleans, arrays and tables of them."""
        if isinstance(value, bool) or isinstance(value, (int, str)):
            return value
        if isinstance(value, float):
            if not math.isfinite(value):
                self.fail(key, f"must be a finite number, got {value!r}")
            return value
        if isinstance(value, (list, tuple)):
            return [self.free_value(v, f"{key}[{i}]") for i, v in enumerate(value)]
        if isinstance(value, Mapping):
            out = {}
            for k, v in value.items():
                if not isinstance(k, str):
                    self.fail(f"{key}.{k!r}", "keys must be strings")
                out[k] = self.free_value(v, f"{key}.{k}")
            return out
        self.fail(
            key,
            f"unsupported value {_type_name(value)}",
            "use a number, string, boolean, array or table",
        )
        raise AssertionError  # unreachable


# --------------------------------------------------------------------------------------------
# Section parsers
# --------------------------------------------------------------------------------------------


def _parse_field_model(c: _Checker, value: Any, key: str) -> str:
    value = c.string(value, key)
    if value not in FIELD_MODELS:
        c.fail(key, f"unknown field model {value!r}", f"use one of: {', '.join(FIELD_MODELS)}")
    return value


def _quantity(c: _Checker, t: Mapping, name: str, where: str, ranges: Mapping[str, Range], default: Any = None) -> Any:
    """t[name], or the default where it is absent, as a number in its range (nanowire_core.limits);
    a range of integers takes integers only."""
    key = f"{where}.{name}"
    r = ranges[name]
    if name in t:
        x = c.integer(t[name], key) if isinstance(r.lo, int) else c.number(t[name], key)
    else:
        x = default
    c.within(x, key, r)
    return x


def _parse_device(c: _Checker, raw: Any) -> Device:
    t = c.table(raw, "device", "[device]")
    names = _field_names(Device)
    defaults = _defaults(Device)
    required = tuple(k for k in names if k not in defaults)
    c.keys(t, "device", names, required)
    vals = {k: _quantity(c, t, k, "device", limits.DEVICE, defaults.get(k)) for k in names if k in limits.DEVICE}
    r, p = vals["electrode_radius_um"], vals["pitch_um"]
    if not r < p / 2:
        c.fail(
            "device.electrode_radius_um",
            f"must be > 0 and < pitch_um / 2 = {p / 2:g} (electrodes may not touch), got {r:g}",
        )
    extra = {k: v for k, v in defaults.items() if k not in vals}
    if "field" in t:
        extra["field"] = _parse_field_model(c, t["field"], "device.field")
    if "ac_electrodes" in t:
        extra["ac_electrodes"] = c.boolean(t["ac_electrodes"], "device.ac_electrodes")
    if "cover" in t:
        cover = c.string(t["cover"], "device.cover")
        if cover not in COVERS:
            c.fail("device.cover", f"unknown cover {cover!r}", f"use one of: {', '.join(COVERS)}")
        extra["cover"] = cover
    if extra["cover"] != "none" and not vals["cover_height_um"] > vals["height_um"]:
        c.fail("device.cover_height_um", f"must be above height_um = {vals['height_um']:g} (the wires move under "
               f"the cover), got {vals['cover_height_um']:g}")  # fmt: skip
    device = Device(**vals, **extra)
    _check_solvable(c, "device.field", device.field, device)
    return device


def _check_solvable(c: _Checker, key: str, field_model: str, device: Device) -> None:
    """The array solved together has a size limit (plant_fmu.chip.MAX_SOLVED_CONDUCTORS)."""
    if field_model == "array" and device.n_conductors > MAX_SOLVED_CONDUCTORS:
        c.fail(key, f"the array solved together handles at most {MAX_SOLVED_CONDUCTORS} conductors, this device "
               f"has {device.n_conductors}", 'set field = "superposition" for a device this large')  # fmt: skip


def _parse_fluid(c: _Checker, raw: Any) -> Fluid:
    t = c.table(raw, "fluid", "[fluid]")
    c.keys(t, "fluid", _field_names(Fluid), ())
    return Fluid(**{k: _quantity(c, t, k, "fluid", limits.FLUID, v) for k, v in _defaults(Fluid).items()})


def _parse_ac(c: _Checker, raw: Any) -> AC:
    t = c.table(raw, "ac", "[ac]")
    c.keys(t, "ac", _field_names(AC), ())
    return AC(**{k: _quantity(c, t, k, "ac", limits.AC, v) for k, v in _defaults(AC).items()})


def _parse_run(c: _Checker, raw: Any) -> Run:
    t = c.table(raw, "run", "[run]")
    c.keys(t, "run", _field_names(Run), ())
    v = _defaults(Run)
    v.update({k: _quantity(c, t, k, "run", limits.RUN, v[k]) for k in limits.RUN})
    if "noise" in t:
        v["noise"] = c.boolean(t["noise"], "run.noise")
    if "mode" in t:
        v["mode"] = c.string(t["mode"], "run.mode")
    if v["mode"] not in MODES:
        close = difflib.get_close_matches(v["mode"], MODES, n=1, cutoff=0.5)
        hint = f"did you mean {close[0]!r}?" if close else None
        c.fail("run.mode", f"must be \"lockstep\" or \"realtime\", got {v['mode']!r}", hint)
    return Run(**v)


def _parse_sensing(c: _Checker, raw: Any) -> Sensing | None:
    if raw is None:
        return None
    t = c.table(raw, "sensing", "[sensing]")
    c.keys(t, "sensing", _field_names(Sensing), ())
    return Sensing(**{k: _quantity(c, t, k, "sensing", limits.SENSING, v) for k, v in _defaults(Sensing).items()})


def _parse_controller(c: _Checker, raw: Any) -> dict[str, Any]:
    t = c.table(raw, "controller", "[controller]")
    if "name" not in t:
        c.fail("controller.name", "missing", 'add name = "mpc" (or another) under [controller]')
    name = c.string(t["name"], "controller.name")
    if not name.strip():
        c.fail("controller.name", "must be a non-empty string")
    out: dict[str, Any] = {"name": name}
    for k, v in t.items():
        if k == "name":
            continue
        if not isinstance(k, str):
            c.fail(f"controller.{k!r}", "keys must be strings")
        out[k] = c.free_value(v, f"controller.{k}")
    return out


def _parse_wires(c: _Checker, raw: Any) -> tuple[Wire, ...]:
    if not isinstance(raw, (list, tuple)):
        c.fail("wires", f"expected an array of tables, got {_type_name(raw)}", "write each wire as a [[wires]] table")
    if not raw:
        c.fail("wires", "at least one wire is needed", "add a [[wires]] table")
    if len(raw) > MAX_WIRES:
        c.fail("wires", f"{len(raw)} wires are more than the {MAX_WIRES} a plant FMU is built for",
               f"steer at most {MAX_WIRES} wires in one scenario")  # fmt: skip
    return tuple(_parse_wire(c, w, i) for i, w in enumerate(raw))


def _parse_wire(c: _Checker, raw: Any, i: int) -> Wire:
    key = f"wires[{i}]"
    t = c.table(raw, key, "[[wires]]")
    names = _field_names(Wire)
    defaults = _defaults(Wire)
    c.keys(t, key, names, tuple(n for n in names if n not in defaults))
    vals = {}
    for k in names:
        if k in limits.WIRE:
            vals[k] = _quantity(c, t, k, key, limits.WIRE, defaults.get(k))
        else:  # a position: the array's region (_check_positions)
            vals[k] = c.number(t[k], f"{key}.{k}")
    _check_geometry(c, key, vals["length_um"], vals["diameter_um"])
    return Wire(**vals)


def _check_geometry(c: _Checker, key: str, length: float, diameter: float) -> None:
    if not length > diameter:
        c.fail(
            f"{key}.length_um",
            f"must be greater than diameter_um ({diameter:g}), got {length:g}",
            "a nanowire is longer than it is thick",
        )


def _check_positions(c: _Checker, device: Device, wires: tuple[Wire, ...]) -> None:
    x_lo, x_hi, y_lo, y_hi = device.bounds_um()
    region = f"x in {x_lo:g}..{x_hi:g} um, y in {y_lo:g}..{y_hi:g} um"
    for i, w in enumerate(wires):
        for kx, ky in (("x_um", "y_um"), ("target_x_um", "target_y_um")):
            x, y = getattr(w, kx), getattr(w, ky)
            if not x_lo <= x <= x_hi:
                c.fail(
                    f"wires[{i}].{kx}",
                    f"{x:g} is outside the array region ({region}: the array plus one pitch)",
                )
            if not y_lo <= y <= y_hi:
                c.fail(
                    f"wires[{i}].{ky}",
                    f"{y:g} is outside the array region ({region}: the array plus one pitch)",
                )
    for what, kx, ky in (("start", "x_um", "y_um"), ("target", "target_x_um", "target_y_um")):
        points = [(getattr(w, kx), getattr(w, ky)) for w in wires]
        close = first_close_pair(points, MIN_WIRE_DISTANCE_UM)
        if close is not None:
            i, j, d = close
            c.fail(
                f"wires[{i}]",
                f"{what} ({points[i][0]:g}, {points[i][1]:g}) um is {d:.3g} um from "
                f"the {what} of wires[{j}]; wires must be at least "
                f"{MIN_WIRE_DISTANCE_UM:g} um apart",
                f"move {kx}/{ky} of one of them",
            )


def first_close_pair(points: list[tuple[float, float]], distance: float) -> tuple[int, int, float] | None:
    """(i, j, d) of the first two points closer than distance, j < i, i the smallest such and j the
    smallest for it (a double loop's order), or None.

    The points go into a grid of cells distance wide: a closer pair lies in one cell or two next to
    each other, and a cell holds at most four points that are not closer, so each point is measured
    against a few others, not against all (4,000 points take milliseconds).
    """
    cells: dict[tuple[int, int], list[int]] = {}
    for i, (x, y) in enumerate(points):
        cx, cy = math.floor(x / distance), math.floor(y / distance)
        near = [(j, math.hypot(points[j][0] - x, points[j][1] - y))
                for dx in (-1, 0, 1) for dy in (-1, 0, 1) for j in cells.get((cx + dx, cy + dy), ())]  # fmt: skip
        near = [(j, d) for j, d in near if d < distance]
        if near:
            j, d = min(near)
            return i, j, d
        cells.setdefault((cx, cy), []).append(i)
    return None


def _parse_nominal(c: _Checker, raw: Any, wires: tuple[Wire, ...]) -> dict[str, tuple[float, ...]]:
    t = c.table(raw, "nominal", "[nominal]")
    allowed = NOMINAL_KEYS
    c.keys(t, "nominal", allowed, ())
    n = len(wires)
    out: dict[str, tuple[float, ...]] = {}
    for k in allowed:  # canonical order
        if k not in t:
            continue
        v = t[k]
        key = f"nominal.{k}"
        if not isinstance(v, (list, tuple)):
            c.fail(key, f"expected an array with one value per wire, got {_type_name(v)}",
                   f"write {k} = [{', '.join(['...'] * n)}]")
        if len(v) != n:
            c.fail(key, f"has {len(v)} value(s) but the scenario has {n} wire(s)",
                   "give one value per [[wires]] entry, in the same order")
        out[k] = tuple(c.number(x, f"{key}[{i}]") for i, x in enumerate(v))
        for i, x in enumerate(out[k]):
            c.within(x, f"{key}[{i}]", limits.WIRE[k])
    lengths = out.get("length_um", tuple(w.length_um for w in wires))
    diameters = out.get("diameter_um", tuple(w.diameter_um for w in wires))
    for i, (length, diameter) in enumerate(zip(lengths, diameters)):
        if not length > diameter:
            key = "length_um" if "length_um" in out else "diameter_um"
            c.fail(
                f"nominal.{key}[{i}]",
                f"nominal length {length:g} um must be greater than "
                f"nominal diameter {diameter:g} um",
            )
    return out


# --------------------------------------------------------------------------------------------
# The scenario
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    device: Device
    fluid: Fluid
    ac: AC
    run: Run
    controller: dict[str, Any]
    wires: tuple[Wire, ...]
    nominal: dict[str, tuple[float, ...]] = field(default_factory=dict)
    nominal_field: str | None = None  # [nominal] field; None: the device's
    sensing: Sensing | None = None  # None: the published poses are the plant's own
    source: str = field(default="<dict>", compare=False)

    # ---- construction ------------------------------------------------------------------------

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "<dict>") -> "Scenario":
        """A validated scenario from the TOML structure (or its JSON form from ``to_dict``)."""
        c = _Checker(str(source))
        if not isinstance(d, Mapping):
            c.fail(None, f"a scenario must be a table, got {_type_name(d)}")
        c.keys(d, "", _TOP_KEYS, ("name",))
        for k, header in (("device", "a [device] table"), ("controller", "a [controller] table"),
                          ("wires", "one [[wires]] table per wire")):
            if k not in d:
                c.fail(k, "missing", f"add {header}")
        name = c.string(d["name"], "name")
        if not _NAME_RE.match(name):
            c.fail("name", f"{name!r} is not a valid scenario name",
                   "use letters, digits, '.', '_' and '-', starting with a letter or digit")
        if len(name) > MAX_NAME_LENGTH:
            c.fail("name", f"is {len(name)} characters long, more than {MAX_NAME_LENGTH}",
                   "shorten it: the recordings' file names are made from it")
        description = c.string(d.get("description", ""), "description")
        device = _parse_device(c, d["device"])
        fluid = _parse_fluid(c, d.get("fluid", {}))
        ac = _parse_ac(c, d.get("ac", {}))
        run = _parse_run(c, d.get("run", {}))
        controller = _parse_controller(c, d["controller"])
        wires = _parse_wires(c, d["wires"])
        _check_positions(c, device, wires)
        raw_nominal = d.get("nominal", {})
        nominal_field = None
        if isinstance(raw_nominal, Mapping) and "field" in raw_nominal:
            nominal_field = _parse_field_model(c, raw_nominal["field"], "nominal.field")
            _check_solvable(c, "nominal.field", nominal_field, device)
            raw_nominal = {k: v for k, v in raw_nominal.items() if k != "field"}
        nominal = _parse_nominal(c, raw_nominal, wires)
        sensing = _parse_sensing(c, d.get("sensing"))
        return cls(
            name=name,
            description=description,
            device=device,
            fluid=fluid,
            ac=ac,
            run=run,
            controller=controller,
            wires=wires,
            nominal=nominal,
            nominal_field=nominal_field,
            sensing=sensing,
            source=str(source),
        )

    @classmethod
    def from_recorded(cls, d: Mapping[str, Any], source: str = "<recording>") -> "Scenario":
        """A scenario from a recording's metadata. A recording made before the field model was a
        scenario key has no ``device.field``: its plant superposed isolated disks, so that is its
        field here (for its plots and its replay's scene; a resimulation runs its own FMU)."""
        if isinstance(d, Mapping) and isinstance(d.get("device"), Mapping) and "field" not in d["device"]:
            d = {**d, "device": {**d["device"], "field": "superposition"}}
        return cls.from_dict(d, source=source)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict with the sections and keys of the TOML file, every default filled in."""
        d = {
            "name": self.name,
            "description": self.description,
            "device": dataclasses.asdict(self.device),
            "fluid": dataclasses.asdict(self.fluid),
            "ac": dataclasses.asdict(self.ac),
            "run": dataclasses.asdict(self.run),
            "controller": copy.deepcopy(self.controller),
            "wires": [dataclasses.asdict(w) for w in self.wires],
            "nominal": {k: list(v) for k, v in self.nominal.items()},
        }
        if self.nominal_field is not None:
            d["nominal"]["field"] = self.nominal_field
        if self.sensing is not None:
            d["sensing"] = dataclasses.asdict(self.sensing)
        return d

    def to_toml(self) -> str:
        """The scenario as a TOML file that loads back to an equal scenario."""
        return dict_to_toml(self.to_dict())

    def with_changes(self, **changes: Any) -> "Scenario":
        """A validated copy with some values changed.

        Each keyword is a top-level key. For a table (device, fluid, ac, run, controller, nominal) a
        dict updates the keys it names; anything else (name, description, wires) replaces the value,
        e.g. ``s.with_changes(run={"max_steps": 50}, controller={"k": 900})``.
        """
        d = self.to_dict()
        for k, v in changes.items():
            if isinstance(d.get(k), dict) and isinstance(v, Mapping):
                d[k] = {**d[k], **v}
            else:
                d[k] = v
        return Scenario.from_dict(d, source=self.source)

    # ---- sizes -------------------------------------------------------------------------------

    @property
    def n_wires(self) -> int:
        return len(self.wires)

    @property
    def n_electrodes(self) -> int:
        return self.device.n_electrodes

    @property
    def structure(self):
        """The plant's structure (rows, cols, number of wires): what fixes one FMU."""
        from plant_fmu.model import Structure

        d = self.device
        return Structure(d.rows, d.cols, self.n_wires, d.ac_electrodes, d.cover)

    # ---- SI for the plant and the controllers ------------------------------------------------

    def wire_values(self, key: str, nominal: bool = False) -> np.ndarray:
        """One [[wires]] key for every wire, in the file's units; ``nominal`` applies [nominal]."""
        if nominal and key in self.nominal:
            return np.array(self.nominal[key], dtype=float)
        return np.array([getattr(w, key) for w in self.wires], dtype=float)

    def plant_parameters(self, nominal: bool = False) -> dict[str, Any]:
        """SI parameters in the form ``plant_fmu.model.pack_params`` takes (wire values as arrays):
        ``plant_fmu.parameters.model_parameters``. With ``nominal=True`` the wire values are what
        the controller believes ([nominal], falling back to the truth)."""
        from plant_fmu.parameters import model_parameters

        return model_parameters(self, nominal)

    def field_geometry(self, nominal: bool = False) -> dict[str, Any]:
        """The keywords of ``plant_fmu.coupling.array_field_gain`` (SI) for the plant's field or,
        with ``nominal``, the controllers' (``plant_fmu.parameters.field_geometry``)."""
        from plant_fmu.parameters import field_geometry

        return field_geometry(self, nominal)

    def field_model(self, nominal: bool = False) -> str:
        """How the DC field is computed: the plant's ([device] field) or the controllers'
        ([nominal] field, falling back to the device's)."""
        if nominal and self.nominal_field is not None:
            return self.nominal_field
        return self.device.field

    def initial_state(self) -> np.ndarray:
        """[x_1..x_n, y_1..y_n, theta_1..theta_n] in m and rad."""
        return np.concatenate(
            [
                self.wire_values("x_um") * UM,
                self.wire_values("y_um") * UM,
                np.deg2rad(self.wire_values("theta_deg")),
            ]
        )

    def targets_m(self) -> np.ndarray:
        """Targets, shape (n, 2), m."""
        tx, ty = self.wire_values("target_x_um"), self.wire_values("target_y_um")
        return np.column_stack([tx, ty]) * UM

    @property
    def u_bound(self) -> float:
        return self.device.u_bound_V

    @property
    def tolerance_m(self) -> float:
        return self.run.tolerance_um * UM

    # ---- listing -----------------------------------------------------------------------------

    def summary_line(self) -> str:
        """One line: name, array, wires, voltage bound, controller, description."""
        d = self.device
        wires = f"{self.n_wires} wire" + ("" if self.n_wires == 1 else "s")
        first = self.description.strip().splitlines()[0] if self.description.strip() else ""
        return (
            f"{self.name:<26} {d.rows}x{d.cols}  {wires:<8}  {d.u_bound_V:>5g} V  "
            f"{self.controller['name']:<10}  {first}"
        ).rstrip()


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------

_TOML_POS = re.compile(r"\s*\(at line (\d+), column (\d+)\)\s*$")


def _load_file(path: Path) -> Scenario:
    source = str(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ScenarioError(source, None, "file not found") from None
    except UnicodeDecodeError as exc:
        problem = f"not UTF-8 text ({exc.reason} at byte {exc.start})"
        raise ScenarioError(source, None, problem) from None
    except OSError as exc:
        raise ScenarioError(source, None, f"cannot read the file ({exc.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = _TOML_POS.search(msg)
        if m:
            where = f"line {m.group(1)}, column {m.group(2)}"
            msg = msg[: m.start()]
        else:
            where = None
        raise ScenarioError(source, where, f"TOML syntax error: {msg}") from None
    return Scenario.from_dict(data, source=source)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    return repr(v)


def dict_to_toml(d: Mapping[str, Any]) -> str:
    """A scenario's dict (``to_dict``) as TOML: top-level values, then tables, then [[wires]]."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, (dict, list))]
    for k, v in d.items():
        if isinstance(v, dict) and v:
            lines += ["", f"[{k}]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    for w in d.get("wires", []):
        lines += ["", "[[wires]]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in w.items()]
    return "\n".join(lines) + "\n"


def bundled_names() -> list[str]:
    """Names of the scenarios shipped with the package, sorted."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_scenario(path_or_name: str | Path) -> Scenario:
    """A scenario from a TOML file, or a bundled one by name (e.g. ``"paper-mpc-4"``)."""
    if isinstance(path_or_name, Path):
        return _load_file(path_or_name)
    text = str(path_or_name)
    as_path = Path(text)
    looks_like_path = text.endswith(".toml") or "/" in text or "\\" in text
    if as_path.is_file() or looks_like_path:
        return _load_file(as_path)
    names = bundled_names()
    if text in names:
        return _load_file(SCENARIO_DIR / f"{text}.toml")
    close = difflib.get_close_matches(text, names, n=1, cutoff=0.6)
    hint = (f"did you mean {close[0]!r}? " if close else "") + "bundled scenarios: "
    hint += ", ".join(names)
    raise ScenarioError(repr(text), None, "no such scenario file or bundled scenario", hint)


def bundled_scenarios() -> list[Scenario]:
    """Every bundled scenario, sorted by name."""
    scenarios = [_load_file(SCENARIO_DIR / f"{n}.toml") for n in bundled_names()]
    return sorted(scenarios, key=lambda s: s.name)
