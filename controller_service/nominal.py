"""The controllers' model of the device: ``plant_fmu.physics`` with the nominal parameters.

A controller never sees the plant's truth: it predicts with what the scenario's ``[nominal]`` table
says (falling back to the wires' own values where the table is silent). This module assembles that
prediction model once, from the physics functions, so every model-based controller uses the same
equations (docs/physics.md sections 1-3 and 5) and none re-writes them.

Public API (SI throughout: m, rad, s, V)::

    model = NominalModel(scenario, ac_scale=1.0)

    model.n_wires, model.n_electrodes, model.dt, model.u_bound
    model.targets                        # (n, 2) target positions
    model.bounds                         # (x_min, x_max, y_min, y_max): the array plus one pitch
    model.zeta_par, model.zeta_perp      # (n,) nominal effective zeta potentials
    model.epsilon, model.kappa           # (n,) nominal rotation factors
    model.mobility                       # eps_fluid / mu, m^2 / (V s)
    model.heading_rate                   # (n,) AC rotation rate eps_i omega_ac s_ac^2, rad/s

    model.gain(x, y)                     # 2 x m field per volt at one point (CasADi expression)
    model.gains(positions)               # (..., 2, m) numpy: B(p) at positions (..., 2)
    model.gains_with_gradients(positions)  # B_i, dB_i/dx, dB_i/dy: three (n, 2, m) numpy arrays
    model.velocity_gains(positions, theta)  # (n, 2, m) numpy: v_i = A_i u at the headings
    model.mobility_tensors(theta)        # (..., n, 2, 2) numpy: v_i = M_i E
    model.velocity_in_field(theta, ex, ey)  # (n, 2) numpy velocities in given fields
    model.predicted_headings(theta0, k, phase)  # (k, n) numpy: theta0 + rate * (j + phase) * dt
    model.step_columns(headings)         # (K, n, 2) numpy: the paper's B^_i(j), stage 1
    model.fields(P, U)                   # (E_x, E_y) at every wire (CasADi n-vectors)
    model.velocities(P, theta, U)        # (v_x, v_y) of every wire (CasADi n-vectors)
    model.pose_rate(X, ex, ey)           # dX/dt of the poses in a given field (CasADi)
    model.pose_step(X, ex, ey, substeps, dt)  # X_next in a given field, AC + DC rotation
    model.max_field()                    # largest |E| the bounded voltages make in the region, V/m
    model.heading_stiffness()            # largest DC relaxation rate of a heading, 1/s
    model.stable_substeps(kappa_factor)  # RK4 substeps per step that keep the headings stable
    model.with_parameters(zeta_par=...)  # the same model with other per-wire parameters

``P`` is the stacked position vector ``[x_1..x_n, y_1..y_n]``, ``X = [P, theta_1..theta_n]`` the
poses (the plant's state order), ``theta`` the n headings and ``U`` the m electrode voltages
(row-major). The CasADi methods take SX, MX or DM arguments.

The controllers' discrete models, the field B(p(j)) u(j) held over each step:

- the paper's Eq. 9, p(j+1) = p(j) + v(theta(j), B(p(j)) u(j)) dt with the full electrophoretic
  velocity (``physics.velocity``, along and across the wire) and the headings given by the AC
  rotation alone (``predicted_headings``, Eq. 7), exact while the field is kept along every
  wire: the two-stage controller (``step_columns``, ``velocity_in_field``) and the MPC's
  ``heading_model = "ac"``. Explicit Euler is accurate here: a wire moves at most about 1 um per
  0.1 s step while the field varies over tens of micrometres.
- ``pose_step``: positions and headings together under the full rotation model, AC rotation
  plus the DC alignment torque (``physics.rotation_rate``), integrated with RK4 substeps because
  the alignment makes the headings stiff; choose the substeps with ``heading_stiffness`` (RK4 is
  stable for stiffness * dt / substeps < 2.78). The MPC's default.
"""

from __future__ import annotations

import copy
import math

import casadi as ca
import numpy as np

from controller_service.buffer import Buffer
from plant_fmu import coupling, physics
from plant_fmu.model import rk4_step

__all__ = ["NominalModel", "RK4_STABLE", "WIRE_PARAMETERS"]

RK4_STABLE = 2.5  # |lambda| h below which classic RK4 is stable (the bound is 2.785)

BUFFERED_POINTS = 256  # the most points whose gains are evaluated through a buffer kept per count
WIRE_PARAMETERS = ("zeta_par", "zeta_perp", "epsilon", "kappa", "eps_fluid", "viscosity", "omega_ac", "ac_scale")


class NominalModel:
    """Prediction model of one scenario with its nominal parameters (see the module docstring)."""

    def __init__(self, scenario, ac_scale: float = 1.0) -> None:
        d = scenario.device
        p = scenario.plant_parameters(nominal=True)
        self.n_wires = scenario.n_wires
        self.rows, self.cols = d.rows, d.cols
        self.n_electrodes = d.rows * d.cols
        self.dt = float(scenario.run.dt_s)
        self.u_bound = float(d.u_bound_V)
        self.ac_scale = float(ac_scale)
        self.targets = np.asarray(scenario.targets_m(), dtype=float)
        self.bounds = tuple(b * 1e-6 for b in d.bounds_um())  # x_min, x_max, y_min, y_max
        self._field_geometry = scenario.field_geometry(nominal=True)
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
        n, m = self.n_wires, self.n_electrodes
        x, y = ca.SX.sym("x"), ca.SX.sym("y")
        B = self.gain(x, y)
        self.gain_fn = ca.Function("B", [x, y], [B], ["x", "y"], ["B"])
        self._gain_maps: dict[int, ca.Function | Buffer] = {}  # gain_fn mapped over so many points, made once
        self._gain_grad_fn = ca.Function(
            "dB", [x, y],
            [B, ca.reshape(ca.jacobian(ca.vec(B), x), 2, m), ca.reshape(ca.jacobian(ca.vec(B), y), 2, m)],
        ).map(self.n_wires)
        th, zp, zq = ca.SX.sym("theta", n), ca.SX.sym("zeta_par", n), ca.SX.sym("zeta_perp", n)
        # velocity per unit field along x and along y: the mobility tensor of every wire, n x 4
        one, zero = ca.DM.ones(n), ca.DM.zeros(n)
        vxx, vyx = physics.velocity(th, one, zero, zp, zq, self.eps_fluid, self.viscosity)
        vxy, vyy = physics.velocity(th, zero, one, zp, zq, self.eps_fluid, self.viscosity)
        self._mobility_fn = ca.Function("mobility", [th, zp, zq], [ca.horzcat(vxx, vxy, vyx, vyy)])

    def with_parameters(self, zeta_par=None, zeta_perp=None, epsilon=None, kappa=None) -> "NominalModel":
        """The same model predicting with other per-wire parameters (e.g. an estimator's), (n,) each."""
        other = copy.copy(self)
        for key, value in (("zeta_par", zeta_par), ("zeta_perp", zeta_perp), ("epsilon", epsilon), ("kappa", kappa)):
            if value is not None:
                setattr(other, key, np.broadcast_to(np.asarray(value, dtype=float), (self.n_wires,)).copy())
        other.heading_rate = np.asarray(physics.ac_rotation_rate(other.epsilon, self.omega_ac, self.ac_scale), dtype=float)
        return other

    # ---- field ---------------------------------------------------------------------------------

    def gain(self, x, y):
        """Field per volt of every electrode at (x, y): 2 x m, the columns E_j of Eq. 2, under the
        scenario's nominal field model (the array solved together unless it says otherwise)."""
        return coupling.array_field_gain(x, y, **self._field_geometry)

    def gains(self, positions) -> np.ndarray:
        """B(p) at positions (..., 2) in m, e.g. every wire's (n, 2): numpy (..., 2, m)."""
        pos = np.asarray(positions, dtype=float)
        flat = pos.reshape(-1, 2)
        count = flat.shape[0]
        if count not in self._gain_maps:  # making the map took a third of a 6-wire call
            f = self.gain_fn.map(count)
            # a few points (the controller's every step) through a buffer: the DM results' conversion
            # took 60 of a 6-wire call's 80 us
            self._gain_maps[count] = Buffer(f) if count <= BUFFERED_POINTS else f
        f = self._gain_maps[count]
        g = f(flat[:, 0], flat[:, 1])[0] if isinstance(f, Buffer) else np.asarray(f(flat[:, 0], flat[:, 1]))
        g = g.reshape(2, flat.shape[0], self.n_electrodes).transpose(1, 0, 2)
        return g.reshape(*pos.shape[:-1], 2, self.n_electrodes)

    def gains_with_gradients(self, positions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """B_i(p_i), dB_i/dx and dB_i/dy (per m) of every wire: three numpy arrays (n, 2, m)."""
        pos = np.asarray(positions, dtype=float).reshape(self.n_wires, 2)
        n, m = self.n_wires, self.n_electrodes
        return tuple(
            np.asarray(v).reshape(2, n, m).transpose(1, 0, 2)
            for v in self._gain_grad_fn(pos[:, 0], pos[:, 1])
        )

    def velocity_gains(self, positions, theta) -> np.ndarray:
        """A_i with v_i = A_i u for every wire (n, 2, m): the mobility tensor at its heading times
        B_i(p_i), numpy; positions (n, 2) in m, theta (n,) in rad."""
        return np.einsum("nij,njm->nim", self.mobility_tensors(theta), self.gains(positions))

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

    def predicted_headings(self, theta0, steps: int, phase: float = 0.0) -> np.ndarray:
        """Headings under the AC rotation alone (paper Eq. 7), (steps, n): row j is
        theta0 + rate * (j + phase) * dt."""
        j = np.arange(steps, dtype=float)[:, None] + phase
        return np.asarray(theta0, dtype=float)[None, :] + self.heading_rate[None, :] * j * self.dt

    def mobility_tensors(self, theta) -> np.ndarray:
        """v = M_i E for a wire with heading theta_i, (..., n, 2, 2) for theta (..., n)."""
        th = np.asarray(theta, dtype=float)
        flat = th.reshape(-1, self.n_wires)
        mob = np.asarray(self._mobility_fn.map(flat.shape[0])(flat.T, self.zeta_par, self.zeta_perp))  # n x (4 rows)
        mob = mob.reshape(self.n_wires, flat.shape[0], 2, 2).transpose(1, 0, 2, 3)
        return mob.reshape(*th.shape, 2, 2)

    def velocity_in_field(self, theta, ex, ey) -> np.ndarray:
        """Velocities (n, 2), m/s, of the wires with headings theta in fields (ex, ey), numpy."""
        return np.einsum("nij,nj->ni", self.mobility_tensors(theta), np.column_stack([ex, ey]))

    def step_columns(self, headings) -> np.ndarray:
        """B^_i(j) of the paper's stage 1, (K, n, 2) m per V/m: a wire's displacement in one
        step per unit field along its heading j, for headings (K, n)."""
        th = np.asarray(headings, dtype=float)
        along = np.stack([np.cos(th), np.sin(th)], axis=-1)  # (K, n, 2)
        return np.einsum("knij,knj->kni", self.mobility_tensors(th), along) * self.dt

    def velocities(self, P, theta, U):
        """Electrophoretic velocity (v_x, v_y) of every wire (physics.velocity, nominal zetas)."""
        ex, ey = self.fields(P, U)
        return physics.velocity(
            theta, ex, ey, self.zeta_par, self.zeta_perp, self.eps_fluid, self.viscosity
        )

    def pose_rate(self, X, ex, ey, wires=None):
        """dX/dt of the poses X = [P, theta] in the field (E_x, E_y) at every wire.

        Velocity (physics.velocity) and rotation, AC plus DC alignment (physics.rotation_rate).
        ``wires`` replaces the nominal parameters: (zeta_par, zeta_perp, epsilon, kappa,
        eps_fluid, viscosity, omega_ac, ac_scale), e.g. symbols of one wire (``WIRE_PARAMETERS``).
        """
        zp, zq, ep, ka, ef, mu, om_ac, s_ac = self.wire_parameters() if wires is None else wires
        th = X[2 * (X.shape[0] // 3) :]
        vx, vy = physics.velocity(th, ex, ey, zp, zq, ef, mu)
        om = physics.rotation_rate(th, ex, ey, ep, ka, om_ac, s_ac, ef, mu)
        return ca.vertcat(vx, vy, om)

    def wire_parameters(self) -> tuple:
        """The nominal parameters in the order of ``WIRE_PARAMETERS`` (per-wire arrays, then scalars)."""
        return (self.zeta_par, self.zeta_perp, self.epsilon, self.kappa,
                self.eps_fluid, self.viscosity, self.omega_ac, self.ac_scale)

    def wire_parameter_matrix(self) -> np.ndarray:
        """``wire_parameters`` as a (len(WIRE_PARAMETERS), n) array, one column per wire."""
        return np.vstack([np.broadcast_to(v, (self.n_wires,)) for v in self.wire_parameters()])

    def pose_step(self, X, ex, ey, substeps: int = 2, dt: float | None = None, wires=None):
        """The poses X = [P, theta] after dt (default: the scenario's step) in a given field.

        The field (E_x, E_y) at each wire is held over the step, and the poses are integrated
        with classic RK4, ``substeps`` per dt (``wires`` as in ``pose_rate``): the DC alignment
        relaxes a heading at up to kappa (eps/mu) |E|^2 (``heading_stiffness``), a few tens per
        second at 200 V, so the headings are stiff while the positions are not.
        """
        h = (self.dt if dt is None else dt) / substeps
        for _ in range(substeps):
            X = rk4_step(lambda x: self.pose_rate(x, ex, ey, wires), X, h)
        return X

    # ---- magnitudes ----------------------------------------------------------------------------

    def max_field(self, spacing: float = 20e-6) -> float:
        """Largest |E| (V/m) that voltages within +-u_bound can make in the scenario's region.

        The region is the array plus one pitch (where starts and targets may lie), sampled at
        ``spacing``; at each point the exact maximum of |B u| over the box (``max_norm_over_box``).
        """
        x0, x1, y0, y1 = self.bounds
        xs = np.arange(x0, x1 + spacing / 2, spacing)
        ys = np.arange(y0, y1 + spacing / 2, spacing)
        X, Y = np.meshgrid(xs, ys)
        G = np.asarray(self.gain_fn.map(X.size)(X.ravel(), Y.ravel()))  # (2, m * points)
        G = G.reshape(2, X.size, self.n_electrodes)  # [component, point, electrode]
        return float(np.max(max_norm_over_box(np.transpose(G, (1, 0, 2)), self.u_bound)))

    def heading_stiffness(self) -> float:
        """Largest relaxation rate of a heading under the DC alignment, kappa (eps/mu) |E|^2, 1/s.

        An explicit integrator of the headings needs its step below about 2.5 / this (RK4).
        """
        return float(self.mobility * np.max(self.kappa) * self.max_field() ** 2)

    def stable_substeps(self, kappa_factor: float = 1.0) -> int:
        """RK4 substeps per step that keep the headings stable with kappa up to kappa_factor times
        its nominal value (an estimator may raise it)."""
        return max(1, math.ceil(kappa_factor * self.heading_stiffness() * self.dt / RK4_STABLE))


def max_norm_over_box(A: np.ndarray, bound: float) -> np.ndarray:
    """max |A u| over |u_j| <= bound for each (2, m) matrix in A (shape (..., 2, m)), exactly.

    |A u| is convex, so the maximum is at a corner, but there are 2^m. For a direction c the best
    corner is sign(A^T c), which changes only where c is normal to a column of A: the 2m
    directions between those normals give every candidate, in O(m log m) without the corners.
    """
    A = np.asarray(A, dtype=float)
    angles = np.arctan2(A[..., 1, :], A[..., 0, :])  # (..., m)
    breaks = np.sort(np.concatenate([angles + np.pi / 2, angles - np.pi / 2], axis=-1) % (2 * np.pi), axis=-1)
    gaps = np.diff(np.concatenate([breaks, breaks[..., :1] + 2 * np.pi], axis=-1), axis=-1)
    mids = breaks + gaps / 2  # (..., 2m)
    c = np.stack([np.cos(mids), np.sin(mids)], axis=-2)  # (..., 2, 2m)
    signs = np.sign(np.swapaxes(A, -1, -2) @ c)  # (..., m, 2m)
    return bound * np.max(np.linalg.norm(A @ signs, axis=-2), axis=-1)
