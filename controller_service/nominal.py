"""The controllers' model of the device: ``plant_fmu.physics`` with the scenario's nominal parameters.

A controller never sees the plant's truth: it predicts with what the scenario's ``[nominal]`` table
says (falling back to the wires' own values where the table is silent). This module assembles that
prediction model once, from the physics functions, so every model-based controller uses the same
equations (PHYSICS.md sections 1-3 and 5).

Public API (all SI: m, rad, s, V)::

    model = NominalModel(scenario, ac_scale=1.0)
    model.n_wires, model.n_electrodes, model.dt, model.u_bound
    model.targets                       # (n, 2) target positions
    model.zeta_par, model.zeta_perp, model.epsilon, model.kappa   # (n,) nominal wire values
    model.mobility                      # eps_fluid / mu, m^2 / (V s)
    model.heading_rate                  # (n,) AC rotation rate eps_i omega_ac s_ac^2, rad/s
    model.gain(x, y)                    # 2 x m field per volt at one point (CasADi expression)
    model.gains(positions)              # (n, 2, m) numpy: the B_i(p_i) of every wire
    model.predicted_headings(theta0, k) # (k + 1, n): theta0 + heading_rate * j * dt, j = 0..k
    model.fields(P, U)                  # (E_x, E_y) at every wire, n-vectors (CasADi)
    model.velocities(P, theta, U)       # (v_x, v_y) of every wire (CasADi)
    model.alignment_rates(P, theta, U)  # DC alignment rate of every wire, rad/s (CasADi)
    model.step_fn                       # ca.Function F(P, theta, U) -> P_next, one Euler step
    model.step(positions, theta, u)     # numpy wrapper of step_fn, (n, 2) -> (n, 2)

``P`` is the stacked position vector ``[x_1..x_n, y_1..y_n]`` (the plant's state order), ``theta``
the n headings and ``U`` the m electrode voltages (row-major). The discrete step is the paper's
Eq. 9, ``p(j+1) = p(j) + Z B(p(j)) u(j) dt``, with the full electrophoretic velocity of
``physics.velocity`` (along and across the wire), the heading held over the step. Explicit Euler
is accurate here: a wire moves at most about 1 um per 0.1 s step while the field varies over tens
of micrometres.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from plant_fmu import physics

__all__ = ["NominalModel"]


class NominalModel:
    """Prediction model of one scenario with its nominal parameters (see the module docstring)."""

    def __init__(self, scenario, ac_scale: float = 1.0) -> None:
        d = scenario.device
        p = scenario.plant_parameters(nominal=True)
        self.n_wires = scenario.n_wires
        self.n_electrodes = d.rows * d.cols
        self.rows, self.cols = d.rows, d.cols
        self.dt = float(scenario.run.dt_s)
        self.u_bound = float(d.u_bound_V)
        self.ac_scale = float(ac_scale)
        self.targets = np.asarray(scenario.targets_m(), dtype=float)
        self.pitch = float(p["pitch"])
        self.radius = float(p["electrode_radius"])
        self.height = float(p["height"])
        self.viscosity = float(p["viscosity"])
        self.eps_fluid = float(physics.permittivity(p["relative_permittivity"]))
        self.mobility = self.eps_fluid / self.viscosity
        self.zeta_par = np.asarray(p["zeta_par"], dtype=float)
        self.zeta_perp = np.asarray(p["zeta_perp"], dtype=float)
        self.epsilon = np.asarray(p["epsilon"], dtype=float)
        self.kappa = np.asarray(p["kappa"], dtype=float)
        self.omega_ac = float(p["omega_ac"])
        self.heading_rate = np.array(
            [float(physics.ac_rotation_rate(e, self.omega_ac, self.ac_scale)) for e in self.epsilon]
        )
        x, y = ca.SX.sym("x"), ca.SX.sym("y")
        self.gain_fn = ca.Function("B", [x, y], [self.gain(x, y)], ["x", "y"], ["B"])
        n, m = self.n_wires, self.n_electrodes
        P, th, U = ca.SX.sym("P", 2 * n), ca.SX.sym("theta", n), ca.SX.sym("U", m)
        vx, vy = self.velocities(P, th, U)
        self.step_fn = ca.Function(
            "F", [P, th, U], [P + self.dt * ca.vertcat(vx, vy)], ["P", "theta", "U"], ["P_next"]
        )

    # ---- field ---------------------------------------------------------------------------------

    def gain(self, x, y):
        """Field per volt of every electrode at (x, y): 2 x m, the columns E_j of Eq. 2."""
        return physics.field_gain(x, y, self.rows, self.cols, self.pitch, self.radius, self.height)

    def gains(self, positions) -> np.ndarray:
        """B_i(p_i) of every wire as a numpy array (n, 2, m); positions (n, 2) in m."""
        pos = np.asarray(positions, dtype=float).reshape(-1, 2)
        return np.stack([np.asarray(self.gain_fn(px, py)) for px, py in pos])

    def fields(self, P, U):
        """(E_x, E_y) at every wire for stacked positions P and voltages U (CasADi n-vectors)."""
        n = self.n_wires
        ex, ey = [], []
        for i in range(n):
            e = ca.mtimes(self.gain(P[i], P[n + i]), U)
            ex.append(e[0])
            ey.append(e[1])
        return ca.vertcat(*ex), ca.vertcat(*ey)

    # ---- motion --------------------------------------------------------------------------------

    def predicted_headings(self, theta0, steps: int) -> np.ndarray:
        """Headings under the AC rotation alone (paper Eq. 7): row j is theta0 + rate * j * dt."""
        j = np.arange(steps + 1)[:, None]
        return np.asarray(theta0, dtype=float)[None, :] + self.heading_rate[None, :] * j * self.dt

    def velocities(self, P, theta, U):
        """Electrophoretic velocity (v_x, v_y) of every wire (physics.velocity, nominal zetas)."""
        ex, ey = self.fields(P, U)
        return physics.velocity(
            theta, ex, ey, self.zeta_par, self.zeta_perp, self.eps_fluid, self.viscosity
        )

    def alignment_rates(self, P, theta, U):
        """DC alignment rate of every wire (physics.alignment_rate): zero when E is along p."""
        ex, ey = self.fields(P, U)
        return physics.alignment_rate(theta, ex, ey, self.kappa, self.eps_fluid, self.viscosity)

    def step(self, positions, theta, u) -> np.ndarray:
        """One Euler step of the positions (n, 2) -> (n, 2) with headings held."""
        pos = np.asarray(positions, dtype=float).reshape(-1, 2)
        P = np.concatenate([pos[:, 0], pos[:, 1]])
        out = physics.as_array(self.step_fn(P, theta, u))
        n = self.n_wires
        return np.column_stack([out[:n], out[n:]])
