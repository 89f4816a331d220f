"""`twin plot` as a new user runs it: without -o the figure goes beside the recording; the
trajectory panel is framed on the wires' motion (not the whole chip, on which 60 um moves are
specks), with every start, target, tolerance ring and path point inside; the film shows progress."""

from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pytest

from twin.plot import figure, load_run, motion_frame


def _twin(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "twin.cli", *args], capture_output=True, text=True, timeout=300,
                          cwd=cwd)  # fmt: skip


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("plot") / "run.mcap"
    res = _twin("run", "paper-mpc-4", "--controller", "independent", "--max-steps", "40", "--record", str(path),
                "--json")  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    return path


def _motion_box(run):
    """Every start, path point and target with its tolerance ring: (x0, x1), (y0, y1)."""
    tol = run.scenario.run.tolerance_um
    t = run.scenario.targets_m() * 1e6
    x = np.concatenate([run.x.ravel(), t[:, 0] - tol, t[:, 0] + tol])
    y = np.concatenate([run.y.ravel(), t[:, 1] - tol, t[:, 1] + tol])
    return (x.min(), x.max()), (y.min(), y.max())


def test_the_frame_holds_the_motion_and_is_not_much_larger(recording):
    run = load_run(recording)
    tol = run.scenario.run.tolerance_um
    (fx0, fx1), (fy0, fy1) = motion_frame(run)
    (bx0, bx1), (by0, by1) = _motion_box(run)
    # every point and ring inside, with at least the tolerance between the rings and the edge
    assert fx0 <= bx0 - tol and fx1 >= bx1 + tol and fy0 <= by0 - tol and fy1 >= by1 + tol
    # and no more than a tenth of the motion's extent (or the tolerance) beyond it on any side
    slack = max(tol, 0.1 * max(bx1 - bx0, by1 - by0))
    assert max(bx0 - fx0, fx1 - bx1, by0 - fy0, fy1 - by1) <= slack + 1e-9
    chip_x0, chip_x1 = figure_chip_width(run)
    assert fx1 - fx0 < 0.5 * (chip_x1 - chip_x0), "framed on the motion, not on the chip"


def figure_chip_width(run):
    x0, _, w, _ = np.array(run.scenario.device.ac_electrodes_um()).T
    return float(np.min(x0)), float(np.max(x0 + w))


def test_a_small_move_keeps_its_tolerance_rings_visible(recording):
    run = load_run(recording)
    t = run.scenario.targets_m() * 1e6
    run.x = np.linspace(t[:, 0] - 3.0, t[:, 0], 10)  # wires within 3 um of their targets
    run.y = np.tile(t[:, 1], (10, 1))
    tol = run.scenario.run.tolerance_um
    _, (fy0, fy1) = motion_frame(run)
    assert fy0 <= t[:, 1].min() - 2 * tol and fy1 >= t[:, 1].max() + 2 * tol
    single = load_run(recording)
    single.x, single.y = run.x[:, :1], run.y[:, :1]
    single.scenario = single.scenario.with_changes(wires=single.scenario.to_dict()["wires"][:1])
    (sx0, sx1), (sy0, sy1) = motion_frame(single)
    assert 2 * tol < sx1 - sx0 < 8 * tol + 3.0 and 2 * tol < sy1 - sy0 < 8 * tol, "a ring fills the panel"


def test_the_figure_is_framed_on_the_motion_with_the_chip_as_an_inset(recording):
    import matplotlib.pyplot as plt

    run = load_run(recording)
    fig = figure(run)
    try:
        panel = fig.axes[0]
        frame = motion_frame(run)
        assert np.allclose(panel.get_xlim(), frame[0]) and np.allclose(panel.get_ylim(), frame[1])
        (inset,) = panel.child_axes
        x0, x1 = figure_chip_width(run)
        assert inset.get_xlim()[0] <= x0 and inset.get_xlim()[1] >= x1, "the inset shows the whole chip"
    finally:
        plt.close(fig)


def test_without_o_the_figure_is_written_beside_the_recording(recording, tmp_path):
    rec = tmp_path / "mine.mcap"
    shutil.copyfile(recording, rec)
    res = _twin("plot", str(rec), cwd=tmp_path.parent)
    assert res.returncode == 0, res.stderr[-2000:]
    assert (tmp_path / "mine.png").stat().st_size > 10_000
    assert str(tmp_path / "mine.png") in res.stdout and "beside the recording" in res.stdout
    res = _twin("plot", str(rec), "--animate", str(tmp_path / "film.avi"))
    assert res.returncode == 2 and ".gif or .mp4" in res.stderr


def test_the_film_shows_its_progress_on_stderr(recording, tmp_path, capfd):
    from twin.plot import animate_recording

    animate_recording(recording, tmp_path / "film.gif", max_frames=12, progress=True)
    err = capfd.readouterr().err
    assert "film film.gif" in err and "/12" in err and "frame" in err, err
