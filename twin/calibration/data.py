"""The measured steps of a recording: each wire's pose before and after every applied command.

A recording (a twin's, a device's, a shadow's) holds the measured States on ``state`` and the
commands the plant applied on ``command`` (the one at step k held from step k to k + 1). With a
camera one step late (``[sensing] latency_steps``) the State of step k carries the poses of step
k - latency, so the step k -> k + 1 is read from the States k + latency and k + 1 + latency. A
wire the camera did not find in either frame (``detected``) is left out of that step: its pose is
the last one found, not a measurement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nanowire_core.scenario import Scenario, ScenarioError


class CalibrationError(ValueError):
    """A recording that cannot be calibrated from, and why."""


@dataclass
class Steps:
    """The measured steps: poses (N, n, 3) before and after, voltages (N, m) and AC scale (N,)
    applied between them, which wires (N, n) were measured at both ends, and the steps (N,)."""

    step: np.ndarray
    before: np.ndarray
    after: np.ndarray
    u: np.ndarray
    ac: np.ndarray
    use: np.ndarray

    @property
    def count(self) -> int:
        return len(self.u)


def recorded_scenario(rec) -> Scenario:
    """The scenario in the recording's metadata (for a device: its nominal one)."""
    if not rec.scenario:
        raise CalibrationError(f"{rec.path}: the recording holds no scenario (metadata 'scenario')")
    try:
        return Scenario.from_dict(rec.scenario, source=f"{rec.path} (metadata)")
    except ScenarioError as exc:
        raise CalibrationError(f"{rec.path}: the recorded scenario is not valid: {exc}") from None


def measured_steps(rec, scenario: Scenario, twin: str | None = None) -> Steps:
    """Every applied command with the measured poses around it (module docstring)."""
    try:
        states, commands = rec.states(twin), rec.commands(twin)
    except ValueError as exc:
        raise CalibrationError(f"{rec.path}: {exc}") from None
    if len(states) < 2 or not commands:
        raise CalibrationError(f"{rec.path}: {len(states)} State(s) and {len(commands)} applied command(s) on "
                               "'command': calibrating needs a run of at least one step")  # fmt: skip
    n, m = scenario.n_wires, scenario.device.rows * scenario.device.cols
    latency = scenario.sensing.latency_steps if scenario.sensing is not None else 0
    poses = {s["step"]: _pose(s, n, rec.path) for s in states if isinstance(s, dict) and "step" in s}
    rows = []
    for c in commands:
        k = c.get("step") if isinstance(c, dict) else None
        u = np.asarray(c.get("u_V", []), dtype=float) if isinstance(c, dict) else np.zeros(0)
        if not isinstance(k, int) or u.shape != (m,):
            raise CalibrationError(f"{rec.path}: an applied command is not one of this scenario's "
                                   f"({m} voltages and a step): {str(c)[:200]}")  # fmt: skip
        a, b = poses.get(k + latency), poses.get(k + 1 + latency)
        if a is not None and b is not None:
            rows.append((a, b, u, float(c.get("ac_scale", 1.0)), k))
    if not rows:
        raise CalibrationError(f"{rec.path}: no applied command has measured States on both sides of it")
    (before, seen_a), (after, seen_b) = zip(*[r[0] for r in rows]), zip(*[r[1] for r in rows])
    before, after = np.array(before), np.array(after)
    use = np.array(seen_a) & np.array(seen_b) & np.all(np.isfinite(before), axis=2) & np.all(np.isfinite(after), axis=2)
    step, u, ac = (np.array([r[i] for r in rows]) for i in (4, 2, 3))
    return Steps(step, before, after, u, ac, use)


def _pose(state: dict, n: int, path) -> tuple[np.ndarray, np.ndarray]:
    """A State's poses (n, 3) and detection flags (n,)."""
    try:
        pose = np.column_stack([state["x_m"], state["y_m"], state["theta_rad"]]).astype(float)
    except (KeyError, TypeError, ValueError) as exc:
        raise CalibrationError(f"{path}: State {state.get('step')} has no poses ({exc})") from None
    if pose.shape != (n, 3):
        raise CalibrationError(f"{path}: State {state.get('step')} holds {pose.shape[0]} wires, the scenario {n}")
    detected = state.get("detected")
    seen = np.ones(n, dtype=bool) if detected is None else np.asarray(detected, dtype=bool)
    if seen.shape != (n,):
        raise CalibrationError(f"{path}: State {state.get('step')}: detected must have one flag per wire")
    return pose, seen
