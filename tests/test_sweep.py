"""Campaigns: the spec, its expansion, and sweeps on real Dask clusters (a local one of worker
processes, and a scheduler and a worker started as separate processes)."""

from __future__ import annotations

import csv
import json
import re
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from busutil import ENV
from nanowire_core.bus import free_port
from nanowire_core.scenario import Scenario
from twin.sweep import SpecError, expand, load_spec, run_sweep, summarise, wilson

SPEC = """
seed = 3
time_limit_s = 120
scenarios = ["one-wire"]
controllers = ["independent", "zero"]

[[family]]
name = "tiny"
base = "one-wire"
cases = 2
wires = [1, 2]
move_um = [30, 60]
mismatch = 0.2
max_steps = 400
"""


def _spec(tmp_path: Path, text: str = SPEC) -> Path:
    p = tmp_path / "spec.toml"
    p.write_text(text)
    return p


def test_spec_errors_name_the_file_the_key_and_the_fix(tmp_path):
    cases = {
        'controllers = ["mpc"]\n': "nothing to run",
        'scenarios = ["one-wire"]\n': "controllers: missing",
        'scenarios = ["one-wire"]\ncontrollers = ["mpc"]\nspeed = 1\n': "speed: unknown key",
        'controllers = ["mpc"]\n[[family]]\nname = "f"\nwires = [5, 2]\n': "family[0].wires: low 5 is above high 2",
        'controllers = ["mpc"]\n[[family]]\nname = "f"\nmismatch = 1.5\n': "family[0].mismatch",
        'controllers = ["mpc"]\n[[family]]\nname = "f"\nwires = 40\nregion_um = [0, 30, 0, 30]\n': "cannot place",
        "controllers = [\n": "not valid TOML",
    }
    for text, message in cases.items():
        with pytest.raises(SpecError, match=re.escape(message)) as exc:
            expand(load_spec(_spec(tmp_path, text)))
        assert str(tmp_path / "spec.toml") in str(exc.value)


def test_expansion_is_deterministic_valid_and_every_case_reruns_from_its_toml(tmp_path):
    a, b = expand(load_spec(_spec(tmp_path))), expand(load_spec(_spec(tmp_path)))
    assert [c.id for c in a] == [c.id for c in b] and [c.scenario for c in a] == [c.scenario for c in b]
    assert len(a) == 3 * 2, "(one scenario + two of the family) x two controllers"
    other = expand(load_spec(_spec(tmp_path, SPEC.replace("seed = 3", "seed = 4"))))
    assert [c.scenario["wires"] for c in other] != [c.scenario["wires"] for c in a], "the seed changes the draw"
    from nanowire_core.scenario import dict_to_toml

    for c in a:
        s = Scenario.from_dict(tomllib.loads(dict_to_toml(c.scenario)))
        assert s.to_dict() == Scenario.from_dict(c.scenario).to_dict()
        if c.family == "tiny":
            assert 1 <= s.n_wires <= 2 and s.run.max_steps == 400 and s.nominal, "family values applied"
            for w, zn in zip(s.wires, s.nominal["zeta_par_V"]):
                assert abs(zn / w.zeta_par_V - 1) <= 0.2 + 1e-6, "mismatch within the fraction"


def test_families_drawn_alike_share_their_wires_and_a_sensing_table_reaches_the_scenario(tmp_path):
    text = """
seed = 5
controllers = ["mpc"]
[[family]]
name = "plain"
cases = 3
wires = [2, 4]
[[family]]
name = "off"
draws = "plain"
cases = 3
wires = [2, 4]
mismatch = 0.4
sensing = { position_noise_um = 0.5, latency_steps = 1 }
[[family]]
name = "other"
cases = 3
wires = [2, 4]
"""
    cases = {c.scenario["name"]: c.scenario for c in expand(load_spec(_spec(tmp_path, text)))}
    for i in range(3):
        plain, off, other = (cases[f"{f}-{i:04d}"] for f in ("plain", "off", "other"))
        assert plain["wires"] == off["wires"], "same starts, targets and wires"
        assert off["nominal"] and not plain["nominal"]
        assert Scenario.from_dict(off).sensing.latency_steps == 1 and "sensing" not in plain
        assert other["wires"] != plain["wires"]
    bad = text.replace("latency_steps = 1", "latency_steps = -1")
    with pytest.raises(SpecError, match="sensing.latency_steps"):
        expand(load_spec(_spec(tmp_path, bad)))


def test_wilson_interval():
    lo, hi = wilson(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    assert wilson(0, 5)[0] == 0.0 and wilson(5, 5)[1] == pytest.approx(1.0)


def _rows(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_sweep_on_a_local_cluster_records_every_case_errors_included_and_resumes(tmp_path, monkeypatch):
    spec, out = _spec(tmp_path), tmp_path / "out"
    rows = run_sweep(spec, out, workers=2, progress=False)
    ids = {c.id for c in expand(load_spec(spec))}
    assert {r["case"] for r in rows} == ids and len(rows) == len(ids), "one row per case"
    idle = [r for r in rows if r["controller"] == "zero"]
    assert idle and all(r["success"] == "False" and not r["error"] for r in idle), "zero volts move nothing"
    good = [r for r in rows if r["controller"] == "independent"]
    assert all(r["success"] == "True" and not r["error"] and float(r["steps_per_floor"]) >= 1 for r in good)
    assert all(float(r["floor_steps"]) > 0 for r in good)
    # a case's TOML reruns it alone, to the same result
    case = next(r for r in good if r["family"] == "tiny")
    res = subprocess.run([sys.executable, "-m", "twin.cli", "run", str(out / "cases" / f"{case['case']}.toml"),
                          "--in-process", "--json"], capture_output=True, text=True, env=ENV, timeout=120)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert str(json.loads(res.stdout.strip().splitlines()[-1])["steps"]) == case["steps"]
    # resume: nothing is redone; a row taken out is run again, alone
    before = (out / "results.csv").read_text()
    import distributed

    def no_cluster(*args, **kwargs):
        raise AssertionError("a cluster was started for nothing to do")

    with monkeypatch.context() as m:  # on the classes: whichever name they were imported by
        m.setattr(distributed.LocalCluster, "__init__", no_cluster)
        m.setattr(distributed.Client, "__init__", no_cluster)
        assert len(run_sweep(spec, out, workers=2, progress=False)) == len(ids)
    assert (out / "results.csv").read_text() == before
    kept = [r for r in _rows(out / "results.csv") if r["case"] != case["case"]]
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(kept)
    again = run_sweep(spec, out, workers=2, progress=False)
    assert sorted(r["case"] for r in again) == sorted(ids)
    assert next(r for r in again if r["case"] == case["case"])["steps"] == case["steps"]
    summary = {(s["controller"], s["family"], s["wires"]): s for s in summarise(again)}
    assert all(s["rate"] == 1.0 for k, s in summary.items() if k[0] == "independent")


def _wait_port(port: int, proc: subprocess.Popen, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read()
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            time.sleep(0.1)
    raise AssertionError(f"nothing listens on {port}")


def test_sweep_on_a_scheduler_and_a_worker_started_apart(tmp_path):
    port = free_port()
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    sched = subprocess.Popen(dask + ["--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
    worker = None
    try:
        _wait_port(port, sched)
        worker = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", f"tcp://127.0.0.1:{port}",
                                   "--nworkers", "1", "--nthreads", "1", "--no-dashboard", "--host", "127.0.0.1"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
        spec = _spec(tmp_path, 'scenarios = ["one-wire"]\ncontrollers = ["independent", "zero"]\n')
        res = subprocess.run([sys.executable, "-m", "twin.cli", "sweep", str(spec), "-o", str(tmp_path / "out"),
                              "--scheduler", f"tcp://127.0.0.1:{port}", "--time-limit", "60"],
                             capture_output=True, text=True, env=ENV, timeout=300)  # fmt: skip
        assert res.returncode == 0, res.stderr
        rows = {r["controller"]: r for r in _rows(tmp_path / "out" / "results.csv")}
        assert rows["independent"]["success"] == "True" and rows["zero"]["success"] == "False"
        assert "| independent | scenarios | 1 | 1 | 1 (100 %)" in res.stdout
    finally:
        for p in (worker, sched):
            if p is not None:
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()


def test_a_4x4_array_with_16_wires_builds_validates_and_the_mpc_steps():
    """No 2^16 corners on the way: the FMU builds and validates, and the MPC runs 20 steps."""
    from fmpy.validation import validate_fmu

    from plant_fmu.build import cached_fmu
    from twin.inprocess import run_in_process
    from twin.sweep import Family, family_scenario

    fam = Family(name="big", base="paper-mpc-4", rows=4, cols=4, wires=(16, 16), move_um=(40.0, 80.0), max_steps=20)
    scenario = Scenario.from_dict(family_scenario(fam, 0, seed=5))
    assert scenario.n_wires == 16 and scenario.n_electrodes == 16
    fmu = cached_fmu(scenario.structure)
    assert validate_fmu(str(fmu)) == []
    result = run_in_process(scenario, "mpc", fmu_path=fmu)
    assert result.summary.steps == 20 and not result.rejected
    start = result.states[0].reshape(3, 16)[:2]
    end = result.states[-1].reshape(3, 16)[:2]
    targets = scenario.targets_m().T
    assert np.mean(np.hypot(*(end - targets))) < np.mean(np.hypot(*(start - targets))), "the wires close in"


def test_a_sweep_refuses_an_unknown_controller_or_bad_settings_before_any_case(tmp_path):
    """A misspelt controller or a setting it refuses is the spec's error, with a did-you-mean, before
    a single case runs (it used to turn half a campaign into per-case errors, and exit 0)."""
    for entry, message in (('"mcp"', "unknown controller 'mcp'; did you mean 'mpc'?"),
                           ('{ name = "mpc", max_solve_time_s = -1 }', "controller.max_solve_time_s")):
        spec = _spec(tmp_path, SPEC.replace('"zero"]', f'"zero", {entry}]'))
        with pytest.raises(SpecError, match=re.escape(message)):
            run_sweep(spec, tmp_path / "out", workers=1, progress=False)
        assert not (tmp_path / "out" / "results.csv").exists(), "no case may run"
    res = subprocess.run([sys.executable, "-m", "twin.cli", "sweep", str(spec), "-o", str(tmp_path / "cli")],
                         capture_output=True, text=True, env=ENV, timeout=120)
    assert res.returncode == 2 and "max_solve_time_s" in res.stderr, res.stderr


SLOW_PLUGIN = '''
import time
import numpy as np
from controller_service.base import Command, Controller, Diagnostics

class SlowController(Controller):
    """Half a second a step, asleep: a case that outlasts its time limit without using the CPU."""
    name = "slow"
    def reset(self, scenario):
        self.m = scenario.device.rows * scenario.device.cols
    def step(self, observation):
        time.sleep(0.5)
        return Command(np.zeros(self.m), 1.0, Diagnostics(0.5, 0.0, "ok"))
'''


def _plugin_env(tmp_path: Path) -> dict:
    """ENV with an entry-point package declaring the slow controller on the path (Dask's worker
    processes inherit it)."""
    import os

    plugin = tmp_path / "plugin"
    (plugin / "nanowire_plugin_slow-0.1.dist-info").mkdir(parents=True)
    (plugin / "nanowire_plugin_slow.py").write_text(SLOW_PLUGIN)
    info = plugin / "nanowire_plugin_slow-0.1.dist-info"
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: nanowire-plugin-slow\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[nanowire_twin.controllers]\nslow = nanowire_plugin_slow:SlowController\n")
    return dict(ENV, PYTHONPATH=os.pathsep.join(p for p in (str(plugin), ENV.get("PYTHONPATH")) if p))


def test_a_case_over_its_time_limit_is_its_error_and_the_report_plots_every_column(tmp_path):
    """A case that runs out of time is a row with an error, not the sweep's end; the collisions and
    estimate columns are filled from real runs; `twin sweep report` plots the directory."""
    from test_bus import close_pair

    close_pair(tmp_path)  # two wires that meet within a few steps, 400 steps
    spec = _spec(tmp_path, """
seed = 1
time_limit_s = 30
scenarios = ["close-pair.toml"]
controllers = ["zero", { name = "two-stage", k = 300, estimator = "rls" }, "slow"]
""")
    out = tmp_path / "out"
    res = subprocess.run([sys.executable, "-m", "twin.cli", "sweep", str(spec), "-o", str(out), "--workers", "2"],
                         capture_output=True, text=True, env=_plugin_env(tmp_path), timeout=600)  # fmt: skip
    assert res.returncode == 0, res.stderr
    rows = {r["controller"].split("[")[0]: r for r in _rows(out / "results.csv")}
    assert sorted(rows) == ["slow", "two-stage", "zero"], list(rows)
    slow = rows["slow"]
    assert slow["error"].startswith("timeout: over the case's time limit of 30 s"), slow
    assert slow["success"] == "False" and 0 < int(slow["steps"]) < 400
    met = rows["zero"]
    assert not met["error"] and int(met["steps"]) == 400 and int(met["collisions"]) >= 1, met
    learnt = rows["two-stage"]
    assert not learnt["error"], learnt
    assert float(learnt["estimate_error_pct"]) >= 0 and float(learnt["estimate_error_300_pct"]) >= 0, learnt
    assert met["estimate_error_pct"] == "" and met["estimate_error_300_pct"] == "", "no estimator, no estimate"
    png = tmp_path / "report.png"
    rep = subprocess.run([sys.executable, "-m", "twin.cli", "sweep", "report", str(out), "-o", str(png)],
                         capture_output=True, text=True, env=ENV, timeout=120)  # fmt: skip
    assert rep.returncode == 0, rep.stderr
    from PIL import Image

    with Image.open(png) as im:
        assert im.format == "PNG" and im.size[0] > 400
