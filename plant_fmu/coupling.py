"""The electrode array's electrostatics solved together: a Galerkin moment method on the disks.

Superposing isolated-disk solutions leaves a neighbour that should sit at 0 V at about 0.16 V per
volt of its neighbour (300 um pitch, 75 um radius). Here every disk carries the modes of
``physics.DISK_MODES`` (its charge density f / sqrt(b^2 - rho^2), f = 1, dx, dy), and the mode
amplitudes alpha are chosen so that each disk's potential, tested against every mode of that disk,
is its own conductor's voltage:

    G alpha = B u,   G[(i, p), (k, m)] = int_disk_i sigma_p phi_m^(k) dA,   B[(i, p), j] = delta_ij int sigma_p dA

so alpha = X u with X = G^-1 B, computed once per geometry: it depends only on the disks' centres
and radii in units of the electrode radius (not on the height, nor on the fluid). The first M
disks are the driven electrodes; any further disk is a conductor held at 0 V (an AC electrode).
Electrode j's unit-voltage field is E_j(r) = sum_k sum_m X[(k, m), j] F_m(r - c_k), F the modes'
closed-form fields (``physics.coupled_field_gain``): linear in the voltages, a closed form at every
point.

X is one CasADi function (``coupling_function``) that the plant FMU's C is generated from and that
Python evaluates for the controllers, so both compute it the same way. The integrals over a disk
use rho = b sin(v), which cancels the density's 1 / sqrt(b^2 - rho^2): Gauss-Legendre in v and the
trapezoidal rule in the angle (exact for the angular harmonics here).
"""

from __future__ import annotations

import math
from functools import lru_cache

import casadi as ca
import numpy as np

from plant_fmu import physics

__all__ = ["ELECTROSTATICS", "array_field_gain", "chip_coupling", "coupling_function", "coupling_matrix",
           "si_coupling", "superposition_coupling", "mode_fields_function"]

# How the plant and the controllers compute the DC field (the FMU parameter electrostatics is the index):
# isolated disks superposed (the old model), or the chip's conductors solved together.
ELECTROSTATICS = ("superposition", "array")

N_RADIAL = 16  # Gauss points in v (rho = b sin v); the matrix is converged to 1e-15 at 16 x 32
N_ANGLE = 32
MODES = len(physics.DISK_MODES)


def _disk_quadrature() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (x, y) on the unit disk and weights w with sum w f g = int f / sqrt(1 - rho^2) g dA."""
    t, wt = np.polynomial.legendre.leggauss(N_RADIAL)
    v, wv = (t + 1) * np.pi / 4, wt * np.pi / 4
    phi = np.arange(N_ANGLE) * 2 * np.pi / N_ANGLE
    V, PHI = np.meshgrid(v, phi, indexing="ij")
    rho = np.sin(V)
    w = (wv[:, None] * (2 * np.pi / N_ANGLE) * rho).ravel()  # rho dv dphi: the density's root cancels
    return (rho * np.cos(PHI)).ravel(), (rho * np.sin(PHI)).ravel(), w


def _tests(K: int, b) -> tuple:
    """Disk of radius b: its quadrature points (x, y) and the test rows f_p w (K, Q), CasADi."""
    xq, yq, wq = _disk_quadrature()
    x, y = b * ca.DM(xq).T, b * ca.DM(yq).T
    rows = [ca.DM(wq).T, x * ca.DM(wq).T, y * ca.DM(wq).T][:K]
    return x, y, b * ca.vertcat(*rows)  # the weight's rho = b sin v brings one factor b


@lru_cache(maxsize=4)
def _point_potentials(K: int) -> ca.Function:
    """(x, y, z, b) -> the first K unit-mode potentials of a disk of radius b at (x, y, z)."""
    x, y, z, b = ca.SX.sym("x"), ca.SX.sym("y"), ca.SX.sym("z"), ca.SX.sym("b")
    pots = physics.disk_mode_potentials(x, y, z, b)[:K]
    return ca.Function("mode_potentials", [x, y, z, b], [ca.vertcat(*pots)])


@lru_cache(maxsize=8)
def _pair_block(K: int, cover: str) -> ca.Function:
    """(dx, dy, b_i, b_k, H) -> the transpose of G's K x K block of disk i (centre at (dx, dy)
    from disk k's) tested against disk k's mode potentials, the cover's images of disk k summed in.

    A disk against itself is the same call with dx = dy = 0: on its own disk T = 0, theta =
    atan(a / 0) = pi / 2, and the closed forms give the modes' potentials there, pi^2 and
    (pi^2 / 2) dx, (pi^2 / 2) dy. Under an insulating cover each image's uniform mode loses its
    charge's 1 / |Z| (2 pi b_k / |2 n H|), and the images beyond the last pair are two lines of
    charge 1 / (2 H) per unit charge, their potentials less 1 / Z:
    2 (1 / 2H) ln(2 Z0 / (Z0 + R0)), Z0 = (2N + 1) H.
    """
    dx, dy, bi, bk, H = (ca.MX.sym(n) for n in ("dx", "dy", "bi", "bk", "H"))
    x, y, test = _tests(K, bi)
    images = [(0, 1.0)] + (physics.cover_images(cover) if cover != "none" else [])
    pots = _point_potentials(K).map(N_RADIAL * N_ANGLE, "serial")
    phi = 0
    for n, w in images:
        phi = phi + w * pots(x + dx, y + dy, 2.0 * n * H, bk)  # K x Q
    block = ca.mtimes(test, phi.T)
    if cover == "insulating":
        charge = 2.0 * math.pi * bk
        less = sum(w / (2.0 * abs(n)) for n, w in images if n) * charge / H  # the images' 1 / |Z|
        z0 = (2 * physics.COVER_IMAGES + 1) * H
        r0 = ca.sqrt((x + dx) ** 2 + (y + dy) ** 2 + z0**2)
        far = charge * (1.0 / H) * ca.log(2.0 * z0 / (z0 + r0))  # 1 x Q
        block = block + ca.horzcat(ca.mtimes(test, far.T) - less * ca.sum2(test), ca.MX(K, K - 1))
    return ca.Function("pair_block", [dx, dy, bi, bk, H], [block.T])


@lru_cache(maxsize=8)
def _block_column(K: int, D: int, cover: str) -> ca.Function:
    """(x_k, y_k, b_k, cx, cy, b, H) -> block column k of G (D K x K): every disk i against disk
    k's modes, one above the other."""
    xk, yk, bk, H = ca.MX.sym("xk"), ca.MX.sym("yk"), ca.MX.sym("bk"), ca.MX.sym("H")
    cx, cy, b = ca.MX.sym("cx", 1, D), ca.MX.sym("cy", 1, D), ca.MX.sym("b", 1, D)
    side_by_side = _pair_block(K, cover).map("pairs", "serial", D, [3, 4], [])(cx - xk, cy - yk, b, bk, H)  # B(i, k)^T
    return ca.Function("block_column", [xk, yk, bk, cx, cy, b, H], [side_by_side.T])


@lru_cache(maxsize=32)
def coupling_function(n_disks: int, n_driven: int, modes: int = MODES, cover: str = "none") -> ca.Function:
    """(cx, cy, b[, H]) -> X (n_disks K x n_driven), every length in units of the electrode radius.

    cx, cy, b: the disks' centres and radii (n_disks each), the driven electrodes first; H the
    cover's height when there is one (``physics.COVERS``). Column j holds every disk's mode
    amplitudes with electrode j at 1 V and every other conductor at 0 V, rows (disk, mode)
    disk-major. ``modes`` K: 3 (the uniform mode and the tilts) or 1 (the uniform mode alone).

    Under an insulating cover nothing fixes the potential far down the channel: the conductors'
    charges sum to zero and all of them float together by one constant, an extra unknown. That
    neutrality also makes the images' subtracted 1 / Z exact.

    G is assembled as mapped block columns: no code per block and no index tables, so the
    generated C stays small for any number of disks.
    """
    if modes not in (1, MODES):
        raise ValueError(f"modes must be 1 or {MODES}, got {modes!r}")
    if not 1 <= n_driven <= n_disks:
        raise ValueError(f"need 1 <= n_driven <= n_disks, got {n_driven} of {n_disks}")
    if cover not in physics.COVERS:
        raise ValueError(f"cover must be one of {physics.COVERS}, got {cover!r}")
    K, D = modes, n_disks
    cx, cy, b, H = ca.MX.sym("cx", D), ca.MX.sym("cy", D), ca.MX.sym("b", D), ca.MX.sym("H")
    covered = cover != "none"
    columns = _block_column(K, D, cover).map("columns", "serial", D, [3, 4, 5, 6], [])
    G = columns(cx.T, cy.T, b.T, cx.T, cy.T, b.T, H if covered else 1.0)  # no cover: H is not read
    # each disk's uniform mode: its test integral and its charge are int 1 / sqrt(b^2 - rho^2) dA
    # = 2 pi b (the tilts': 0); one sparse product each, not an assignment per disk
    uniform = ca.DM.triplet([i * K for i in range(D)], list(range(D)), ca.DM.ones(D), D * K, D)
    charge = ca.mtimes(uniform, 2.0 * math.pi * b)  # (D K) x 1
    B = ca.mtimes(uniform[:, :n_driven], ca.diag(2.0 * math.pi * b[:n_driven]))
    if cover == "insulating":  # the floating constant's column and the neutrality row
        G = ca.blockcat([[G, -charge], [charge.T, ca.MX(1, 1)]])
        B = ca.vertcat(B, ca.MX(1, n_driven))
        X = ca.solve(G, B, "qr")[: D * K, :]
    else:
        X = ca.solve(G, B, "qr")
    return ca.Function("coupling", [cx, cy, b] + [H] * covered, [X], ["cx", "cy", "b"] + ["H"] * covered, ["X"])


def grid_disks(rows: int, cols: int, pitch_over_radius) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centres and radii of a rows x cols array in units of the electrode radius, row-major."""
    c = np.array(physics.electrode_centres(rows, cols, float(pitch_over_radius)), dtype=float)
    return c[:, 0], c[:, 1], np.ones(len(c))


@lru_cache(maxsize=32)
def coupling_matrix(rows: int, cols: int, pitch_over_radius: float, modes: int = MODES) -> np.ndarray:
    """X (M K x M) of a rows x cols array in units of the radius (``coupling_function``).

    Scale to SI with ``si_coupling``. A single disk gives [1 / pi^2, 0, 0].
    """
    M = rows * cols
    return np.asarray(coupling_function(M, M, modes)(*grid_disks(rows, cols, pitch_over_radius)))


def si_scale(radius, n_disks: int, modes: int = MODES):
    """Row factors that turn X in radius units into SI: the tilt rows per metre (their f is dx, dy)."""
    return ca.repmat(ca.vertcat(1.0, 1.0 / radius, 1.0 / radius)[:modes], n_disks, 1)


def si_coupling(rows: int, cols: int, pitch: float, radius: float, modes: int = MODES) -> np.ndarray:
    """``coupling_matrix`` for lengths in metres."""
    X = coupling_matrix(rows, cols, round(float(pitch) / float(radius), 12), modes)
    return X * np.asarray(si_scale(float(radius), rows * cols, modes)).ravel()[:, None]


def chip_coupling(rows: int, cols: int, pitch, radius, ac_radius=None, ac_gap=None, modes: int = MODES,
                  cover: str = "none", cover_height=None):  # fmt: skip
    """X in SI for the chip's conductors (``physics.chip_disks``): the array, and the four AC
    electrodes at 0 V when ac_radius is given, under a cover of a kind of ``physics.COVERS`` at
    cover_height. CasADi: numbers give a DM, MX symbols an MX."""
    centres, radii = physics.chip_disks(rows, cols, pitch, radius, ac_radius, ac_gap)
    D, M = len(centres), rows * cols
    cx, cy = (ca.vertcat(*[c[k] for c in centres]) / radius for k in (0, 1))
    args = [cx, cy, ca.vertcat(*radii) / radius] + ([cover_height / radius] if cover != "none" else [])
    X = coupling_function(D, M, modes, cover)(*args)
    return X * ca.repmat(si_scale(radius, D, modes), 1, M)


@lru_cache(maxsize=64)
def _numeric_coupling(rows: int, cols: int, pitch: float, radius: float, ac_radius, ac_gap, cover: str,
                      cover_height) -> np.ndarray:  # fmt: skip
    return np.asarray(chip_coupling(rows, cols, pitch, radius, ac_radius, ac_gap, MODES, cover, cover_height))


def array_field_gain(x, y, rows: int, cols: int, pitch: float, radius: float, height: float,
                     field: str = "array", ac_radius: float | None = None, ac_gap: float | None = None,
                     cover: str = "none", cover_height: float | None = None):  # fmt: skip
    """Field per volt of every electrode at (x, y), 2 x M, under a field model of ELECTROSTATICS for a
    chip of given (numeric) geometry: what the controllers predict with and the plots draw. With
    "superposition" neither the AC electrodes nor the cover play a part (an isolated disk knows no
    other conductor)."""
    if field not in ELECTROSTATICS:
        raise ValueError(f"field must be one of {ELECTROSTATICS}, got {field!r}")
    if field == "superposition":
        return physics.field_gain(x, y, rows, cols, pitch, radius, height)
    X = _numeric_coupling(rows, cols, float(pitch), float(radius), ac_radius, ac_gap, cover, cover_height)
    centres, radii = physics.chip_disks(rows, cols, pitch, radius, ac_radius, ac_gap)
    return physics.coupled_field_gain(x, y, centres, radii, height, ca.DM(X), MODES, cover, cover_height)


def superposition_coupling(n_disks: int, n_driven: int, modes: int = MODES) -> np.ndarray:
    """The X that reproduces superposition of isolated disks: each electrode's own uniform mode at
    1 / pi^2 per volt, nothing induced anywhere (``physics.disk_field`` is that mode over pi^2)."""
    X = np.zeros((n_disks * modes, n_driven))
    X[np.arange(n_driven) * modes, np.arange(n_driven)] = 1.0 / math.pi**2
    return X


def mode_fields_function(rows: int, cols: int, pitch: float, radius: float, height: float,
                         modes: int = MODES) -> ca.Function:  # fmt: skip
    """(x, y) -> F (2 x M K): every disk's mode fields at a point (m, V/m per unit amplitude)."""
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    centres = physics.electrode_centres(rows, cols, pitch)
    F = physics.mode_fields(x, y, centres, [radius] * len(centres), height, modes)
    return ca.Function("mode_fields", [x, y], [F])
