"""Comparing field models with a reference solve: what the benchmarks and the tests both measure.

Everything in units of the electrode radius (fields per volt per radius), the array's electrodes
row-major, the points at one height. A figure is taken over random voltages u in [-1, 1] at every
point: |E u - E_ref u| / |E_ref u| (its median) and |E u - E_ref u| / rms |E_ref u| (its 90th
percentile, which small fields near a zero cannot inflate).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from plant_fmu import coupling, physics

__all__ = ["MODELS", "model_fields", "field_errors"]

MODELS = ("superposition", "moment, 1 mode", "moment, 3 modes")


def model_fields(model: str, rows: int, cols: int, pitch: float, height: float, x: np.ndarray, y: np.ndarray,
                 ac: tuple[float, float] | None = None, cover: tuple[str, float] | None = None) -> np.ndarray:  # fmt: skip
    """(M, 2, N): every electrode's unit-voltage field at the points under one of MODELS; ac =
    (radius, gap) puts the four AC electrodes among the conductors of the moment method, cover =
    (kind, height) the channel's cover over it."""
    x, y = np.asarray(x, dtype=float).ravel(), np.asarray(y, dtype=float).ravel()
    xs, ys = ca.SX.sym("x"), ca.SX.sym("y")
    if model == "superposition":
        gain = physics.field_gain(xs, ys, rows, cols, pitch, 1.0, height)
    elif model in MODELS:
        K = int(model.split(", ")[1][0])
        centres, radii = physics.chip_disks(rows, cols, pitch, 1.0, *(ac or (None, None)))
        kind, H = cover or ("none", None)
        X = coupling.coupling_function(len(centres), rows * cols, K, kind)(
            [c[0] for c in centres], [c[1] for c in centres], radii, *([H] if cover else []))  # fmt: skip
        gain = physics.coupled_field_gain(xs, ys, centres, radii, height, ca.DM(X), K, kind, H)
    else:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    n = x.size
    g = ca.Function("gain", [xs, ys], [gain]).map(n)
    return np.asarray(g(x, y)).reshape(2, n, rows * cols).transpose(2, 0, 1)


def field_errors(E: np.ndarray, E_ref: np.ndarray, seed: int = 5, draws: int = 50) -> tuple[float, float]:
    """(median of |dE| / |E_ref|, 90th percentile of |dE| / rms |E_ref|) over random voltages."""
    U = np.random.default_rng(seed).uniform(-1.0, 1.0, (draws, E.shape[0]))
    rel, rms = [], []
    for u in U:
        e, er = np.einsum("j,jcn->cn", u, E), np.einsum("j,jcn->cn", u, E_ref)
        d, nr = np.hypot(*(e - er)), np.hypot(*er)
        rel.append(d / nr)
        rms.append(d / np.sqrt(np.mean(nr**2)))
    return float(np.median(np.concatenate(rel))), float(np.percentile(np.concatenate(rms), 90))
