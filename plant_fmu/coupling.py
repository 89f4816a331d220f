"""The electrode array's electrostatics solved together: a Galerkin moment method on the disks.

Superposing isolated-disk solutions leaves a neighbour that should sit at 0 V at about 0.16 V per
volt of its neighbour (300 um pitch, 75 um radius). Here every disk carries the modes of
``physics.DISK_MODES`` (its charge density f / sqrt(a^2 - rho^2), f = 1, dx, dy), and the mode
amplitudes alpha are chosen so that each disk's potential, tested against every mode of that disk,
is its own electrode's voltage:

    G alpha = B u,   G[(i, p), (k, m)] = int_disk_i sigma_p phi_m^(k) dA,   B[(i, p), j] = delta_ij int sigma_p dA

so alpha = X u with X = G^-1 B, computed once per geometry: it depends only on the array's shape
and pitch / radius (not on the height, nor on the fluid). Electrode j's unit-voltage field is then
E_j(r) = sum_k sum_m X[(k, m), j] F_m(r - c_k), F the modes' closed-form fields: still linear in the
voltages and a closed form at every point.

The integrals over a disk use rho = a sin(v), which cancels the density's 1 / sqrt(a^2 - rho^2):
Gauss-Legendre in v and the trapezoidal rule in the angle (exact for the angular harmonics here).
Lengths are in units of the radius inside, so G is well scaled; X's tilt rows come out per metre.
"""

from __future__ import annotations

import math
from functools import lru_cache

import casadi as ca
import numpy as np

from plant_fmu import physics

__all__ = ["coupling_matrix", "mode_fields_function"]

N_RADIAL = 16  # Gauss points in v (rho = a sin v); the matrix is converged to 1e-15 at 16 x 32
N_ANGLE = 32


def _disk_quadrature() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (x, y) on the unit disk and weights w with sum w f g = int f / sqrt(1 - rho^2) g dA."""
    t, wt = np.polynomial.legendre.leggauss(N_RADIAL)
    v, wv = (t + 1) * np.pi / 4, wt * np.pi / 4
    phi = np.arange(N_ANGLE) * 2 * np.pi / N_ANGLE
    V, PHI = np.meshgrid(v, phi, indexing="ij")
    rho = np.sin(V)
    w = (wv[:, None] * (2 * np.pi / N_ANGLE) * rho).ravel()  # rho dv dphi: the density's root cancels
    return (rho * np.cos(PHI)).ravel(), (rho * np.sin(PHI)).ravel(), w


@lru_cache(maxsize=1)
def _unit_potentials() -> ca.Function:
    """(dx, dy) -> potentials of the unit-radius modes at z = 0 (outside the disk), mapped form."""
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    return ca.Function("modes", [x, y], [ca.vertcat(*physics.disk_mode_potentials(x, y, 0.0, 1.0))])


def _on_disk(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The modes' potentials on their own unit disk (K, points): pi^2, (pi^2/2) x, (pi^2/2) y."""
    return np.vstack([np.full_like(x, math.pi**2), 0.5 * math.pi**2 * x, 0.5 * math.pi**2 * y])


@lru_cache(maxsize=32)
def coupling_matrix(rows: int, cols: int, pitch_over_radius: float, modes: int = 3) -> np.ndarray:
    """X (M K x M) in units of the radius: column j holds every disk's mode amplitudes with
    electrode j at 1 V and the others at 0 V, rows (disk, mode) disk-major. ``modes`` K: 3 (the
    uniform mode and the tilts) or 1 (the uniform mode alone, each disk's charge rescaled).

    Scale to SI with ``si_coupling``. A single disk gives [1 / pi^2, 0, 0].
    """
    if modes not in (1, 3):
        raise ValueError(f"modes must be 1 or 3, got {modes!r}")
    K = modes
    centres = np.array(physics.electrode_centres(rows, cols, float(pitch_over_radius)), dtype=float)
    M = len(centres)
    xq, yq, wq = _disk_quadrature()
    density = np.vstack([np.ones_like(xq), xq, yq])[:K]  # f_p at the points
    test = density * wq  # (K, Q)
    pots = _unit_potentials().map(xq.size)
    G = np.zeros((M * K, M * K))
    for i in range(M):
        for k in range(M):
            if i == k:
                phi = _on_disk(xq, yq)[:K]
            else:
                dx, dy = xq + centres[i, 0] - centres[k, 0], yq + centres[i, 1] - centres[k, 1]
                phi = np.asarray(pots(dx, dy))[:K]
            G[i * K:(i + 1) * K, k * K:(k + 1) * K] = test @ phi.T
    B = np.zeros((M * K, M))
    for j in range(M):
        B[j * K:(j + 1) * K, j] = test.sum(axis=1)
    return np.linalg.solve(G, B)


def si_coupling(rows: int, cols: int, pitch: float, radius: float, modes: int = 3) -> np.ndarray:
    """``coupling_matrix`` for lengths in metres: the tilt rows per metre (their f is dx, dy)."""
    X = coupling_matrix(rows, cols, round(float(pitch) / float(radius), 12), modes)
    scale = np.tile([1.0, 1.0 / radius, 1.0 / radius][:modes], rows * cols)
    return X * scale[:, None]


def mode_fields_function(rows: int, cols: int, pitch: float, radius: float, height: float,
                         modes: int = 3) -> ca.Function:  # fmt: skip
    """(x, y) -> F (2 x M K): every disk's mode fields at a point (m, V/m per unit amplitude)."""
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    ex, ey = [], []
    for cx, cy in physics.electrode_centres(rows, cols, pitch):
        for fx, fy in physics.disk_mode_fields(x - cx, y - cy, height, radius)[:modes]:
            ex.append(fx)
            ey.append(fy)
    return ca.Function("mode_fields", [x, y], [ca.vertcat(ca.horzcat(*ex), ca.horzcat(*ey))])
