"""The campaign table's path-length columns, and a results.csv of an earlier version resumed under
today's columns."""

from __future__ import annotations

import csv

import numpy as np

from twin.sweep import RESULT_COLUMNS, expand, load_spec, run_sweep
from twin.sweep.cases import _path_ratios

SPEC = """
seed = 2
time_limit_s = 120
scenarios = ["one-wire"]
controllers = ["independent", "zero"]
"""


def test_the_path_ratio_is_the_path_over_the_start_to_target_distance():
    # one wire (x, y, theta per row): a detour through (5, 5) to a target 10 away
    states = np.array([[0, 0, 0], [5, 5, 0], [10, 0, 0]], dtype=float)
    r = _path_ratios(states, np.array([[10.0, 0.0]]))
    assert r == {"path_ratio_median": round(np.sqrt(2), 3), "path_ratio_max": round(np.sqrt(2), 3)}
    # two wires: one straight there (1), one that went back and forth over its 2 um (3 x 2 = 6 um: 3)
    states = np.array([[0, 0, 0, 0, 0, 0], [1, 2, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0], [1, 2, 0, 0, 0, 0]], float)
    r = _path_ratios(states, np.array([[1.0, 0.0], [2.0, 0.0]]))
    assert r == {"path_ratio_median": 2.0, "path_ratio_max": 3.0}
    assert _path_ratios(states[:1], np.array([[0.0, 0.0], [0.0, 0.0]]))["path_ratio_median"] == ""


def test_an_earlier_results_table_is_resumed_under_todays_columns(tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC)
    cases = expand(load_spec(spec))
    out = tmp_path / "out"
    out.mkdir()
    old_columns = [c for c in RESULT_COLUMNS if not c.startswith("path_ratio")]
    with (out / "results.csv").open("w", newline="") as f:  # as an earlier version wrote it: one case done
        w = csv.DictWriter(f, fieldnames=old_columns)
        w.writeheader()
        w.writerow({c: "" for c in old_columns} | {"case": cases[1].id, "success": "False", "wires": "1",
                                                    "controller": "zero", "family": "scenarios"})
    rows = run_sweep(spec, out, workers=1, progress=False)
    with (out / "results.csv").open(newline="") as f:
        lines = list(csv.reader(f))
    assert lines[0] == RESULT_COLUMNS and all(len(line) == len(RESULT_COLUMNS) for line in lines)
    assert {r["case"] for r in rows} == {c.id for c in cases}
    fresh = next(r for r in rows if r["case"] == cases[0].id)
    assert fresh["success"] == "True" and float(fresh["path_ratio_median"]) >= 1.0
    assert next(r for r in rows if r["case"] == cases[1].id)["path_ratio_median"] == ""
