"""The plant model of one device configuration, assembled from ``physics``.

A configuration is fixed by its structure: electrode rows and columns and the number of wires.
Everything physical is a parameter vector ``P`` whose layout is given here once and shared by the
generated C (through ``config.h``) and the Python reference integration.

State ``X = [x_1..x_n, y_1..y_n, theta_1..theta_n]`` (m, rad), input ``U`` the electrode voltages
(row-major, V), ``s_ac`` the AC amplitude relative to nominal.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from plant_fmu import physics

# Per-wire parameter blocks, in P order, each n long.
WIRE_PARAMS = ("zeta_par", "zeta_perp", "epsilon", "kappa", "length", "diameter")
# Scalar parameters after the wire blocks, in P order.
GLOBAL_PARAMS = (
    "viscosity",
    "relative_permittivity",
    "temperature",
    "height",
    "pitch",
    "electrode_radius",
    "omega_ac",
)


@dataclass(frozen=True)
class Structure:
    """What fixes an FMU: the array size and the number of wires."""

    rows: int
    cols: int
    n_wires: int

    def __post_init__(self) -> None:
        for name in ("rows", "cols", "n_wires"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1 or value > 99:
                raise ValueError(f"{name} must be an integer in 1..99, got {value!r}")

    @property
    def n_electrodes(self) -> int:
        return self.rows * self.cols

    @property
    def n_states(self) -> int:
        return 3 * self.n_wires

    @property
    def n_params(self) -> int:
        return len(WIRE_PARAMS) * self.n_wires + len(GLOBAL_PARAMS)

    @property
    def tag(self) -> str:
        return f"r{self.rows}c{self.cols}w{self.n_wires}"

    def param_offset(self, name: str) -> int:
        if name in WIRE_PARAMS:
            return WIRE_PARAMS.index(name) * self.n_wires
        return len(WIRE_PARAMS) * self.n_wires + GLOBAL_PARAMS.index(name)


def pack_params(structure: Structure, values: dict) -> np.ndarray:
    """The parameter vector P from a mapping of the names above (wire entries as sequences)."""
    p = np.empty(structure.n_params)
    n = structure.n_wires
    for name in WIRE_PARAMS:
        block = np.asarray(values[name], dtype=float).ravel()
        if block.shape != (n,):
            raise ValueError(f"{name}: expected {n} values, got {block.size}")
        off = structure.param_offset(name)
        p[off : off + n] = block
    for name in GLOBAL_PARAMS:
        p[structure.param_offset(name)] = float(values[name])
    return p


def rk4_step(f, x, h):
    """One classic RK4 step of dx/dt = f(x): the one integrator of the plant and the controllers."""
    k1 = f(x)
    k2 = f(x + 0.5 * h * k1)
    k3 = f(x + 0.5 * h * k2)
    k4 = f(x + h * k3)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


class PlantModel:
    """Symbolic plant of one structure: right-hand side, RK4 substep, outputs, noise scales."""

    def __init__(self, structure: Structure) -> None:
        self.structure = structure
        s = structure
        self.X = ca.SX.sym("X", s.n_states)
        self.U = ca.SX.sym("U", s.n_electrodes)
        self.s_ac = ca.SX.sym("s_ac")
        self.P = ca.SX.sym("P", s.n_params)
        self.h = ca.SX.sym("h")

    def _param(self, name: str, P=None):
        """Parameter name out of P (default: the symbolic P): an n-vector for wire parameters."""
        P = self.P if P is None else P
        off = self.structure.param_offset(name)
        if name in WIRE_PARAMS:
            return P[off : off + self.structure.n_wires]
        return P[off]

    def _wire_fields(self, X, U, P):
        """(E_x, E_y) at every wire, each an n-vector."""
        s = self.structure
        g = lambda name: self._param(name, P)  # noqa: E731
        n = s.n_wires
        ex, ey = [], []
        for i in range(n):
            gain = physics.field_gain(
                X[i], X[n + i], s.rows, s.cols, g("pitch"), g("electrode_radius"), g("height")
            )
            e = ca.mtimes(gain, U)
            ex.append(e[0])
            ey.append(e[1])
        return ca.vertcat(*ex), ca.vertcat(*ey)

    def _rhs_expr(self, X, U, s_ac, P):
        s = self.structure
        n = s.n_wires
        p = lambda name: self._param(name, P)  # noqa: E731
        ex, ey = self._wire_fields(X, U, P)
        theta = X[2 * n : 3 * n]
        eps_f = physics.permittivity(p("relative_permittivity"))
        mu = p("viscosity")
        vx, vy = physics.velocity(theta, ex, ey, p("zeta_par"), p("zeta_perp"), eps_f, mu)
        om = physics.rotation_rate(
            theta, ex, ey, p("epsilon"), p("kappa"), p("omega_ac"), s_ac, eps_f, mu
        )
        return ca.vertcat(vx, vy, om)

    @cached_property
    def rhs(self) -> ca.Function:
        return ca.Function(
            "plant_rhs",
            [self.X, self.U, self.s_ac, self.P],
            [self._rhs_expr(self.X, self.U, self.s_ac, self.P)],
            ["X", "U", "s_ac", "P"],
            ["Xdot"],
        )

    @cached_property
    def rk4(self) -> ca.Function:
        """One classic RK4 substep of length h with U and s_ac held."""
        x_next = rk4_step(lambda x: self._rhs_expr(x, self.U, self.s_ac, self.P), self.X, self.h)
        h = self.h
        return ca.Function(
            "plant_rk4",
            [self.X, self.U, self.s_ac, self.P, h],
            [x_next],
            ["X", "U", "s_ac", "P", "h"],
            ["X_next"],
        )

    @cached_property
    def fields(self) -> ca.Function:
        ex, ey = self._wire_fields(self.X, self.U, self.P)
        return ca.Function(
            "plant_fields", [self.X, self.U, self.P], [ex, ey], ["X", "U", "P"], ["Ex", "Ey"]
        )

    @cached_property
    def noise_scales(self) -> ca.Function:
        """sqrt(2 D_t) and sqrt(2 D_r) per wire: the Euler-Maruyama increment per sqrt(second)."""
        d_t, d_r = physics.brownian_coefficients(
            self._param("length"),
            self._param("diameter"),
            self._param("viscosity"),
            self._param("temperature"),
        )
        return ca.Function(
            "plant_noise", [self.P], [ca.sqrt(2.0 * d_t), ca.sqrt(2.0 * d_r)], ["P"], ["st", "sr"]
        )

    def functions(self) -> list[ca.Function]:
        return [self.rk4, self.fields, self.noise_scales]


def integrate_reference(
    structure: Structure,
    x0: np.ndarray,
    voltages: np.ndarray,
    params: np.ndarray,
    dt: float,
    substeps: int,
    ac_scale: float = 1.0,
) -> np.ndarray:
    """Noise-free trajectory from the CasADi RK4 itself: X after each of len(voltages) steps."""
    rk4 = PlantModel(structure).rk4
    h = dt / substeps
    x = np.asarray(x0, dtype=float)
    out = np.empty((len(voltages), structure.n_states))
    for k, u in enumerate(voltages):
        for _ in range(substeps):
            x = physics.as_array(rk4(x, u, ac_scale, params, h))
        out[k] = x
    return out
