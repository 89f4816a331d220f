"""Stage 1 with a field magnitude per wire, for the closed loop when stage 2 has the voltages for it.

The paper's stage 1 plans one common magnitude E0(j) for all wires, and stage 2 puts the field
along every wire's heading with that magnitude. With n wires on m electrodes the direction
conditions take n voltage directions and the magnitudes n more: up to m / 2 wires stage 2 can give
each wire a magnitude of its own. Each wire then moves by sum_j B^_i(j) e_i(j) on its own, its
heading turning with the AC rotation, so the plan no longer needs the wires' distinct rotation
rates to tell them apart, and it can put the field where it is cheap in volts: of all magnitudes
e (K, n) that take every wire to its target it takes those of least sum_j |u(j)|^2, u(j) = Z(j) e(j)
the voltages stage 2 needs for them (bounds left out):

    min_e  sum_j e(j)' W(j) e(j),   W(j) = Z(j)' Z(j) + r I
    s.t.   sum_j B^_i(j) e_i(j) = p_target,i - p_0,i     i = 1..n

a least-norm problem in the metric W: e(j) = W(j)^-1 A(j)' lambda with (sum_j A(j) W(j)^-1 A(j)')
lambda = dp, A(j) (2n x n) block-diagonal with the columns B^_i(j). Z(j) is the minimum-norm
solution of the direction and magnitude conditions at the plan's positions (the pseudoinverse of
the stacked rows of stage 2), so it needs a trajectory. The controller plans with W = I, each
wire's own least-norm magnitudes: a second pass in the voltages along the first pass's trajectory
moved the trajectory it was evaluated on, asked for several times the bound at most of its steps,
and drove some wires away from their targets (5 of 10 fresh cases arrived against 8 of 10).
"""

from __future__ import annotations

import numpy as np

__all__ = ["fits", "least_voltage_magnitudes", "magnitude_voltages"]


def fits(n_wires: int, n_electrodes: int) -> bool:
    """Whether stage 2 can meet a magnitude per wire: n directions and n magnitudes."""
    return 2 * n_wires <= n_electrodes


def magnitude_voltages(a_par: np.ndarray, a_perp: np.ndarray) -> np.ndarray:
    """Z (K, m, n): scaled voltages per FIELD_SCALE of field along each wire's heading alone, none
    across any, from the rows a_par, a_perp (K, n, m) of ``stage2_rows``."""
    n = a_par.shape[1]
    return np.linalg.pinv(np.concatenate([a_par, a_perp], axis=1))[:, :, :n]


def least_voltage_magnitudes(columns: np.ndarray, dp: np.ndarray, z: np.ndarray | None,
                             reg_rel: float = 1e-9) -> np.ndarray:  # fmt: skip
    """e (K, n) V/m: the magnitudes of the module docstring for columns B^ (K, n, 2) and moves
    dp (n, 2); without z (W = I) each wire's own least-norm magnitudes."""
    k, n, _ = columns.shape
    if z is None:
        w_inv = np.broadcast_to(np.eye(n), (k, n, n))
    else:
        w = np.einsum("kmi,kmj->kij", z, z)
        reg = reg_rel * np.maximum(np.trace(w, axis1=1, axis2=2) / n, 1e-30)
        w_inv = np.linalg.inv(w + reg[:, None, None] * np.eye(n)[None])
    # M = sum_j A W^-1 A' (2n x 2n): entry (i a, l b) = sum_j B_ia W^-1_il B_lb
    m = np.einsum("kia,kil,klb->ialb", columns, w_inv, columns).reshape(2 * n, 2 * n)
    lam = np.linalg.lstsq(m, np.asarray(dp, dtype=float).ravel(), rcond=None)[0].reshape(n, 2)
    return np.einsum("kil,klb,lb->ki", w_inv, columns, lam)
