"""Keeping wires apart: which pairs the MPC holds at a distance, and the linear rows that do it.

At every predicted stage each pair in a slot keeps (p_i - p_j) . e_ij >= r_ij, its separation
along the line between the two wires now (docs/controllers.md, "Keeping wires apart").
"""

from __future__ import annotations

import numpy as np

__all__ = ["PAIR_SLOTS", "pair_gaps", "pair_slots", "separation_parameters", "separations"]

PAIR_SLOTS = 4


def pair_slots(n: int) -> int:
    """How many pairs of wires the MPC keeps apart at once: the PAIR_SLOTS nearest. Few pairs are
    near enough to close their gap within one horizon, and every slot costs: with n slots the
    constrained solve of 16 wires on 4 x 4 took three times the unconstrained one."""
    return min(n * (n - 1) // 2, PAIR_SLOTS)


def pair_gaps(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every pair i < j of the (n, 2) positions: i, j, p_i - p_j (pairs, 2) and |p_i - p_j|."""
    i, j = np.triu_indices(len(positions), 1)
    gap = positions[i] - positions[j]
    return i, j, gap, np.hypot(gap[:, 0], gap[:, 1])


def separations(lengths: np.ndarray, i: np.ndarray, j: np.ndarray, min_separation: float) -> np.ndarray:
    """The distance pairs (i, j) are to keep: min_separation times the longer wire's length."""
    return min_separation * np.maximum(lengths[i], lengths[j])


def separation_parameters(positions_um: np.ndarray, targets_um: np.ndarray, lengths_um: np.ndarray,
                          min_separation: float, slots: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """The pair slots' rows Ax, Ay (slots, n) and distances R (um) for this step.

    The nearest pairs fill the slots. A slot's rows measure its pair's separation along the
    direction between the two wires now: (p_i - p_j) . e_ij >= R keeps them apart, linear in the
    positions (a half-plane, not the disk's outside: linear, it adds nothing to the Hessian; the
    receding horizon turns e_ij as the wires move round each other). A pair keeps
    min_separation times the longer wire's length, but never more than it has now (the
    constraint holds at the start, so the problem stays feasible: zero volts keep every wire
    where it is) nor more than its targets are apart (it could not arrive otherwise).
    """
    n = len(positions_um)
    i, j, gap, now = pair_gaps(positions_um)
    order = np.argsort(now, kind="stable")[:slots]
    i, j, gap, now = i[order], j[order], gap[order], now[order]
    e = gap / np.where(now > 0, now, 1.0)[:, None]
    e[now == 0] = (1.0, 0.0)
    apart = np.hypot(*(targets_um[i] - targets_um[j]).T)
    R = np.minimum.reduce([separations(lengths_um, i, j, min_separation), now, apart])
    Ax, Ay = np.zeros((len(order), n)), np.zeros((len(order), n))
    rows = np.arange(len(order))
    Ax[rows, i], Ax[rows, j] = e[:, 0], -e[:, 0]
    Ay[rows, i], Ay[rows, j] = e[:, 1], -e[:, 1]
    return Ax, Ay, R
