"""Scenario sizes and physical ranges: every number of a scenario has a range a real chip, liquid,
wire or run can have, the name and the number of wires are bounded, and the wires' spacing is
checked without measuring every pair."""

from __future__ import annotations

import dataclasses
import itertools
import math
import time

import numpy as np
import pytest

from nanowire_core import limits
from nanowire_core.scenario import (
    AC,
    Device,
    Fluid,
    Run,
    Scenario,
    ScenarioError,
    Sensing,
    Wire,
    first_close_pair,
    load_scenario,
)

POSITIONS = {"x_um", "y_um", "target_x_um", "target_y_um"}  # checked against the array's region
TABLES = {"device": (Device, limits.DEVICE), "fluid": (Fluid, limits.FLUID), "ac": (AC, limits.AC),
          "run": (Run, limits.RUN), "sensing": (Sensing, limits.SENSING)}  # fmt: skip


def base() -> dict:
    d = load_scenario("paper-mpc-4").to_dict()
    d["sensing"] = dataclasses.asdict(Sensing())
    return d


def error(d: dict) -> str:
    with pytest.raises(ScenarioError) as info:
        Scenario.from_dict(d, source="case.toml")
    return str(info.value)


def test_every_number_has_a_range():
    for cls, ranges in [*TABLES.values(), (Wire, limits.WIRE)]:
        for f in dataclasses.fields(cls):
            if f.type in ("int", "float"):
                assert f.name in ranges or (cls is Wire and f.name in POSITIONS), f"{cls.__name__}.{f.name}"


@pytest.mark.parametrize("table,key,value", [
    ("fluid", "viscosity_Pa_s", 1e-300),
    ("device", "pitch_um", 1e300),
    ("device", "u_bound_V", 1e300),
])  # fmt: skip
def test_values_that_make_the_plant_step_fail_are_refused(table, key, value):
    d = base()
    d[table][key] = value
    msg = error(d)
    r = TABLES[table][1][key]
    assert msg.startswith(f"case.toml: {table}.{key}: must be "), msg
    assert f"got {value:g}" in msg and "use a value in" in msg and r.unit in msg and r.what in msg, msg


def _beyond(r: limits.Range) -> list:
    if isinstance(r.lo, int):
        return [r.lo - 1, r.hi + 1]
    low = r.lo / 10 if r.lo > 0 else r.lo - 1
    return [low, r.hi * 10 if r.hi > 0 else r.hi + 1]


CASES = [(t, k, v) for t, (_, ranges) in TABLES.items() for k, r in ranges.items() for v in _beyond(r)]
CASES += [("wires", k, v) for k, r in limits.WIRE.items() for v in _beyond(r)]


@pytest.mark.parametrize("table,key,value", CASES, ids=[f"{t}.{k}={v:g}" for t, k, v in CASES])
def test_a_number_beyond_its_range_is_refused_with_the_range(table, key, value):
    d = base()
    if table == "wires":
        d["wires"][1][key] = value
        where, r = f"wires[1].{key}", limits.WIRE[key]
    else:
        d[table][key] = value
        where, r = f"{table}.{key}", TABLES[table][1][key]
    msg = error(d)
    lo, hi = (str(x) if isinstance(x, int) else f"{x:g}" for x in (r.lo, r.hi))
    assert msg.startswith(f"case.toml: {where}: must be "), msg
    assert f"; use a value in {lo}..{hi}" in msg, msg


def test_nominal_values_take_the_wires_ranges():
    d = base()
    d["nominal"] = {"zeta_par_V": [0.2, 5.0, 0.2, 0.2]}
    msg = error(d)
    assert msg.startswith("case.toml: nominal.zeta_par_V[1]: must be <= 1, got 5; use a value in -1..1 V"), msg


def test_the_ends_of_a_range_are_allowed():
    d = base()
    d["fluid"] = {"viscosity_Pa_s": 1e-4, "relative_permittivity": 200.0, "temperature_K": 1000.0}
    d["device"].update(u_bound_V=1e4, height_um=0.1)
    d["run"].update(dt_s=1e-6, max_steps=10_000_000, seed=2**63 - 1, tolerance_um=1e-9)
    d["wires"][0].update(theta_deg=-360.0, zeta_par_V=-1.0, epsilon=10.0, kappa=100.0)
    s = Scenario.from_dict(d)
    assert s.fluid.viscosity_Pa_s == 1e-4 and s.run.seed == 2**63 - 1


def test_a_long_name_is_refused():
    d = base()
    d["name"] = "n" * 300
    msg = error(d)
    assert msg.startswith("case.toml: name: is 300 characters long, more than 100"), msg
    d["name"] = "n" * limits.MAX_NAME_LENGTH
    assert Scenario.from_dict(d).name == d["name"]


def _grid_wires(n: int) -> list[dict]:
    w = base()["wires"][0]
    pts = itertools.product(np.arange(-290.0, 890.0, 12.0), np.arange(-290.0, 590.0, 12.0))
    return [{**w, "x_um": x, "y_um": y, "target_x_um": x, "target_y_um": y} for (x, y), _ in zip(pts, range(n))]


def test_too_many_wires_are_refused_at_once():
    d = base()
    d["wires"] = _grid_wires(4000)
    t0 = time.process_time()  # this process's CPU time: a loaded machine does not inflate it
    msg = error(d)
    assert time.process_time() - t0 < 0.5
    assert msg.startswith("case.toml: wires: 4000 wires are more than the 99"), msg
    d["wires"] = _grid_wires(limits.MAX_WIRES)
    d["nominal"] = {}
    assert Scenario.from_dict(d).n_wires == 99


def _brute_force(points, distance):
    for i in range(len(points)):
        for j in range(i):
            d = math.hypot(points[j][0] - points[i][0], points[j][1] - points[i][1])
            if d < distance:
                return i, j, d
    return None


def test_close_pairs_match_the_double_loop():
    rng = np.random.default_rng(1)
    for n in (1, 2, 5, 30, 200):
        for spread in (30.0, 300.0, 3000.0):
            points = [tuple(p) for p in rng.uniform(-spread, spread, size=(n, 2)).round(1)]
            assert first_close_pair(points, 10.0) == _brute_force(points, 10.0), (n, spread)
    on_a_line = [(0.0, 10.0 * k) for k in range(50)] + [(0.0, 245.0)]
    assert first_close_pair(on_a_line, 10.0) == (50, 24, 5.0) == _brute_force(on_a_line, 10.0)
    exactly_apart = [(0.0, 0.0), (10.0, 0.0), (-10.0, 0.0), (0.0, -10.0)]
    assert first_close_pair(exactly_apart, 10.0) is None


def test_spacing_of_4000_points_is_fast():
    pts = [(float(x), float(y)) for x, y in itertools.product(np.arange(0.0, 800.0, 10.0), np.arange(0.0, 500.0, 10.0))]
    assert len(pts) == 4000
    t0 = time.process_time()  # this process's CPU time: a loaded machine does not inflate it
    assert first_close_pair(pts, 10.0) is None
    assert first_close_pair(pts + [(395.0, 245.0)], 10.0)[0] == 4000
    assert time.process_time() - t0 < 0.5, "the double loop over 4000 points takes seconds"

