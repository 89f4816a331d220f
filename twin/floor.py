"""The physical floor of a scenario: the fewest steps any controller could need, each wire at the
top speed the voltage box can give it at its start (the scenario's truth).

A wire's velocity is linear in the voltages, v = A u with A of shape (2, m), so its top speed over
the box |u_j| <= b is b * max over sign vectors s of |A s|. The best s for a direction c is
sign(A^T c), which changes only where c crosses a normal of one of A's columns: 2m candidate
directions give the exact maximum in O(m log m), without the 2^m corners.
"""

from __future__ import annotations

import casadi as ca
import numpy as np


def top_speed(A: np.ndarray, bound: float) -> float:
    """max |A u| over |u|_inf <= bound, for A of shape (2, m)."""
    angles = np.arctan2(A[1], A[0])
    # sign(A^T c) changes where c is normal to a column: there, and nowhere else
    breaks = np.sort(np.concatenate([angles + np.pi / 2, angles - np.pi / 2]) % (2 * np.pi))
    mids = (breaks + np.diff(np.concatenate([breaks, breaks[:1] + 2 * np.pi])) / 2)
    c = np.stack([np.cos(mids), np.sin(mids)])  # (2, 2m)
    signs = np.sign(A.T @ c)  # (m, 2m)
    return float(bound * np.max(np.linalg.norm(A @ signs, axis=0)))


def physical_floor(scenario) -> float:
    """max_i distance_i / (v_max,i dt) at the start, in steps."""
    from controller_service.nominal import NominalModel

    model = NominalModel(scenario.with_changes(nominal={}))  # without [nominal]: the truth
    n, m = scenario.n_wires, scenario.n_electrodes
    x0 = scenario.initial_state()
    P, th = x0[: 2 * n], x0[2 * n:]
    U = ca.SX.sym("U", m)
    vx, vy = model.velocities(ca.DM(P), ca.DM(th), U)
    jac = ca.Function("velocity_gain", [U], [ca.jacobian(ca.vertcat(vx, vy), U)])
    J = np.array(jac(np.zeros(m)))  # (2n, m): rows vx_0..vx_n-1, vy_0..vy_n-1
    v_max = np.array([top_speed(np.stack([J[i], J[n + i]]), scenario.device.u_bound_V) for i in range(n)])
    dist = np.hypot(*(scenario.targets_m() - np.column_stack([P[:n], P[n:]])).T)
    return float(np.max(dist / (v_max * scenario.run.dt_s)))

