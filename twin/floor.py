"""The physical floor of a scenario: the fewest steps any controller could need, each wire at the
top speed the voltage box can give it at its start (the scenario's truth).

A wire's velocity is linear in the voltages, v = A u with A of shape (2, m): its top speed over
the box is found exactly without the 2^m corners (``controller_service.nominal.max_norm_over_box``).
"""

from __future__ import annotations

import casadi as ca
import numpy as np


def top_speed(A: np.ndarray, bound: float) -> float:
    """max |A u| over |u|_inf <= bound, for A of shape (2, m)."""
    from controller_service.nominal import max_norm_over_box

    return float(max_norm_over_box(A, bound))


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

