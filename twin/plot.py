"""Plot a recording like the paper's Figs. 4-8: layout and trajectories, errors, voltages, field;
and a film of the run (``animate_recording``).

Wires move tens of micrometres on a chip over a millimetre wide: the trajectory panel and the film
are framed on the motion (``motion_frame``: starts, targets with their tolerance rings and paths,
with a margin), and the whole chip is an inset with that frame outlined.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np
from tqdm import tqdm

from plant_fmu import coupling
from controller_service.estimation import ESTIMATED
from twin.recording import read_recording

FILM_FORMATS = (".gif", ".mp4")
FIGURE_SUFFIX = ".png"  # the figure's default file: the recording's name with this suffix, beside it
ROD_UM = 25.0  # half the length of a wire as drawn (film and field snapshot)


class RecordingError(ValueError):
    """The recording cannot be plotted; the message names the recording and what is missing."""


@dataclass
class Run:
    """What a plot reads from a recording, as arrays (um, rad, V)."""

    scenario: object
    summary: dict
    steps: np.ndarray  # (k,) state steps
    x: np.ndarray  # (k, n)
    y: np.ndarray
    theta: np.ndarray
    command_steps: np.ndarray  # (c,)
    u: np.ndarray  # (c, m)
    measured: bool = False  # the States were a camera's: x, y, theta are the recorded truth
    estimate_steps: np.ndarray | None = None  # (e,) steps with an estimator's diagnostics
    estimates: np.ndarray | None = None  # (e, 4, n): zeta_par, zeta_perp, epsilon, kappa
    estimate_std: np.ndarray | None = None  # (e, 4, n)


def load_run(path) -> Run:
    """A recording's scenario, states and commands; RecordingError saying what is wrong with it."""
    from nanowire_core.scenario import Scenario, ScenarioError

    try:
        rec = read_recording(path)
    except Exception as exc:  # noqa: BLE001 - any reader failure is this recording's problem
        raise RecordingError(f"{path}: cannot read the recording: {exc}") from None
    hint = "" if rec.complete else " (the recording is truncated: 'twin recover' writes what it holds)"
    if not rec.scenario:
        raise RecordingError(f"{path}: the recording holds no scenario, so its device is unknown{hint}")
    try:
        scenario = Scenario.from_recorded(rec.scenario, source=f"{path} (its scenario)")
    except ScenarioError as exc:
        raise RecordingError(f"{path}: the recording's scenario is not valid: {exc}{hint}") from None
    n, m = scenario.n_wires, scenario.n_electrodes
    try:
        truths = rec.truths()
        states = sorted(truths or rec.states(), key=lambda s: s["step"])
        if not states:
            raise RecordingError(f"{path}: no states recorded; nothing to plot{hint}")
        commands = sorted(rec.commands(), key=lambda c: c["step"])
        run = Run(
            scenario=scenario,
            summary=rec.summary or {},
            steps=np.array([s["step"] for s in states], dtype=int),
            x=np.array([s["x_m"] for s in states], dtype=float).reshape(-1, n) * 1e6,
            y=np.array([s["y_m"] for s in states], dtype=float).reshape(-1, n) * 1e6,
            theta=np.array([s["theta_rad"] for s in states], dtype=float).reshape(-1, n),
            command_steps=np.array([c["step"] for c in commands], dtype=int),
            u=np.array([c["u_V"] for c in commands], dtype=float).reshape(-1, m),
            measured=bool(truths),
        )
        est = sorted((d for d in rec.diagnostics() if isinstance(d.get("estimate"), dict)), key=lambda d: d["step"])
        if est:
            run.estimate_steps = np.array([d["step"] for d in est], dtype=int)
            run.estimates = np.array([[d["estimate"][k] for k in ESTIMATED] for d in est], dtype=float).reshape(-1, 4, n)
            run.estimate_std = np.array([[d["estimate"][f"{k}_std"] for k in ESTIMATED] for d in est],
                                        dtype=float).reshape(-1, 4, n)  # fmt: skip
    except RecordingError:
        raise
    except (ValueError, KeyError, IndexError, TypeError) as exc:  # messages that do not fit its scenario
        raise RecordingError(f"{path}: the recording's states or commands do not fit its scenario "
                             f"({n} wires, {m} electrodes): {exc}") from None  # fmt: skip
    return run


def _field_function(scenario) -> ca.Function:
    """Array field per unit voltage at a point, from the physics (the snapshot panel)."""
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    return ca.Function("gain", [x, y], [coupling.array_field_gain(x, y, **scenario.field_geometry())])


def default_figure_path(recording) -> Path:
    """Where the figure goes without -o: beside the recording, under its name."""
    return Path(recording).with_suffix(FIGURE_SUFFIX)


def check_film_path(output) -> Path:
    """A film's file, refused before anything is drawn when its format cannot be written."""
    output = Path(output)
    if output.suffix.lower() not in FILM_FORMATS:
        raise RecordingError(f"{output}: a film is written as {' or '.join(FILM_FORMATS)}")
    return output


def motion_frame(run: Run, extra_um: float = 0.0) -> tuple[tuple[float, float], tuple[float, float]]:
    """x and y limits (um) holding every start, path point and target with its tolerance ring (and
    extra_um around the paths, e.g. a drawn rod), with a margin that keeps the rings clear of the edge."""
    tol = float(run.scenario.run.tolerance_um)
    targets = run.scenario.targets_m() * 1e6
    lo = np.array([np.nanmin(run.x) - extra_um, np.nanmin(run.y) - extra_um])
    hi = np.array([np.nanmax(run.x) + extra_um, np.nanmax(run.y) + extra_um])
    lo, hi = np.minimum(lo, targets.min(axis=0) - tol), np.maximum(hi, targets.max(axis=0) + tol)
    margin = max(tol, 0.08 * float(np.max(hi - lo)))
    return (float(lo[0] - margin), float(hi[0] + margin)), (float(lo[1] - margin), float(hi[1] + margin))


def _frame_on_motion(ax, run: Run, extra_um: float = 0.0) -> tuple:
    (x0, x1), (y0, y1) = frame = motion_frame(run, extra_um)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    return frame


def _chip_inset(ax, run: Run, frame, colors) -> None:
    """The whole chip beside the panel, the paths on it and the panel's frame outlined."""
    from matplotlib.patches import Rectangle

    inset = ax.inset_axes([1.02, 0.0, 0.42, 0.42])
    _draw_chip(inset, run.scenario, labels=False)
    for i in range(run.x.shape[1]):
        inset.plot(run.x[:, i], run.y[:, i], "-", color=colors[i], lw=0.8)
    (x0, x1), (y0, y1) = frame
    inset.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, color="k", lw=1.0, zorder=5))
    inset.set_xlabel("")
    inset.set_ylabel("")
    inset.tick_params(labelsize=6)
    inset.set_title("the whole chip; box: the panel", fontsize=7)


def _snapshot_step(run: Run, step: int | None) -> int:
    """The field snapshot's step: mid-run by default; a given one must have a recorded command."""
    if run.command_steps.size == 0:
        raise RecordingError("the recording holds no commands: there is no field to show")
    if step is None:
        return int(run.command_steps[run.command_steps.size // 2])
    if step not in set(run.command_steps.tolist()):
        raise RecordingError(f"--step {step}: the recording has commands for steps "
                             f"{run.command_steps[0]}..{run.command_steps[-1]}")  # fmt: skip
    return step


def _draw_chip(ax, scenario, dc_fill: bool = True, labels: bool = True) -> None:
    """The electrodes, and the whole chip as the axes' limits."""
    from matplotlib.patches import Circle, Rectangle

    d = scenario.device
    for j, (cx, cy) in enumerate(d.electrode_centres_um()):
        ax.add_patch(Circle((cx, cy), d.electrode_radius_um, facecolor="#f2d492" if dc_fill else "none",
                            edgecolor="#b08930", alpha=0.6 if dc_fill else 1.0, zorder=0))  # fmt: skip
        if labels:
            ax.annotate(f"{j + 1}", (cx, cy), ha="center", va="center", fontsize=7, color="#8a6a20", zorder=0)
    for k, (x, y, w, h) in enumerate(d.ac_electrodes_um()):
        if d.ac_electrodes:  # conductors of the DC field, disks as the model has them
            ax.add_patch(Circle((x + w / 2, y + h / 2), w / 2, facecolor="#c9d6ea", edgecolor="#5b7bb0", zorder=0))
        else:
            ax.add_patch(Rectangle((x, y), w, h, facecolor="#c9d6ea", edgecolor="#5b7bb0", zorder=0))
        if labels:
            ax.annotate(f"AC{k + 1}", (x + w / 2, y + h / 2), ha="center", va="center", fontsize=7,
                        color="#2d4d80")  # fmt: skip
    x0, y0, w, h = np.array(d.ac_electrodes_um()).T
    ax.set_xlim(float(np.min(x0)) - 20, float(np.max(x0 + w)) + 20)
    ax.set_ylim(float(np.min(y0)) - 20, float(np.max(y0 + h)) + 20)
    ax.set_aspect("equal")
    ax.set_xlabel("x (um)")
    ax.set_ylabel("y (um)")


def _title(run: Run) -> str:
    s, sc = run.summary, run.scenario
    if not s:
        return f"{sc.name}: no summary recorded (the run did not finish), {int(run.steps[-1])} steps recorded"
    result = "all wires within tolerance" if s.get("success") else "not reached"
    return (f"{sc.name}, controller {s.get('controller', '?')}: {result} after {s.get('steps', '?')} steps, "
            f"max final error {s.get('max_final_error_um', float('nan')):.2f} um")  # fmt: skip


def plot_recording(path, output=None, snapshot_step: int | None = None) -> Path:
    """Layout and trajectories, position errors, voltages (electrode x step) and a field snapshot,
    written to output (default: beside the recording, ``default_figure_path``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = figure(load_run(path), snapshot_step)
    output = Path(output) if output is not None else default_figure_path(path)
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output, dpi=110)
    plt.close(fig)
    return output


def figure(run: Run, snapshot_step: int | None = None):
    """The figure of a run; its first axes are the trajectory panel, framed on the motion."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    scenario, d = run.scenario, run.scenario.device
    k = _snapshot_step(run, snapshot_step) if run.command_steps.size or snapshot_step is not None else None
    targets = scenario.targets_m() * 1e6
    n, ub = scenario.n_wires, d.u_bound_V
    colors = plt.cm.tab10(np.arange(n) % 10)

    rows = 3 if run.estimates is not None else 2
    fig, axes = plt.subplots(rows, 2, figsize=(15, 5 * rows), gridspec_kw={"width_ratios": [1.15, 1]})
    ax = axes[0, 0]
    _draw_chip(ax, scenario)
    for i in range(n):
        ax.plot(run.x[:, i], run.y[:, i], "-", color=colors[i], lw=1.2, label=f"wire {i + 1}")
        ax.plot(run.x[0, i], run.y[0, i], "*", color=colors[i], ms=12)
        ax.plot(targets[i, 0], targets[i, 1], "o", mfc="none", color=colors[i], ms=10, mew=1.5)
        ax.add_patch(Circle(tuple(targets[i]), scenario.run.tolerance_um, fill=False, ls=":", color=colors[i]))
    _chip_inset(ax, run, _frame_on_motion(ax, run), colors)
    ax.set_title("trajectories (* start, o target, dotted: tolerance), framed on the motion"
                 + ("\nthe plant's true poses (the controllers saw a camera's)" if run.measured else ""))
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0)

    ax = axes[0, 1]
    err = np.hypot(run.x - targets[:, 0], run.y - targets[:, 1])
    for i in range(n):
        ax.plot(run.steps, err[:, i], color=colors[i], label=f"wire {i + 1}")
    ax.axhline(scenario.run.tolerance_um, color="k", ls="--", lw=0.8, label="tolerance")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("distance to target (um)")
    ax.set_title("position error")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0)

    ax = axes[1, 0]
    if run.u.size:
        lo, hi = run.command_steps[0], run.command_steps[-1]
        im = ax.imshow(run.u.T, aspect="auto", interpolation="nearest", cmap="RdBu_r", vmin=-ub, vmax=ub,
                       extent=(lo - 0.5, hi + 0.5, run.u.shape[1] + 0.5, 0.5))  # fmt: skip
        fig.colorbar(im, ax=ax, label="voltage (V)", pad=0.01)
        ax.set_yticks(np.arange(1, run.u.shape[1] + 1))
        if k is not None:
            ax.axvline(k, color="k", lw=0.8, ls=":")
        ax.set_title(f"electrode voltages (bound +-{ub:g} V); dotted: the field snapshot's step")
    else:
        ax.set_title("no commands recorded")
    ax.set_xlabel("step")
    ax.set_ylabel("DC electrode")

    ax = axes[1, 1]
    if k is not None:
        gain = _field_function(scenario)
        u = run.u[int(np.searchsorted(run.command_steps, k))]
        gx = np.linspace(-0.5 * d.pitch_um, (d.cols - 0.5) * d.pitch_um, 25)
        gy = np.linspace(-0.5 * d.pitch_um, (d.rows - 0.5) * d.pitch_um, 15)
        X, Y = np.meshgrid(gx, gy)
        G = np.asarray(gain.map(X.size)(X.ravel() * 1e-6, Y.ravel() * 1e-6)).reshape(2, X.size, -1)
        e = np.einsum("cpm,m->cp", G, u).reshape(2, *X.shape)
        mag = np.hypot(e[0], e[1]) + 1e-30
        q = ax.quiver(X, Y, e[0] / mag, e[1] / mag, np.log10(mag), cmap="viridis", scale=40, width=0.003)
        fig.colorbar(q, ax=ax, label="log10 |E| (V/m)", pad=0.01)
        row = min(int(np.searchsorted(run.steps, k)), run.steps.size - 1)
        for i in range(n):
            cx, cy, t = run.x[row, i], run.y[row, i], run.theta[row, i]
            L = ROD_UM
            ax.plot([cx - L * np.cos(t), cx + L * np.cos(t)], [cy - L * np.sin(t), cy + L * np.sin(t)],
                    color=colors[i], lw=3)  # fmt: skip
        _draw_chip(ax, scenario, dc_fill=False)
        ax.set_title(f"field direction at step {k} (arrows) and wire headings (bars)")
    else:
        ax.set_title("no command to show the field of")

    if run.estimates is not None:
        _plot_estimates(axes[2], run, colors)

    fig.suptitle(_title(run))
    fig.tight_layout()
    return fig


def _plot_estimates(axes, run: Run, colors) -> None:
    """Each estimate over its true value (the scenario's wires), with one standard deviation."""
    true = run.scenario.plant_parameters()
    truth = np.vstack([true[k] for k in ESTIMATED])  # (4, n)
    for ax, params in zip(axes, ((0, 1), (2, 3))):
        for p, style in zip(params, ("-", "--")):
            ratio = run.estimates[:, p, :] / truth[p]
            band = run.estimate_std[:, p, :] / truth[p]
            for i in range(ratio.shape[1]):
                ax.plot(run.estimate_steps, ratio[:, i], style, color=colors[i], lw=1.1,
                        label=f"wire {i + 1}" if p == params[0] else None)  # fmt: skip
                ax.fill_between(run.estimate_steps, ratio[:, i] - band[:, i], ratio[:, i] + band[:, i],
                                color=colors[i], alpha=0.12, lw=0)  # fmt: skip
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_ylim(0.5, 1.5)
        ax.set_xlabel("step")
        ax.set_ylabel("estimate / true value")
        names = [ESTIMATED[p] for p in params]
        ax.set_title(f"estimates: {names[0]} (solid), {names[1]} (dashed); band: one standard deviation")
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0)


def animate_recording(path, output, fps: int = 20, max_frames: int = 400, trail_steps: int = 200,
                      progress: bool = False) -> Path:  # fmt: skip
    """A film of the run, framed on the motion: wires as rods with fading trails, targets with their
    tolerance; GIF (Pillow) or MP4 (ffmpeg, from imageio-ffmpeg); a bar of frames drawn on stderr."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FFMpegWriter, FuncAnimation, PillowWriter
    from matplotlib.patches import Circle

    output = check_film_path(output)
    if output.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg
        except ImportError:
            raise RecordingError("an MP4 needs ffmpeg: pip install imageio-ffmpeg (or write a .gif)") from None
        matplotlib.rcParams["animation.ffmpeg_path"] = imageio_ffmpeg.get_ffmpeg_exe()
    run = load_run(path)
    scenario = run.scenario
    n = scenario.n_wires
    targets = scenario.targets_m() * 1e6
    colors = plt.cm.tab10(np.arange(n) % 10)
    frames = np.unique(np.linspace(0, run.steps.size - 1, min(max_frames, run.steps.size)).astype(int))

    fig, ax = plt.subplots(figsize=(8, 6))
    _draw_chip(ax, scenario)
    _frame_on_motion(ax, run, extra_um=ROD_UM)
    for i in range(n):
        ax.add_patch(Circle(tuple(targets[i]), scenario.run.tolerance_um, fill=False, ls=":", color=colors[i]))
        ax.plot(targets[i, 0], targets[i, 1], "o", mfc="none", color=colors[i], ms=8)
    trails = [ax.plot([], [], "-", color=colors[i], lw=1, alpha=0.5)[0] for i in range(n)]
    rods = [ax.plot([], [], "-", color=colors[i], lw=4, solid_capstyle="round")[0] for i in range(n)]
    label = ax.set_title("")
    L = ROD_UM

    def draw(f):
        lo = max(0, f - trail_steps)
        for i in range(n):
            trails[i].set_data(run.x[lo : f + 1, i], run.y[lo : f + 1, i])
            c, s = np.cos(run.theta[f, i]), np.sin(run.theta[f, i])
            rods[i].set_data([run.x[f, i] - L * c, run.x[f, i] + L * c], [run.y[f, i] - L * s, run.y[f, i] + L * s])
        label.set_text(f"{scenario.name}: step {int(run.steps[f])}, t = {run.steps[f] * scenario.run.dt_s:.1f} s")
        return [*trails, *rods, label]

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    writer = PillowWriter(fps=fps) if output.suffix.lower() == ".gif" else FFMpegWriter(fps=fps)
    output.parent.mkdir(parents=True, exist_ok=True)
    with tqdm(total=len(frames), unit="frame", desc=f"film {output.name}", disable=not progress, leave=False) as bar:
        anim.save(str(output), writer=writer, dpi=80, progress_callback=lambda i, total: bar.update(1))
    plt.close(fig)
    return output
