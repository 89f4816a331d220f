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
solution of the direction and magnitude conditions (the pseudoinverse of the stacked rows of
stage 2). The controller evaluates it at the positions of the re-plan, held over the plan, along
the predicted headings: the conditions' cost in volts changes by orders of magnitude with the
heading combination (three wires on six electrodes leave no spare voltage direction, and some
combinations are nearly singular), but little over the micrometres a wire moves between re-plans.
Each wire's own least-norm magnitudes (W = I) spread the field over every step, the expensive
ones too: on the fresh cases of ``bench/two_stage_closed_loop.py`` (seed 2027) the receding
horizon could then shrink only while those steps stayed within the bound, and three-wire cases
took 4,830-5,315 steps or did not arrive; with W = Z'Z at the re-plan's positions the same cases
took 566 and 3,106. An earlier version evaluated Z along the trajectory of a first W = I pass:
the second pass moved the trajectory it was evaluated on and drove some wires away.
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
    a = np.concatenate([a_par, a_perp], axis=1)  # (K, 2n, m), 2n <= m
    # the pseudoinverse a' (a a')^-1 of rows of full rank, through the small 2n x 2n Gram matrix
    # (a tenth of pinv's time);
    # a step whose rows are nearly dependent gets the huge voltages it needs
    aat = np.einsum("kim,kjm->kij", a, a)
    tiny = 1e-14 * np.maximum(np.trace(aat, axis1=1, axis2=2) / (2 * n), 1e-300)
    aat += tiny[:, None, None] * np.eye(2 * n)
    return np.einsum("kim,kij->kmj", a, np.linalg.inv(aat))[:, :, :n]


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
