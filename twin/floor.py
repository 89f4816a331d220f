"""The physical floor of a scenario: the fewest steps any controller could need, each wire at the
top speed the voltage box can give it at its start (the scenario's truth).

A wire's velocity is linear in the voltages, v = A u with A of shape (2, m): its top speed over
the box is found exactly without the 2^m corners (``controller_service.nominal.max_norm_over_box``).

``joint_floor`` is a floor of the array moved by one field, from the same gains at the start
positions: each wire alone at its top speed asks for fields the others cannot share.
"""

from __future__ import annotations

import casadi as ca
import numpy as np


def top_speed(A: np.ndarray, bound: float) -> float:
    """max |A u| over |u|_inf <= bound, for A of shape (2, m)."""
    from controller_service.nominal import max_norm_over_box

    return float(max_norm_over_box(A, bound))


def _gains(scenario):
    """(theta (n,) -> the velocity gains J (2n, m) at the start positions: rows vx_0..vx_n-1,
    vy_0..vy_n-1), the start positions (2n,) and headings (n,)."""
    from controller_service.nominal import NominalModel

    model = NominalModel(scenario.with_changes(nominal={}))  # without [nominal]: the truth
    n, m = scenario.n_wires, scenario.n_electrodes
    x0 = scenario.initial_state()
    P, th = x0[: 2 * n], x0[2 * n:]
    U, TH = ca.SX.sym("U", m), ca.SX.sym("theta", n)
    vx, vy = model.velocities(ca.DM(P), TH, U)
    jac = ca.Function("velocity_gain", [TH, U], [ca.jacobian(ca.vertcat(vx, vy), U)])
    return (lambda theta: np.array(jac(np.asarray(theta, dtype=float), np.zeros(m)))), P, th


def physical_floor(scenario) -> float:
    """max_i distance_i / (v_max,i dt) at the start, in steps."""
    gains, P, th = _gains(scenario)
    n = scenario.n_wires
    J = gains(th)
    v_max = np.array([top_speed(np.stack([J[i], J[n + i]]), scenario.device.u_bound_V) for i in range(n)])
    dist = np.hypot(*(scenario.targets_m() - np.column_stack([P[:n], P[n:]])).T)
    return float(np.max(dist / (v_max * scenario.run.dt_s)))


JOINT_MAX_ELECTRODES = 9  # the joint floor visits 2^m sign patterns of the voltages (3 x 3: 512)


class JointBound:
    """For weights c on the wires' displacements (n, 2), the most any one step can add to c . D:
    dt u_bound max over the voltage box and every wire's heading of c . v.

    A wire's gains in its heading are J(theta) = A + B cos 2 theta + G sin 2 theta (the mobility's
    dependence on the heading), so over the box c . v = u_bound |sum_i J_i(theta_i)' c_i|_1, the
    largest over the sign patterns s of sum_i s' J_i(theta_i)' c_i; for one s the wires separate,
    and each one's largest over its heading is s'a_i + |(s'b_i, s'g_i)|: exact, no heading sampled."""

    def __init__(self, scenario) -> None:
        gains, P, _ = _gains(scenario)
        n, m = scenario.n_wires, scenario.n_electrodes
        if m > JOINT_MAX_ELECTRODES:
            raise ValueError(f"{m} electrodes: a joint floor visits 2^m sign patterns (at most {JOINT_MAX_ELECTRODES})")
        J0, J90, J45 = (gains(np.full(n, a)) for a in (0.0, np.pi / 2, np.pi / 4))
        self.A, self.B = (J0 + J90) / 2, (J0 - J90) / 2
        self.G = J45 - self.A
        self.gains, self.n = gains, n
        self.step = scenario.run.dt_s * scenario.device.u_bound_V
        self.signs = 1.0 - 2.0 * ((np.arange(2**m)[:, None] >> np.arange(m)) & 1)  # (2^m, m)
        self.D = scenario.targets_m() - np.column_stack([P[:n], P[n:]])  # (n, 2)

    def per_pattern(self, c, sqrt=np.sqrt, eps: float = 0.0):
        """For each sign pattern of the voltages, the most one step adds to c . D, every heading at
        its best; c (n, 2) numpy weights, or CasADi symbols (then sqrt is CasADi's, eps smooths it)."""
        symbolic = isinstance(c, ca.SX)
        total, n = 0, self.n
        for i in range(n):
            a, b, g = (c[i, 0] * ca.DM(M[i]) + c[i, 1] * ca.DM(M[n + i]) if symbolic else c[i, 0] * M[i] + c[i, 1] * M[n + i]
                       for M in (self.A, self.B, self.G))  # fmt: skip
            a, b, g = (ca.mtimes(ca.DM(self.signs), x) if symbolic else self.signs @ x for x in (a, b, g))
            total = total + a + sqrt(b**2 + g**2 + eps)
        return self.step * total

    def most_per_step(self, c: np.ndarray) -> float:
        return float(np.max(self.per_pattern(c)))

    def steps(self, c: np.ndarray) -> float:
        """c . D over the most a step adds to it: no controller arrives in fewer steps."""
        return float(np.sum(c * self.D)) / self.most_per_step(c)


def joint_floor(scenario) -> float:
    """A floor of the array moved by one field, from the gains at the start positions as
    ``physical_floor`` takes them but every heading free: the largest ``JointBound.steps`` over the
    weights. Any weights give a true floor. The most a step adds is convex in them (a sum of linear
    terms and norms, its largest over the sign patterns), so the best weights maximise c . D with
    that at most 1: a convex problem, solved by Ipopt with the norms smoothed, less at each round
    from the last round's weights (smoothing only shrinks the weights' room, so every answer is
    a floor), each round's weights scored exactly and the best kept.
    ValueError beyond JOINT_MAX_ELECTRODES."""
    bound = JointBound(scenario)
    n = bound.n
    scale = np.abs(np.concatenate([bound.A, bound.B, bound.G])).max() * bound.step
    C, smooth = ca.SX.sym("c", n, 2), ca.SX.sym("smooth")
    per_step = bound.per_pattern(C, ca.sqrt, smooth * (scale / bound.step) ** 2) / scale
    D = bound.D / np.abs(bound.D).max()
    c = ca.vec(C)
    solver = ca.nlpsol("joint_floor", "ipopt", {"x": c, "p": smooth, "f": -ca.dot(c, ca.DM(D.ravel(order="F"))),
                                                "g": per_step},
                       {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"})  # fmt: skip
    x, best = 1e-3 * D.ravel(order="F"), 0.0
    for eps in (1e-2, 1e-4, 1e-6, 1e-8):
        x = np.array(solver(x0=x, p=eps, lbg=-np.inf, ubg=1.0)["x"]).ravel()
        best = max(best, bound.steps(x.reshape(2, n).T))  # column-major: x's column, then y's
    return best
