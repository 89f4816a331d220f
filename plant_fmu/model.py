"""The plant model of one device configuration, assembled from ``physics``.

A configuration is fixed by its structure: electrode rows and columns and the number of wires.
Everything physical is a parameter vector ``P`` whose layout is given here once and shared by the
generated C (through ``config.h``) and the Python reference integration.

State ``X = [x_1..x_n, y_1..y_n, theta_1..theta_n]`` (m, rad), input ``U`` the electrode voltages
(row-major, V), ``s_ac`` the AC amplitude relative to nominal. ``C`` is the chip's coupling (every
conductor's charge-mode amplitudes per volt of each electrode, ``plant_fmu.coupling``): the FMU
computes it once, at initialisation, with ``PlantModel.coupling`` from P and its field model, and
every other function takes it as an argument.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from plant_fmu import coupling, physics
from plant_fmu.chip import AC_ELECTRODES, COVERS, MAX_SOLVED_CONDUCTORS, MAX_STRUCTURE_SIZE, MAX_SUBSTEPS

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
    "ac_electrode_radius",
    "ac_electrode_gap",
    "cover_height",
)

# Global parameters a structure without AC electrodes does not read: their defaults, which any
# parameter mapping may leave out.
OPTIONAL_PARAMS = {"ac_electrode_radius": 150e-6, "ac_electrode_gap": 75e-6, "cover_height": 300e-6}


# A cover's letter in a structure's tag (none: no letter).
COVER_TAGS = {"none": "", "grounded": "g", "insulating": "i"}
_TAG = re.compile(r"r(\d+)c(\d+)w(\d+)(q?)([" + "".join(COVER_TAGS.values()) + "]?)")


@dataclass(frozen=True)
class Structure:
    """What fixes an FMU: the array size, the number of wires, whether the four AC electrodes are
    conductors of the DC problem (held at 0 V DC) and the channel's cover (``chip.COVERS``)."""

    rows: int
    cols: int
    n_wires: int
    ac_electrodes: bool = False
    cover: str = "none"

    def __post_init__(self) -> None:
        for name in ("rows", "cols", "n_wires"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1 or value > MAX_STRUCTURE_SIZE:
                raise ValueError(f"{name} must be an integer in 1..{MAX_STRUCTURE_SIZE}, got {value!r}")
        if not isinstance(self.ac_electrodes, bool):
            raise ValueError(f"ac_electrodes must be a bool, got {self.ac_electrodes!r}")
        if self.cover not in COVERS:
            raise ValueError(f"cover must be one of {COVERS}, got {self.cover!r}")

    @property
    def n_disks(self) -> int:
        """Conductors of the DC problem: the electrodes, then the AC electrodes if present."""
        return self.n_electrodes + (len(AC_ELECTRODES) if self.ac_electrodes else 0)

    @property
    def solvable(self) -> bool:
        """Whether the FMU can solve its conductors together (chip.MAX_SOLVED_CONDUCTORS)."""
        return self.n_disks <= MAX_SOLVED_CONDUCTORS

    @property
    def coupling_shape(self) -> tuple[int, int]:
        return (self.n_disks * coupling.MODES, self.n_electrodes)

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
        """r<rows>c<cols>w<wires>, then q with the AC electrodes and the cover's letter (COVER_TAGS)."""
        return f"r{self.rows}c{self.cols}w{self.n_wires}" + ("q" if self.ac_electrodes else "") + COVER_TAGS[self.cover]

    @classmethod
    def from_tag(cls, tag: str) -> Structure:
        """The structure whose ``tag`` this is; ValueError for any other string."""
        m = _TAG.fullmatch(tag)
        if m:
            cover = {letter: name for name, letter in COVER_TAGS.items()}[m[5]]
            s = cls(int(m[1]), int(m[2]), int(m[3]), m[4] == "q", cover)
            if s.tag == tag:  # no leading zeros: one tag per structure
                return s
        raise ValueError(f"{tag!r} is not a structure's tag: r<rows>c<cols>w<wires>, then q with the AC electrodes "
                         f"and g or i with a grounded or an insulating cover")  # fmt: skip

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
        p[structure.param_offset(name)] = float(values[name] if name in values else OPTIONAL_PARAMS[name])
    return p


def rk4_step(f, x, h):
    """One classic RK4 step of dx/dt = f(x): the one integrator of the plant and the controllers."""
    k1 = f(x)
    k2 = f(x + 0.5 * h * k1)
    k3 = f(x + 0.5 * h * k2)
    k4 = f(x + h * k3)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


# RK4 resolves the fastest heading relaxation, kappa (eps/mu) |E|^2: h * rate stays within this
# (2.78 is RK4's stability limit; 0.2 keeps 1e-3 um and 1e-4 rad against 1,000 substeps at 700 V
# in oil and 200 V in water), and a step takes at most chip.MAX_SUBSTEPS.
STIFF_H_RATE = 0.2

# What one wire's dynamics read besides its own state and parameters (s_ac is an input).
_WIRE_GLOBALS = ("pitch", "electrode_radius", "ac_electrode_radius", "ac_electrode_gap", "height", "cover_height",
                 "relative_permittivity", "viscosity", "omega_ac", "s_ac")


class PlantModel:
    """Symbolic plant of one structure: right-hand side, RK4 substep, outputs, noise scales."""

    def __init__(self, structure: Structure) -> None:
        self.structure = structure
        s = structure
        self.P = ca.SX.sym("P", s.n_params)  # for the parameter-only functions (noise scales)

    def _param(self, name: str, P=None):
        """Parameter name out of P (default: the symbolic P): an n-vector for wire parameters."""
        P = self.P if P is None else P
        off = self.structure.param_offset(name)
        if name in WIRE_PARAMS:
            return P[off : off + self.structure.n_wires]
        return P[off]

    def _ac(self, glob) -> tuple:
        """The AC electrodes' (radius, gap) if the structure has them as conductors, else Nones."""
        if self.structure.ac_electrodes:
            return glob["ac_electrode_radius"], glob["ac_electrode_gap"]
        return None, None

    def _disks(self, glob) -> tuple[list, list]:
        s = self.structure
        return physics.chip_disks(s.rows, s.cols, glob["pitch"], glob["electrode_radius"], *self._ac(glob))

    def _wire(self, with_stiffness: bool) -> ca.Function:
        """One wire: (x, y, theta), its (zeta_par, zeta_perp, epsilon, kappa), the conductors'
        mode amplitudes alpha = C U and the fluid and geometry -> (vx, vy, omega, Ex, Ey[,
        stiffness]). Mapped over the wires, it makes the plant's C a loop over wires rather than
        one unrolled expression per wire; alpha is computed once per call, outside the loop."""
        s = self.structure
        xyt, wp = ca.SX.sym("xyt", 3), ca.SX.sym("wp", 4)
        alpha, g = ca.SX.sym("alpha", s.coupling_shape[0]), ca.SX.sym("g", len(_WIRE_GLOBALS))
        glob = dict(zip(_WIRE_GLOBALS, ca.vertsplit(g)))
        centres, radii = self._disks(glob)
        F = physics.mode_fields(xyt[0], xyt[1], centres, radii, glob["height"], coupling.MODES, s.cover,
                                glob["cover_height"])  # fmt: skip
        e = ca.mtimes(F, alpha)
        eps_f = physics.permittivity(glob["relative_permittivity"])
        mu = glob["viscosity"]
        vx, vy = physics.velocity(xyt[2], e[0], e[1], wp[0], wp[1], eps_f, mu)
        om = physics.rotation_rate(xyt[2], e[0], e[1], wp[2], wp[3], glob["omega_ac"], glob["s_ac"], eps_f, mu)
        out = [vx, vy, om, e[0], e[1]]
        if with_stiffness:  # how fast the heading relaxes (1/s): what an explicit step must resolve
            out.append(ca.fabs(ca.jacobian(om, xyt[2])))
        name = "plant_wire_stiffness" if with_stiffness else "plant_wire"
        return ca.Function(name, [xyt, wp, alpha, g], [ca.vertcat(*out)], ["xyt", "wp", "alpha", "g"], ["out"],
                           {"cse": True})  # fmt: skip

    @cached_property
    def wire(self) -> ca.Function:
        """One wire's (vx, vy, omega, Ex, Ey, stiffness); see ``_wire``."""
        return self._wire(True)

    def _wires(self, with_stiffness: bool = False) -> ca.Function:
        # serial map: a loop in C; alpha and the globals are shared by every wire
        f = self.wire if with_stiffness else self._wire_motion
        return f.map(f.name() + "s", "serial", self.structure.n_wires, [2, 3], [])

    @cached_property
    def _wire_motion(self) -> ca.Function:
        return self._wire(False)

    def _wire_inputs(self, U, s_ac, P, C) -> tuple:
        """What every wire shares, formed once per call (per RK4 substep, not per stage): the
        per-wire parameters, alpha = C U and the globals."""
        n = self.structure.n_wires
        wp = ca.vertcat(*[ca.reshape(self._param(k, P), 1, n) for k in ("zeta_par", "zeta_perp", "epsilon", "kappa")])
        g = ca.vertcat(*[s_ac if k == "s_ac" else self._param(k, P) for k in _WIRE_GLOBALS])
        return wp, ca.mtimes(C, U), g

    def _wire_outputs(self, X, U, s_ac, P, C, with_stiffness: bool = False, shared=None):
        """(5 or 6, n): vx, vy, omega, Ex, Ey [and the heading's stiffness] of every wire."""
        wp, alpha, g = shared or self._wire_inputs(U, s_ac, P, C)
        return self._wires(with_stiffness)(ca.reshape(X, self.structure.n_wires, 3).T, wp, alpha, g)

    def _rhs_expr(self, X, U, s_ac, P, C, shared=None):
        out = self._wire_outputs(X, U, s_ac, P, C, shared=shared)
        return ca.vertcat(out[0, :].T, out[1, :].T, out[2, :].T)

    @cached_property
    def _mx(self):
        s = self.structure
        return (ca.MX.sym("X", s.n_states), ca.MX.sym("U", s.n_electrodes), ca.MX.sym("s_ac"),
                ca.MX.sym("P", s.n_params), ca.MX.sym("h"), ca.MX.sym("C", *s.coupling_shape))  # fmt: skip

    @cached_property
    def coupling(self) -> ca.Function:
        """(P, electrostatics) -> C: the coupling of ELECTROSTATICS[electrostatics] for P's geometry.

        The array solved together (1) or isolated disks superposed (0), the AC electrodes among
        the conductors when the structure has them; computed once, at the FMU's initialisation.
        """
        s = self.structure
        P, model = ca.MX.sym("P", s.n_params), ca.MX.sym("electrostatics")
        glob = {k: self._param(k, P) for k in GLOBAL_PARAMS}
        superposed = ca.DM(coupling.superposition_coupling(s.n_disks, s.n_electrodes))
        if not s.solvable:  # plant.c refuses electrostatics = 1 for it (CAN_SOLVE in config.h)
            return ca.Function("plant_coupling", [P, model], [ca.MX(superposed)], ["P", "electrostatics"], ["C"])
        solved = coupling.chip_coupling(s.rows, s.cols, glob["pitch"], glob["electrode_radius"], *self._ac(glob),
                                        coupling.MODES, s.cover, glob["cover_height"])  # fmt: skip
        C = ca.if_else(model == coupling.ELECTROSTATICS.index("array"), solved, superposed)
        return ca.Function("plant_coupling", [P, model], [C], ["P", "electrostatics"], ["C"])

    @cached_property
    def rhs(self) -> ca.Function:
        X, U, s_ac, P, _, C = self._mx
        return ca.Function("plant_rhs", [X, U, s_ac, P, C], [self._rhs_expr(X, U, s_ac, P, C)],
                           ["X", "U", "s_ac", "P", "C"], ["Xdot"])  # fmt: skip

    @cached_property
    def rk4(self) -> ca.Function:
        """One classic RK4 substep of length h with U and s_ac held."""
        X, U, s_ac, P, h, C = self._mx
        shared = self._wire_inputs(U, s_ac, P, C)
        x_next = rk4_step(lambda x: self._rhs_expr(x, U, s_ac, P, C, shared), X, h)
        return ca.Function("plant_rk4", [X, U, s_ac, P, h, C], [x_next], ["X", "U", "s_ac", "P", "h", "C"],
                           ["X_next"])  # fmt: skip

    @cached_property
    def stiffness(self) -> ca.Function:
        """The largest heading relaxation rate |d omega_i / d theta_i| over the wires, 1/s."""
        X, U, s_ac, P, _, C = self._mx
        out = self._wire_outputs(X, U, s_ac, P, C, with_stiffness=True)
        return ca.Function("plant_stiffness", [X, U, s_ac, P, C], [ca.mmax(out[5, :])],
                           ["X", "U", "s_ac", "P", "C"], ["rate"])  # fmt: skip

    @cached_property
    def fields(self) -> ca.Function:
        X, U, _, P, _, C = self._mx
        out = self._wire_outputs(X, U, ca.MX(1.0), P, C)
        return ca.Function("plant_fields", [X, U, P, C], [out[3, :].T, out[4, :].T], ["X", "U", "P", "C"],
                           ["Ex", "Ey"])  # fmt: skip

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

    @cached_property
    def fields_jvp(self) -> ca.Function:
        """d(Ex, Ey) for a change dU of the voltages at the current poses: the FMU's directional
        derivative of its field outputs with respect to its input u (linear in U: exact)."""
        X, U, _, P, _, C = self._mx
        dU = ca.MX.sym("dU", self.structure.n_electrodes)
        out = self._wire_outputs(X, U, ca.MX(1.0), P, C)
        ex, ey = out[3, :].T, out[4, :].T
        return ca.Function("plant_fields_jvp", [X, U, P, dU, C], [ca.jtimes(ex, U, dU), ca.jtimes(ey, U, dU)],
                           ["X", "U", "P", "dU", "C"], ["dEx", "dEy"])  # fmt: skip

    def functions(self) -> list[ca.Function]:
        return [self.rk4, self.fields, self.fields_jvp, self.noise_scales, self.stiffness, self.coupling]


def integrate_reference(
    structure: Structure,
    x0: np.ndarray,
    voltages: np.ndarray,
    params: np.ndarray,
    dt: float,
    substeps: int,
    ac_scale: float = 1.0,
    field: str = "array",
) -> np.ndarray:
    """Noise-free trajectory from the CasADi RK4 itself: X after each of len(voltages) steps."""
    model = PlantModel(structure)
    C = model.coupling(params, coupling.ELECTROSTATICS.index(field))
    x = np.asarray(x0, dtype=float)
    out = np.empty((len(voltages), structure.n_states))
    for k, u in enumerate(voltages):
        n = substeps_for(float(model.stiffness(x, u, ac_scale, params, C)), dt, substeps)
        for _ in range(n):
            x = physics.as_array(model.rk4(x, u, ac_scale, params, dt / n, C))
        out[k] = x
    return out


def substeps_for(rate: float, step: float, minimum: int) -> int:
    """RK4 substeps of one step: the parameter's minimum, or as many as keep h * rate within
    STIFF_H_RATE (rate the fastest heading relaxation at the step's start), at most MAX_SUBSTEPS.
    The FMU's plant.c applies the same rule with the same constants (config.h)."""
    need = math.ceil(step * rate / STIFF_H_RATE) if math.isfinite(rate) else 0
    return int(min(MAX_SUBSTEPS, max(minimum, need)))
