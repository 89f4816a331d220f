"""The bus messages (UTF-8 JSON, SI units) and the checks a command must pass before it is applied.

State:   {"step", "t_s", "x_m", "y_m", "theta_rad", "field_V_per_m": [[ex, ey], ...]}
Command: {"controller", "step", "u_V": [rows*cols values], "ac_scale"}
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

AC_SCALE_MAX = 10.0


class CommandRejected(ValueError):
    """A command that is not applied; str() is the reason, as recorded."""


def check_voltages(u, n_electrodes: int, u_bound: float) -> str | None:
    """The reason voltages cannot be applied, or None when they can."""
    try:
        a = np.asarray(u, dtype=float)
    except (TypeError, ValueError):
        return "u_V must be a list of numbers"
    if a.ndim != 1 or a.size != n_electrodes:
        return f"u_V must hold {n_electrodes} values (one per electrode), got shape {list(a.shape)}"
    if not np.all(np.isfinite(a)):
        return "u_V holds NaN or infinite values"
    over = np.flatnonzero(np.abs(a) > u_bound)
    if over.size:
        j = int(over[0])
        return f"u_V[{j}] = {a[j]:g} V is beyond the bound of {u_bound:g} V"
    return None


@dataclass(frozen=True)
class CommandMessage:
    controller: str
    step: int
    u_V: np.ndarray
    ac_scale: float


def parse_command(payload: bytes | str, n_electrodes: int, u_bound: float) -> CommandMessage:
    """Decode and check a Command; raises CommandRejected with the reason."""
    try:
        d = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CommandRejected(f"payload is not valid UTF-8 JSON: {exc}") from None
    if not isinstance(d, dict):
        raise CommandRejected("a command must be a JSON object")
    missing = [k for k in ("controller", "step", "u_V") if k not in d]
    if missing:
        raise CommandRejected(f"missing keys: {', '.join(missing)}")
    unknown = sorted(set(d) - {"controller", "step", "u_V", "ac_scale"})
    if unknown:
        raise CommandRejected(f"unknown keys: {', '.join(unknown)}")
    controller, step, u, ac = d["controller"], d["step"], d["u_V"], d.get("ac_scale", 1.0)
    if not isinstance(controller, str) or not controller:
        raise CommandRejected("controller must be a non-empty string")
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise CommandRejected("step must be a non-negative integer")
    if not isinstance(u, list) or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in u):
        raise CommandRejected("u_V must be a list of numbers")
    reason = check_voltages(u, n_electrodes, u_bound)
    if reason:
        raise CommandRejected(reason)
    if isinstance(ac, bool) or not isinstance(ac, (int, float)) or not math.isfinite(ac) or not 0 <= ac <= AC_SCALE_MAX:
        raise CommandRejected(f"ac_scale must be a number in 0..{AC_SCALE_MAX:g}")
    return CommandMessage(controller, step, np.asarray(u, dtype=float), float(ac))


def encode_command(controller: str, step: int, u_V: np.ndarray, ac_scale: float = 1.0) -> bytes:
    return json.dumps(
        {"controller": controller, "step": int(step), "u_V": [float(v) for v in u_V], "ac_scale": float(ac_scale)}
    ).encode()


def state_dict(step: int, t_s: float, outputs: np.ndarray) -> dict:
    """State message from the plant outputs (5, n): x, y, theta, Ex, Ey."""
    return {
        "step": int(step),
        "t_s": float(t_s),
        "x_m": outputs[0].tolist(),
        "y_m": outputs[1].tolist(),
        "theta_rad": outputs[2].tolist(),
        "field_V_per_m": np.column_stack([outputs[3], outputs[4]]).tolist(),
    }
