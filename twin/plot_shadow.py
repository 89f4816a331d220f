"""Plot a shadow's recording (`twin shadow --record`): the device's measured poses against the
shadow's predictions, the residuals over time with the drift events, and the online estimates.

A recording is a shadow's when it holds ``nanowire/<shadow>/shadow/prediction``
(``is_shadow_recording``); `twin plot` draws it with ``plot_shadow_recording``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from twin.plot import RecordingError, default_figure_path
from twin.recording import read_recording

UM = 1e6
SUFFIX = "/shadow/prediction"


def is_shadow_recording(path) -> bool:
    try:
        return any(t.endswith(SUFFIX) for t in read_recording(path).topics())
    except Exception:  # not readable: the twin's own plot says why
        return False


def _series(rec, topic: str, horizon: int | None = None, model: str = "nominal"):
    """(steps, messages) of a shadow topic, for one horizon and model when given."""
    msgs = [m for _, m in rec.messages.get(topic, [])
            if horizon is None or (m.get("horizon") == horizon and m.get("model") == model)]  # fmt: skip
    return np.array([m["step"] for m in msgs]), msgs


def plot_shadow_recording(path, output=None) -> Path:
    """Measured against predicted x and y, residuals (one step and K steps) with the drift events,
    and the estimated zeta_par, written to output (default: beside the recording)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = read_recording(path)
    run = rec.run
    shadow, device = run.get("shadow"), run.get("device")
    prefix = f"nanowire/{shadow}"
    states = rec.states(device)
    if not states:
        raise RecordingError(f"{path}: no States of the device recorded; nothing to plot")
    steps = np.array([s["step"] for s in states])
    x, y = np.array([s["x_m"] for s in states]) * UM, np.array([s["y_m"] for s in states]) * UM
    n = x.shape[1]
    colors = plt.cm.tab10(np.arange(n) % 10)
    k = int(run.get("horizon", 10))
    fig, axes = plt.subplots(4, 1, figsize=(10, 13), sharex=True)
    for ax, measured, name, coord in ((axes[0], x, "x", "x_m"), (axes[1], y, "y", "y_m")):
        _, one = _series(rec, prefix + SUFFIX, 1)
        _, many = _series(rec, prefix + SUFFIX, k)
        for i in range(n):
            ax.plot(steps, measured[:, i], ".", ms=2, color=colors[i], label=f"wire {i} measured" if n <= 6 else None)
            if many:
                ax.plot([m["step"] for m in many], [m[coord][i] * UM for m in many], "-", lw=1, color=colors[i],
                        alpha=0.7, label=f"wire {i} predicted {k} steps ahead" if n <= 6 else None)  # fmt: skip
            elif one:
                ax.plot([m["step"] for m in one], [m[coord][i] * UM for m in one], "-", lw=1, color=colors[i])
        ax.set_ylabel(f"{name} (um)")
        ax.legend(fontsize=7, ncol=2, loc="best")
    axes[0].set_title(f"shadow {shadow} of {device}: measured (dots) and predicted (lines)")
    for h, style in ((1, "-"), (k, ":")):
        rsteps, res = _series(rec, prefix + "/shadow/residual", h)
        if not res:
            continue
        mag = np.hypot([m["dx_m"] for m in res], [m["dy_m"] for m in res]) * UM
        valid = np.array([m["valid"] for m in res], dtype=bool)
        mag[~valid] = np.nan
        for i in range(n):
            axes[2].plot(rsteps, mag[:, i], style, lw=0.8, color=colors[i],
                         label=f"{h}-step" if i == 0 else None)  # fmt: skip
    axes[2].set_ylabel("|residual| (um)")
    axes[2].legend(fontsize=7)
    drift = [e for e in rec.events(shadow) if e.get("kind") == "drift"] if shadow else []
    for e in drift:
        wire = e["detail"].get("wire", 0)
        for ax in axes:
            ax.axvline(e["step"], color=colors[wire % len(colors)], ls="--", lw=1)
        axes[2].annotate(f"drift: wire {wire}", (e["step"], axes[2].get_ylim()[1]), fontsize=8, va="top")
    esteps, est = _series(rec, prefix + "/shadow/estimate")
    if est:
        zeta = np.array([m["estimate"]["zeta_par"] for m in est])
        for i in range(n):
            axes[3].plot(esteps, zeta[:, i], color=colors[i])
    axes[3].set_ylabel("estimated zeta_par (V)")
    axes[3].set_xlabel("step")
    fig.tight_layout()
    output = Path(output) if output is not None else default_figure_path(path)
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output, dpi=110)
    plt.close(fig)
    return output
