"""The controller registry (built-ins and entry points) and the command line's contract."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from controller_service import registry
from controller_service.base import Controller

PLUGIN = '''
import numpy as np
from controller_service.base import Command, Controller, Diagnostics

class DemoController(Controller):
    """Pushes with electrode 1 only: a third-party controller for the tests."""
    name = "demo"
    def reset(self, scenario):
        self.m = scenario.device.rows * scenario.device.cols
    def step(self, observation):
        u = np.zeros(self.m); u[0] = 42.0
        return Command(u, 1.0, Diagnostics(0.001, 1.0, "ok"))
'''


@pytest.fixture
def plugin_dir(tmp_path, monkeypatch) -> Path:
    (tmp_path / "nanowire_plugin_demo.py").write_text(PLUGIN)
    info = tmp_path / "nanowire_plugin_demo-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: nanowire-plugin-demo\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[nanowire_twin.controllers]\ndemo = nanowire_plugin_demo:DemoController\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


def test_builtins_are_registered():
    names = registry.available()
    for name in ("zero", "two-stage", "mpc", "independent"):
        assert name in names
        assert issubclass(registry.controller_class(name), Controller)
        assert registry.controller_class(name).name == name


def test_entry_point_controller_is_found(plugin_dir):
    assert "demo" in registry.available()
    ctrl = registry.create("demo")
    assert type(ctrl).__name__ == "DemoController"


def test_unknown_controller_names_the_available_ones():
    with pytest.raises(registry.UnknownControllerError, match="available: zero, two-stage"):
        registry.create("nope")


def _twin(*args, env=None):
    return subprocess.run([sys.executable, "-m", "twin.cli", *args], capture_output=True, text=True, timeout=120,
                          env=env or os.environ)  # fmt: skip


def test_third_party_controller_runs_with_dash_dash_controller(plugin_dir):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(plugin_dir), os.environ.get("PYTHONPATH", "")]))
    res = _twin("run", "one-wire", "--in-process", "--controller", "demo", "--max-steps", "5", "--json", env=env)
    assert res.returncode == 0, res.stderr
    d = json.loads(res.stdout)
    assert d["controller"] == "demo" and d["steps"] == 5
    assert d["solve_ms"]["median"] == pytest.approx(1.0)


def test_in_process_json_summary_has_the_documented_keys():
    res = _twin("run", "one-wire", "--in-process", "--controller", "independent", "--json")
    assert res.returncode == 0, res.stderr
    d = json.loads(res.stdout)
    assert set(d) == {"scenario", "controller", "steps", "success", "final_error_um", "max_final_error_um",
                      "sim_time_s", "wall_s", "solve_ms"}  # fmt: skip
    assert set(d["solve_ms"]) == {"median", "p95", "max"}
    assert d["success"] is True and len(d["final_error_um"]) == 1 and d["max_final_error_um"] <= 5.0
    assert d["sim_time_s"] == pytest.approx(d["steps"] * 0.1)


def test_bad_scenario_and_arguments_exit_with_2(tmp_path):
    broken = tmp_path / "broken.toml"
    from nanowire_core.scenario import SCENARIO_DIR

    text = (SCENARIO_DIR / "one-wire.toml").read_text()
    assert "rows = 2" in text
    broken.write_text(text.replace("rows = 2", 'rows = "two"'))
    res = _twin("run", str(broken), "--in-process")
    assert res.returncode == 2 and "device.rows" in res.stderr and str(broken) in res.stderr
    res = _twin("run", "no-such-scenario")
    assert res.returncode == 2 and "bundled scenarios" in res.stderr
    res = _twin("run", "one-wire", "--controller", "nope")
    assert res.returncode == 2 and "unknown controller 'nope'" in res.stderr
    res = _twin("run", "--bogus-flag")
    assert res.returncode == 2


def test_scenarios_lists_every_bundled_scenario():
    from nanowire_core.scenario import bundled_names

    res = _twin("scenarios")
    assert res.returncode == 0
    lines = res.stdout.strip().splitlines()
    assert [line.split()[0] for line in lines] == bundled_names()


def test_build_fmu_writes_valid_fmi3_and_fmi2(tmp_path):
    from fmpy.validation import validate_fmu

    for fmi in ("3", "2"):
        out = tmp_path / f"plant{fmi}.fmu"
        res = _twin("build-fmu", "one-wire", "-o", str(out), "--fmi", fmi)
        assert res.returncode == 0, res.stderr
        assert validate_fmu(str(out)) == []
        from fmpy import read_model_description

        md = read_model_description(str(out))
        assert md.fmiVersion == f"{fmi}.0" and md.coSimulation.modelIdentifier == "NanowirePlant_r2c3w1"


@pytest.mark.parametrize("controller, key", [("two-stage", "estimator"), ("mpc", "horizn")])
def test_a_bad_controller_setting_is_exit_2_naming_the_file_and_key(tmp_path, controller, key):
    from nanowire_core.scenario import load_scenario

    scenario = load_scenario("paper-two-stage-3-k800" if controller == "two-stage" else "paper-mpc-4")
    bad = tmp_path / "bad.toml"
    bad.write_text(scenario.with_changes(controller={"name": controller, key: "x"}).to_toml())
    for mode in (["--in-process"], ["--no-record"]):
        res = _twin("run", str(bad), *mode)
        assert res.returncode == 2, (mode, res.returncode, res.stderr[-2000:])
        assert f"{bad}: controller.{key}" in res.stderr and "Traceback" not in res.stderr, res.stderr[-2000:]


def test_json_output_is_nothing_but_json(tmp_path):
    """qpOASES prints a licence banner from C when a solver is built: it must not reach stdout."""
    res = _twin("run", "paper-two-stage-3-k800", "--in-process", "--json", "--max-steps", "5")
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads(res.stdout)["controller"] == "two-stage", res.stdout[:500]
    rec = tmp_path / "run.mcap"
    res = _twin("run", "paper-two-stage-3-k800", "--json", "--max-steps", "5", "--record", str(rec))
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads(res.stdout)["steps"] == 5, res.stdout[:500]
    for args in (("info", str(rec), "--json"), ("replay", str(rec), "--resimulate", "--json")):
        res = _twin(*args)
        assert res.returncode == 0, (args, res.stderr[-2000:])
        json.loads(res.stdout)


def test_record_refuses_an_existing_file_unless_forced(tmp_path):
    rec = tmp_path / "run.mcap"
    rec.write_bytes(b"an earlier run")
    for cmd in (("run", "one-wire", "--controller", "independent", "--max-steps", "3"),
                ("serve", "one-wire", "--max-steps", "3")):  # fmt: skip
        res = _twin(*cmd, "--record", str(rec))
        assert res.returncode == 2 and "pass --force" in res.stderr and str(rec) in res.stderr, res.stderr[-2000:]
        assert rec.read_bytes() == b"an earlier run"
    res = _twin("run", "one-wire", "--controller", "independent", "--max-steps", "3", "--record", str(rec), "--force")
    assert res.returncode == 0, res.stderr[-2000:]
    assert rec.read_bytes()[:8] == b"\x89MCAP0\r\n"


def test_build_fmu_copies_the_cached_build(tmp_path):
    first, second = tmp_path / "a.fmu", tmp_path / "b.fmu"
    for out in (first, second):
        res = _twin("build-fmu", "one-wire", "-o", str(out))
        assert res.returncode == 0 and "from the cache" in res.stdout, res.stdout + res.stderr
    assert first.read_bytes() == second.read_bytes()
