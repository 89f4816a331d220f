"""`twin plot`: the figure, the film, and what a broken recording or a bad --step says."""

from __future__ import annotations

import subprocess
import sys

import pytest

from twin.plot import RecordingError, _snapshot_step, load_run


def _twin(*args):
    return subprocess.run([sys.executable, "-m", "twin.cli", *args], capture_output=True, text=True, timeout=180)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("plot") / "run.mcap"
    res = _twin("run", "paper-mpc-4", "--max-steps", "40", "--record", str(path), "--json")
    assert res.returncode == 0, res.stderr[-2000:]
    return path


def test_figure_and_film_are_written(recording, tmp_path):
    from PIL import Image

    png, gif = tmp_path / "run.png", tmp_path / "run.gif"
    res = _twin("plot", str(recording), "-o", str(png), "--animate", str(gif))
    assert res.returncode == 0, res.stderr[-2000:]
    with Image.open(png) as im:
        assert im.size[0] >= 1200 and im.size[1] >= 800
    with Image.open(gif) as im:
        assert im.n_frames == 41, "one frame per recorded state (40 steps and the start)"


def test_the_field_snapshot_defaults_to_mid_run_and_a_step_beyond_the_run_is_refused(recording, tmp_path):
    run = load_run(recording)
    assert _snapshot_step(run, None) == 20
    assert _snapshot_step(run, 3) == 3
    with pytest.raises(RecordingError, match=r"steps 0\.\.39"):
        _snapshot_step(run, 40)
    res = _twin("plot", str(recording), "-o", str(tmp_path / "x.png"), "--step", "500")
    assert res.returncode == 2 and "--step 500" in res.stderr and not (tmp_path / "x.png").exists()


def test_a_broken_recording_is_described_as_a_recording(recording, tmp_path):
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(recording.read_bytes()[:20000])
    res = _twin("plot", str(truncated), "-o", str(tmp_path / "t.png"))
    assert res.returncode == 2, res.stderr
    assert str(truncated) in res.stderr and "recording" in res.stderr and "Traceback" not in res.stderr
    assert "add name" not in res.stderr, "no scenario-file advice for a recording"
    res = _twin("plot", str(recording), "--animate", str(tmp_path / "film.avi"))
    assert res.returncode == 2 and ".gif or .mp4" in res.stderr


def test_the_figure_holds_the_recorded_run(recording):
    """Each panel draws the recording's own numbers: trajectories, errors, voltages and the result."""
    import numpy as np

    from nanowire_core.scenario import Scenario
    from twin.plot import figure
    from twin.recording import read_recording

    rec = read_recording(recording)
    states = sorted(rec.states(), key=lambda s: s["step"])
    commands = sorted(rec.commands(), key=lambda c: c["step"])
    x = np.array([s["x_m"] for s in states]) * 1e6
    y = np.array([s["y_m"] for s in states]) * 1e6
    targets = Scenario.from_dict(rec.scenario).targets_m() * 1e6
    fig = figure(load_run(recording))
    trajectories, errors, voltages = fig.axes[0], fig.axes[1], fig.axes[2]
    drawn = [line for line in trajectories.get_lines() if line.get_label().startswith("wire ")]
    assert len(drawn) == x.shape[1] == 4
    for i, line in enumerate(drawn):
        assert np.array_equal(line.get_xdata(), x[:, i]) and np.array_equal(line.get_ydata(), y[:, i]), i
    curves = [line for line in errors.get_lines() if line.get_label().startswith("wire ")]
    for i, line in enumerate(curves):
        assert np.array_equal(line.get_xdata(), [s["step"] for s in states])
        assert np.allclose(line.get_ydata(), np.hypot(x[:, i] - targets[i, 0], y[:, i] - targets[i, 1]))
    (image,) = voltages.get_images()
    assert np.array_equal(np.asarray(image.get_array()), np.array([c["u_V"] for c in commands]).T)
    s = rec.summary
    title = fig._suptitle.get_text()
    assert f"controller {s['controller']}" in title and f"after {s['steps']} steps" in title
    assert f"{s['max_final_error_um']:.2f} um" in title and rec.scenario["name"] in title
