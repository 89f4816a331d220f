"""A recording made by the version before the field model was a scenario key (the superposed
field; its FMU without the later parameters) still resimulates bit for bit and plots with its own
field. ``tests/data/recording_before_the_field_model.mcap``: paper-mpc-4, 15 steps over the bus."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from nanowire_core.scenario import Scenario
from twin.recording import read_recording

OLD = Path(__file__).resolve().parent / "data" / "recording_before_the_field_model.mcap"


def test_an_old_recording_keeps_its_field_and_resimulates_on_its_own_fmu(tmp_path):
    rec = read_recording(OLD)
    assert "field" not in rec.scenario["device"]
    assert Scenario.from_recorded(rec.scenario).field_model() == "superposition"
    assert Scenario.from_dict(rec.scenario).field_model() == "array"  # a new file's default
    res = subprocess.run([sys.executable, "-m", "twin.cli", "replay", str(OLD), "--resimulate", "--json"],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["steps"] == 15 and out["identical"], out
    png = tmp_path / "old.png"
    res = subprocess.run([sys.executable, "-m", "twin.cli", "plot", str(OLD), "-o", str(png)],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    assert png.stat().st_size > 10_000
