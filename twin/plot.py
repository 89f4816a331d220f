"""Plot a recording like the paper's Figs. 4-8: layout and trajectories, errors, voltages, field."""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np

from plant_fmu import physics
from twin.recording import read_recording


def _field_function(scenario) -> ca.Function:
    """Array field per unit voltage at a point, from the physics (used for the snapshot panel)."""
    d = scenario.device
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    gain = physics.field_gain(x, y, d.rows, d.cols, d.pitch_um * 1e-6, d.electrode_radius_um * 1e-6, d.height_um * 1e-6)
    return ca.Function("gain", [x, y], [gain])


def plot_recording(path, output, snapshot_step: int | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    from twin.scenario import Scenario

    rec = read_recording(path)
    scenario = Scenario.from_dict(rec.scenario, source=str(path))
    states = sorted(rec.states(), key=lambda s: s["step"])
    commands = sorted(rec.commands(), key=lambda c: c["step"])
    if not states:
        raise ValueError(f"{path}: no states recorded; nothing to plot")
    steps = np.array([s["step"] for s in states])
    xs = np.array([s["x_m"] for s in states]) * 1e6
    ys = np.array([s["y_m"] for s in states]) * 1e6
    th = np.array([s["theta_rad"] for s in states])
    targets = scenario.targets_m() * 1e6
    n = scenario.n_wires
    colors = plt.cm.tab10(np.arange(n) % 10)
    d = scenario.device

    fig, axes = plt.subplots(2, 2, figsize=(13, 9))
    ax = axes[0, 0]
    for cx, cy in d.electrode_centres_um():
        ax.add_patch(Circle((cx, cy), d.electrode_radius_um, facecolor="#f2d492", edgecolor="#b08930", alpha=0.6))
    for i in range(n):
        ax.plot(xs[:, i], ys[:, i], "-", color=colors[i], lw=1.2, label=f"wire {i + 1}")
        ax.plot(xs[0, i], ys[0, i], "*", color=colors[i], ms=12)
        ax.plot(targets[i, 0], targets[i, 1], "o", mfc="none", color=colors[i], ms=10, mew=1.5)
        ax.add_patch(Circle(tuple(targets[i]), scenario.run.tolerance_um, fill=False, ls=":", color=colors[i]))
    ax.set_aspect("equal")
    ax.set_xlabel("x (um)")
    ax.set_ylabel("y (um)")
    ax.set_title(f"{scenario.name}: trajectories (* start, o target)")
    ax.legend(loc="upper right", fontsize=8)

    ax = axes[0, 1]
    err = np.hypot(xs - targets[:, 0], ys - targets[:, 1])
    for i in range(n):
        ax.plot(steps, err[:, i], color=colors[i], label=f"wire {i + 1}")
    ax.axhline(scenario.run.tolerance_um, color="k", ls="--", lw=0.8, label="tolerance")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("distance to target (um)")
    ax.set_title("position error")
    ax.legend(fontsize=8)

    ax = axes[1, 0]
    if commands:
        u = np.array([c["u_V"] for c in commands])
        csteps = np.array([c["step"] for c in commands])
        for j in range(u.shape[1]):
            ax.plot(csteps, u[:, j], lw=0.8, label=f"u{j + 1}")
        ax.axhline(d.u_bound_V, color="k", ls="--", lw=0.8)
        ax.axhline(-d.u_bound_V, color="k", ls="--", lw=0.8)
        ax.legend(fontsize=8, ncol=3)
    ax.set_xlabel("step")
    ax.set_ylabel("voltage (V)")
    ax.set_title("electrode voltages")

    ax = axes[1, 1]
    k = snapshot_step if snapshot_step is not None else min(4, len(commands) - 1) if commands else 0
    by_step = {c["step"]: c for c in commands}
    if commands and k in by_step:
        gain = _field_function(scenario)
        u = np.asarray(by_step[k]["u_V"])
        gx = np.linspace(-0.5 * d.pitch_um, (d.cols - 0.5) * d.pitch_um, 25)
        gy = np.linspace(-0.5 * d.pitch_um, (d.rows - 0.5) * d.pitch_um, 15)
        ex = np.zeros((gy.size, gx.size))
        ey = np.zeros_like(ex)
        for a, yy in enumerate(gy):
            for b, xx in enumerate(gx):
                e = np.asarray(gain(xx * 1e-6, yy * 1e-6)) @ u
                ex[a, b], ey[a, b] = e
        mag = np.hypot(ex, ey) + 1e-30
        ax.quiver(gx, gy, ex / mag, ey / mag, np.log10(mag), cmap="viridis", scale=40, width=0.003)
        row = int(np.searchsorted(steps, k))
        for i in range(n):
            cx, cy = xs[row, i], ys[row, i]
            L = 25.0
            ax.plot([cx - L * np.cos(th[row, i]), cx + L * np.cos(th[row, i])],
                    [cy - L * np.sin(th[row, i]), cy + L * np.sin(th[row, i])], color=colors[i], lw=3)  # fmt: skip
        for cx, cy in d.electrode_centres_um():
            ax.add_patch(Circle((cx, cy), d.electrode_radius_um, fill=False, edgecolor="#b08930"))
        ax.set_title(f"field direction at step {k} (arrows) and wire headings (bars)")
    else:
        ax.set_title("no command to show the field of")
    ax.set_aspect("equal")
    ax.set_xlabel("x (um)")
    ax.set_ylabel("y (um)")

    summary = rec.summary or {}
    fig.suptitle(
        f"{scenario.name} - controller {summary.get('controller', '?')}, {summary.get('steps', len(commands))} steps, "
        f"{'success' if summary.get('success') else 'not reached'}, max final error "
        f"{summary.get('max_final_error_um', float('nan')):.2f} um"
    )
    fig.tight_layout()
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output, dpi=110)
    plt.close(fig)
    return output
