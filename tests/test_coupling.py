"""The disk modes' closed forms and the array's moment method (plant_fmu.coupling): pure numerics,
checked against independent quadrature and against the conductors' boundary conditions."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from plant_fmu import physics
from plant_fmu.coupling import coupling_matrix, mode_fields_function, si_coupling

A = 75e-6
_x, _y, _z = ca.SX.sym("x"), ca.SX.sym("y"), ca.SX.sym("z")
_pots = ca.vertcat(*physics.disk_mode_potentials(_x, _y, _z, A))
_flds = ca.vertcat(*[c for f in physics.disk_mode_fields(_x, _y, _z, A) for c in f])
MODES = ca.Function("modes", [_x, _y, _z], [_pots, _flds, ca.jacobian(_pots, ca.vertcat(_x, _y))])


def _quadrature_potential(f: str, X: float, Y: float, Z: float, nv: int = 200, nphi: int = 400) -> float:
    """The potential of density f / sqrt(a^2 - rho^2) over the disk, summed directly."""
    t, w = np.polynomial.legendre.leggauss(nv)
    v, wv = (t + 1) * np.pi / 4, w * np.pi / 4
    phi = np.arange(nphi) * 2 * np.pi / nphi
    V, PHI = np.meshgrid(v, phi, indexing="ij")
    rho = A * np.sin(V)
    xs, ys = rho * np.cos(PHI), rho * np.sin(PHI)
    dens = {"uniform": np.ones_like(xs), "tilt_x": xs, "tilt_y": ys}[f]
    dist = np.sqrt((X - xs) ** 2 + (Y - ys) ** 2 + Z**2)
    return float(np.sum(wv[:, None] * (2 * np.pi / nphi) * dens * rho / dist))


@pytest.mark.parametrize("point", [(60e-6, 40e-6, 100e-6), (0.0, 0.0, 100e-6), (310e-6, -120e-6, 100e-6),
                                   (-90e-6, 20e-6, 30e-6), (200e-6, 0.0, 0.0)])  # fmt: skip
def test_mode_potentials_equal_their_densities_summed_directly(point):
    pots = np.asarray(MODES(*point)[0]).ravel()
    for k, name in enumerate(physics.DISK_MODES):
        direct = _quadrature_potential(name, *point)
        assert pots[k] == pytest.approx(direct, rel=1e-9, abs=1e-12 * abs(pots[0])), name


@pytest.mark.parametrize("point", [(60e-6, 40e-6, 100e-6), (0.0, 0.0, 100e-6), (1e-9, -1e-9, 100e-6),
                                   (400e-6, 250e-6, 100e-6)])  # fmt: skip
def test_mode_fields_are_minus_the_gradient_and_finite_on_the_axis(point):
    _, fields, jac = (np.asarray(v) for v in MODES(*point))
    fields = fields.reshape(3, 2)
    assert np.all(np.isfinite(fields))
    assert np.allclose(fields, -jac, rtol=1e-12, atol=1e-12 * np.abs(fields).max())


def test_uniform_mode_is_the_isolated_disk():
    ex, ey = physics.disk_field(_x, _y, _z, A)
    f = ca.Function("f", [_x, _y, _z], [ex, ey])
    for point in [(60e-6, 40e-6, 100e-6), (250e-6, -80e-6, 100e-6)]:
        got = np.asarray(MODES(*point)[1]).ravel()[:2] / math.pi**2
        assert np.allclose(got, [float(v) for v in f(*point)], rtol=1e-13)


def test_one_disk_is_the_isolated_disk_and_the_matrix_converges():
    assert np.allclose(coupling_matrix(1, 1, 4.0).ravel(), [1 / math.pi**2, 0.0, 0.0], atol=1e-15)
    X = coupling_matrix(2, 3, 4.0)
    # a disk at 1 V beside grounded ones holds more charge than alone; its neighbours' is opposite
    assert X[0, 0] > 1 / math.pi**2 and X[3, 0] < 0
    # disks 400 radii apart: to first order each is held at 0 V against its neighbour's isolated
    # potential (2 / pi) asin(a / d), so its charge is minus that in isolated-disk units
    far = coupling_matrix(2, 3, 400.0)[0::3]
    c = np.array(physics.electrode_centres(2, 3, 400.0))
    d = np.hypot(*(c[:, None, :] - c[None, :, :]).transpose(2, 0, 1))
    coupled = np.where(d > 0, (2 / math.pi) * np.arcsin(1 / np.where(d > 0, d, 1.0)), 0.0)
    first_order = (np.eye(6) - coupled) / math.pi**2
    assert np.abs(far - first_order).max() < 1e-2 * coupled.max() / math.pi**2


def _potential_on_disks(rows, cols, X, points_per_disk=40, seed=0):
    """Every electrode's unit solution evaluated on every disk (M, M, points), at z = 0 inside."""
    rng = np.random.default_rng(seed)
    r = np.sqrt(rng.uniform(0, 0.97, points_per_disk))
    t = rng.uniform(0, 2 * np.pi, points_per_disk)
    centres = np.array(physics.electrode_centres(rows, cols, 4.0))
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    phi = ca.Function("p", [x, y], [ca.vertcat(*[m for cx, cy in centres
                                                  for m in physics.disk_mode_potentials(x - cx, y - cy, 0.0, 1.0)])])  # fmt: skip
    out = np.zeros((len(centres), len(centres), points_per_disk))
    for i, (cx, cy) in enumerate(centres):
        P = np.asarray(phi.map(points_per_disk)(cx + r * np.cos(t), cy + r * np.sin(t)))  # (M K, points)
        out[:, i, :] = X.T @ P
    return out


def test_every_disk_sits_at_its_own_voltage():
    """The conductors' boundary condition, which superposition misses: electrode j's unit solution
    is 1 V on disk j and 0 V on the others, to the moment method's residual."""
    rows, cols = 2, 3
    M = rows * cols
    phi = _potential_on_disks(rows, cols, coupling_matrix(rows, cols, 4.0))
    residual = np.abs(phi - np.eye(M)[:, :, None])
    iso = np.zeros((M, 3 * M))
    iso[np.arange(M), 3 * np.arange(M)] = 1 / math.pi**2  # plain superposition of isolated disks
    old = np.abs(_potential_on_disks(rows, cols, iso.T) - np.eye(M)[:, :, None])
    assert old.max() > 0.15  # a neighbour at 0.16 V per volt and more
    assert residual.max() < 0.011, residual.max()  # docs/physics.md: within 1.1 % (1.04 % at worst)
    assert residual.mean() < 0.003


def test_field_is_linear_in_the_voltages_and_si_scaling_is_consistent():
    p, h = 300e-6, 100e-6
    F = mode_fields_function(2, 3, p, A, h)
    X = si_coupling(2, 3, p, A)
    Xa = coupling_matrix(2, 3, 4.0)
    Fa = mode_fields_function(2, 3, 4.0, 1.0, h / A)
    pt = (123e-6, 77e-6)
    si = np.asarray(F(*pt)) @ X
    units_of_a = np.asarray(Fa(pt[0] / A, pt[1] / A)) @ Xa / A  # a field per volt scales as 1 / length
    assert np.allclose(si, units_of_a, rtol=1e-12)
    u, v = np.random.default_rng(1).uniform(-200, 200, (2, 6))
    assert np.allclose(si @ (u + 2 * v), si @ u + 2 * (si @ v), rtol=1e-12, atol=1e-9)


def test_the_moment_method_agrees_with_an_independent_boundary_element_solve():
    """Panels on every disk, collocation, nothing shared with the modes but the geometry: the
    three-mode field agrees to the panels' own error, which shrinks as they are refined, and the
    superposition of isolated disks does not."""
    from plant_fmu.reference_bem import ArrayBEM

    rows, cols, p, h = 2, 3, 4.0, 4.0 / 3.0  # in radii: 300 um pitch, 100 um height, 75 um radius
    rng = np.random.default_rng(5)
    n = 600
    x, y = rng.uniform(-p, cols * p, n), rng.uniform(-p, rows * p, n)
    U = rng.uniform(-1, 1, (rows * cols, n))
    F = mode_fields_function(rows, cols, p, 1.0, h)
    moment = np.einsum("cnk,kj->jcn", np.asarray(F.map(n)(x, y)).reshape(2, n, -1), coupling_matrix(rows, cols, p))
    xs, ys = ca.SX.sym("x"), ca.SX.sym("y")
    old = ca.Function("old", [xs, ys], [physics.field_gain(xs, ys, rows, cols, p, 1.0, h)])
    superposed = np.asarray(old.map(n)(x, y)).reshape(2, n, -1).transpose(2, 0, 1)

    def errors(E, ref):
        e, eb = np.einsum("jcn,jn->cn", E, U), np.einsum("jcn,jn->cn", ref, U)
        d, nb = np.hypot(*(e - eb)), np.hypot(*eb)
        return np.median(d / nb), np.percentile(d / np.sqrt(np.mean(nb**2)), 90)

    coarse, fine = (ArrayBEM(rows, cols, p, 1.0, rings).fields(x, y, h) for rings in (6, 8))
    m_coarse, m_fine = errors(moment, coarse), errors(moment, fine)
    assert m_fine[0] < m_coarse[0], "the gap is the panels' error: it shrinks as they are refined"
    assert m_fine[0] < 0.006 and m_fine[1] < 0.012, m_fine
    assert errors(superposed, fine)[0] > 0.15
