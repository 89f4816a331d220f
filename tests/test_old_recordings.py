"""A recording made by the version before the field model was a scenario key (the superposed
field; its FMU without the later parameters) still resimulates bit for bit and plots with its own
field. ``tests/data/recording_before_the_field_model.mcap``: paper-mpc-4, 15 steps over the bus."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np

from nanowire_core.scenario import Scenario
from plant_fmu import coupling
from twin.plot import figure, load_run
from twin.recording import read_recording

OLD = Path(__file__).resolve().parent / "data" / "recording_before_the_field_model.mcap"


def test_an_old_recording_keeps_its_field_and_resimulates_on_its_own_fmu():
    rec = read_recording(OLD)
    assert "field" not in rec.scenario["device"]
    assert Scenario.from_recorded(rec.scenario).field_model() == "superposition"
    assert Scenario.from_dict(rec.scenario).field_model() == "array"  # a new file's default
    res = subprocess.run([sys.executable, "-m", "twin.cli", "replay", str(OLD), "--resimulate", "--json"],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["steps"] == 15 and out["identical"], out


def _field_directions(scenario: Scenario, field: str, X: np.ndarray, Y: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Unit vectors (2, points) of the field of voltages u under a given field model, at X, Y (um)."""
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    geometry = {**scenario.field_geometry(), "field": field}
    gain = ca.Function("gain", [x, y], [coupling.array_field_gain(x, y, **geometry)])
    G = np.asarray(gain.map(X.size)(X * 1e-6, Y * 1e-6)).reshape(2, X.size, -1)
    e = np.einsum("cpm,m->cp", G, u)
    return e / np.hypot(e[0], e[1])


def test_the_old_recordings_figure_holds_its_run_under_its_own_field():
    """The figure of the old file draws its own states, targets and voltages, and its field panel
    the superposed field it was made with, not the array field a new file would default to."""
    rec = read_recording(OLD)
    scenario = Scenario.from_recorded(rec.scenario)
    states = sorted(rec.states(), key=lambda s: s["step"])
    commands = sorted(rec.commands(), key=lambda c: c["step"])
    x = np.array([s["x_m"] for s in states]) * 1e6
    y = np.array([s["y_m"] for s in states]) * 1e6
    u = np.array([c["u_V"] for c in commands])
    targets = scenario.targets_m() * 1e6
    assert len(states) == 16 and u.shape == (15, 6)

    fig = figure(load_run(OLD))
    trajectories, voltages, field = fig.axes[0], fig.axes[2], fig.axes[3]
    drawn = [line for line in trajectories.get_lines() if line.get_label().startswith("wire ")]
    assert len(drawn) == x.shape[1] == 4
    for i, line in enumerate(drawn):
        assert np.array_equal(line.get_xdata(), x[:, i]) and np.array_equal(line.get_ydata(), y[:, i]), i
    marked = {(float(line.get_xdata()[0]), float(line.get_ydata()[0]))
              for line in trajectories.get_lines() if line.get_marker() == "o"}  # fmt: skip
    assert marked == {(float(tx), float(ty)) for tx, ty in targets}
    (image,) = voltages.get_images()
    assert np.array_equal(np.asarray(image.get_array()), u.T)
    assert "paper-mpc-4" in fig._suptitle.get_text() and f"after {rec.summary['steps']} steps" in fig._suptitle.get_text()

    # the snapshot's step is mid-run by default: its arrows are that command's field directions
    step = commands[len(commands) // 2]["step"]
    assert f"step {step}" in field.get_title()
    (quiver,) = [c for c in field.collections if hasattr(c, "U")]
    X, Y = np.asarray(quiver.X, dtype=float), np.asarray(quiver.Y, dtype=float)
    arrows = np.vstack([np.asarray(quiver.U, dtype=float).ravel(), np.asarray(quiver.V, dtype=float).ravel()])
    own = _field_directions(scenario, "superposition", X, Y, u[step])
    assert np.allclose(arrows, own, atol=1e-9)
    # the control: the array field points elsewhere at many of these points, so the check can fail
    other = _field_directions(scenario, "array", X, Y, u[step])
    assert np.mean(np.hypot(*(arrows - other)) > 0.05) > 0.1
