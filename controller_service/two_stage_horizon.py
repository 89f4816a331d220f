"""The closed loop's receding horizon: each re-plan of stage 1 asks for the shortest plan that the
voltage bound can deliver.

A re-plan for the steps left of a fixed k fails both ways: late in the run it asks for the rest of
the way in too few steps (stage 2 saturates at every step, the wires leave the plan, and each
re-plan asks for more), and with k at max_steps the plan arrives only at the run's last step, so
the noise and what is left of the model error have no time to be corrected. The field a plan asks
for scales with the distance left over its horizon, so the horizon that stage 2 can just deliver
shrinks as the wires near their targets.

A plan is deliverable when at the share ``DELIVERABLE_SHARE`` of its steps the voltage stage 2
would need for the planned fields (bounds left out) stays within ``VOLTAGE_MARGIN`` of the bound: the rest of the bound is left for the tracking
corrections, and a few nearly singular steps (heading combinations at which the common field is
expensive) may saturate; the voltages are checked at about CHECKED_STEPS evenly spaced steps. The
horizons searched are a geometric grid; the search starts from the previous plan's remaining steps
and evaluates at most MAX_PLANS plans, the next re-plan going on from there.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

__all__ = [
    "CHECKED_STEPS", "DELIVERABLE_SHARE", "GROWTH", "MAX_PLANS", "PATH_SAMPLES", "VOLTAGE_MARGIN", "deliverable",
    "passing_goals", "receding_plan",
]  # fmt: skip

VOLTAGE_MARGIN = 0.8  # share of the bound a plan may use at its deliverable steps
DELIVERABLE_SHARE = 0.9  # share of a plan's steps that must be within the margin
GROWTH = 1.25  # ratio of consecutive horizons searched
MAX_PLANS = 3  # plans evaluated per re-plan: the next re-plan goes on from where this one stopped
CHECKED_STEPS = 200  # a plan's voltages are checked at about this many of its steps
PATH_SAMPLES = 101  # points along the straight paths at which passing pairs are looked for


def deliverable(demand: np.ndarray) -> bool:
    """Whether a plan whose steps need the largest voltages ``demand`` (K,), as a share of the
    bound, stays within VOLTAGE_MARGIN at DELIVERABLE_SHARE of its steps."""
    return bool(np.quantile(demand, DELIVERABLE_SHARE) <= VOLTAGE_MARGIN)


def receding_plan(plan_of: Callable[[int], object], ok: Callable[[object], bool], guess: int,
                  shortest: int, longest: int):  # fmt: skip
    """The plan (``plan_of(steps)``) of the shortest horizon on the grid, between shortest and
    longest, that ``ok`` accepts, searched from ``guess``; the longest when none is accepted."""
    steps = min(max(guess, shortest), longest)
    plan = plan_of(steps)
    tries = 1
    if ok(plan):  # shrink while the shorter plan is still deliverable
        while steps > shortest and tries < MAX_PLANS:
            tries += 1
            shorter = max(shortest, math.floor(steps / GROWTH))
            candidate = plan_of(shorter)
            if not ok(candidate):
                break
            steps, plan = shorter, candidate
        return plan
    while steps < longest and tries < MAX_PLANS:  # grow until deliverable
        tries += 1
        steps = min(longest, math.ceil(steps * GROWTH))
        plan = plan_of(steps)
        if ok(plan):
            break
    return plan


def passing_goals(p0: np.ndarray, targets: np.ndarray, apart: float,
                  box: tuple[float, float, float, float] | None = None) -> np.ndarray:  # fmt: skip
    """Goals (n, 2) for the next plan: the targets, or, when two wires moving straight to their
    targets in step (a plan brings every wire to its goal at its last step) would pass closer than
    ``apart`` on the way, every wire's point of that closest pass with the pairs closer than
    ``apart`` there pushed apart to ``apart`` (each by half, across the line between them, or
    across their relative motion when they would meet). Positions in m; ``box`` (x0, x1, y0, y1)
    keeps the goals over the array. A pass at the start or at the targets themselves is left: it
    cannot be gone round."""
    p0, targets = np.asarray(p0, dtype=float), np.asarray(targets, dtype=float)
    n = len(p0)
    s = np.linspace(0.0, 1.0, PATH_SAMPLES)
    paths = p0[None] + s[:, None, None] * (targets - p0)[None]  # (S, n, 2)
    worst, at = apart, None
    for i in range(n):
        for k in range(i + 1, n):
            d = np.linalg.norm(paths[:, i] - paths[:, k], axis=1)
            j = int(np.argmin(d))
            if 0 < j < len(s) - 1 and d[j] < worst:
                worst, at = d[j], j
    if at is None:
        return targets.copy()
    goals = paths[at].copy()
    for i in range(n):
        for k in range(i + 1, n):
            gap = goals[i] - goals[k]
            dist = float(np.linalg.norm(gap))
            if dist >= apart:
                continue
            if dist > 1e-3 * apart:
                away = gap / dist
            else:  # they would meet: across their relative motion
                rel = (targets[i] - p0[i]) - (targets[k] - p0[k])
                away = np.array([-rel[1], rel[0]]) / max(float(np.linalg.norm(rel)), 1e-300)
            goals[i] += 0.5 * (apart - dist) * away
            goals[k] -= 0.5 * (apart - dist) * away
    if box is not None:
        goals[:, 0] = np.clip(goals[:, 0], box[0], box[1])
        goals[:, 1] = np.clip(goals[:, 1], box[2], box[3])
    return goals
