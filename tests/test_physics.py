"""Tests of the device physics written as CasADi expressions (docs/physics.md sections 1-4).

Derivatives are taken by CasADi's automatic differentiation on SX symbols; finite differences are
used only as an independent cross-check. Every tolerance is set from the numerics of the check it
guards (rounding, truncation of a difference quotient, or the size of a neglected asymptotic term).
"""

from __future__ import annotations

import itertools
import math

import casadi as ca
import numpy as np
import pytest

from plant_fmu import physics
from plant_fmu.model import PlantModel, Structure, pack_params

A = 75e-6  # electrode radius, m
PITCH = 300e-6  # centre-to-centre pitch, m
HEIGHT = 100e-6  # suspension height, m
EPS_MACH = np.finfo(float).eps

# Default oil (docs/physics.md section 6).
MU_OIL = 0.217
EPS_R_OIL = 2.17
T_ROOM = 298.0
EPS_OIL = physics.permittivity(EPS_R_OIL)


# --------------------------------------------------------------------------------------------
# Symbolic helpers
# --------------------------------------------------------------------------------------------

_x, _y, _z = ca.SX.sym("x"), ca.SX.sym("y"), ca.SX.sym("z")
_xyz = ca.vertcat(_x, _y, _z)
_phi = physics.disk_potential(_x, _y, _z, A)
_ex, _ey = physics.disk_field(_x, _y, _z, A)
_hess_phi = ca.hessian(_phi, _xyz)[0]

# phi, grad phi (AD), Laplacian = trace of the 3D Hessian (AD)
PHI = ca.Function("phi", [_x, _y, _z], [_phi])
GRAD_PHI = ca.Function("grad_phi", [_x, _y, _z], [ca.gradient(_phi, _xyz)])
LAPLACE_PHI = ca.Function("lap_phi", [_x, _y, _z], [ca.trace(_hess_phi)])
FIELD = ca.Function("field", [_x, _y, _z], [ca.vertcat(_ex, _ey)])

_xy = ca.vertcat(_x, _y)
FIELD_JAC = ca.Function("field_jac", [_x, _y, _z], [ca.jacobian(ca.vertcat(_ex, _ey), _xy)])
FIELD_HESS = ca.Function(
    "field_hess", [_x, _y, _z], [ca.hessian(_ex, _xy)[0], ca.hessian(_ey, _xy)[0]]
)


def num(value) -> np.ndarray:
    return np.asarray(ca.DM(value), dtype=float)


def gain_function(rows: int, cols: int) -> ca.Function:
    """B(x, y): the 2 x (rows*cols) field gain at height HEIGHT, as a CasADi Function."""
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    return ca.Function(
        "B", [x, y], [physics.field_gain(x, y, rows, cols, PITCH, A, HEIGHT)]
    )


def default_params(structure: Structure) -> np.ndarray:
    n = structure.n_wires
    return pack_params(
        structure,
        {
            "zeta_par": np.linspace(0.1, 0.3, n),
            "zeta_perp": np.linspace(0.05, 0.15, n),
            "epsilon": np.linspace(0.6, 1.4, n),
            "kappa": np.ones(n),
            "length": np.full(n, 10e-6),
            "diameter": np.full(n, 200e-9),
            "viscosity": MU_OIL,
            "relative_permittivity": EPS_R_OIL,
            "temperature": T_ROOM,
            "height": HEIGHT,
            "pitch": PITCH,
            "electrode_radius": A,
            "omega_ac": 1.0,
        },
    )


# --------------------------------------------------------------------------------------------
# Disk electrode: boundary conditions, Laplace equation, far field
# --------------------------------------------------------------------------------------------

Z_SURFACE = 1e-12 * A  # "z -> 0+": far below any length scale of the problem


@pytest.mark.parametrize("rho_over_a", [0.0, 0.1, 0.3, 0.5, 0.7, 0.9, 0.99, 0.999])
@pytest.mark.parametrize("azimuth", [0.0, 0.9, 2.5])
def test_potential_is_one_on_disk(rho_over_a, azimuth):
    rho = rho_over_a * A
    phi = float(PHI(rho * math.cos(azimuth), rho * math.sin(azimuth), Z_SURFACE))
    # Exact: 1 - phi ~ (2/pi) z / sqrt(a^2 - rho^2) ~ 1e-11 here. Numerically asin is evaluated
    # next to 1, where an O(eps) error in its argument becomes O(sqrt(eps)) ~ 1e-8 in phi.
    assert math.isfinite(phi)
    assert abs(phi - 1.0) < 1e-7, phi


OUTSIDE_RHO = [1.01, 1.1, 1.5, 2.0, 5.0]


@pytest.mark.parametrize("rho_over_a", OUTSIDE_RHO)
@pytest.mark.parametrize("azimuth", [0.0, 1.2])
def test_normal_derivative_vanishes_outside_disk_ad(rho_over_a, azimuth):
    rho = rho_over_a * A
    c, s = math.cos(azimuth), math.sin(azimuth)
    g = num(GRAD_PHI(rho * c, rho * s, Z_SURFACE)).ravel()
    # Exact d phi / dz = z * phi_zz + O(z^3); a^2 phi_zz is at most a few hundred at rho = 1.01 a,
    # so a * dphi/dz <~ 1e-10 at z = 1e-12 a. Compared with the in-plane slope a*|dphi/drho| ~ 0.03..5.
    assert np.all(np.isfinite(g))
    assert abs(g[2]) * A < 1e-8, g
    assert math.hypot(g[0], g[1]) * A > 1e-2


@pytest.mark.parametrize("rho_over_a", OUTSIDE_RHO[1:])
def test_normal_derivative_vanishes_outside_disk_fd(rho_over_a):
    rho = rho_over_a * A
    h = 1e-7 * A
    fd = (float(PHI(rho, 0.0, Z_SURFACE + h)) - float(PHI(rho, 0.0, Z_SURFACE))) / h
    # Forward difference: truncation h/2 * phi_zz with a^2 phi_zz <~ 10 for rho >= 1.1 a gives
    # a*fd <~ 5e-7; rounding eps/(h/a) ~ 2e-9. The disk itself has a*|dphi/dz| >= 2/pi (next test).
    assert abs(fd) * A < 1e-5, fd * A


@pytest.mark.parametrize("rho_over_a", [0.0, 0.3, 0.6, 0.9])
def test_normal_derivative_on_disk_is_primary_current_distribution(rho_over_a):
    """Contrast to the two tests above: on the disk d phi/dz(0+) = -(2/pi)/sqrt(a^2 - rho^2)."""
    rho = rho_over_a * A
    expected = -(2.0 / math.pi) / math.sqrt(A * A - rho * rho)
    # AD at z = 1e-4 a: the exact correction is O((z/a)^2) = 1e-8 (phi_zz = 0 on the disk). asin's
    # derivative 1/sqrt(1 - x^2) is evaluated where 1 - x^2 ~ (z/a)^2, so rounding costs
    # ~eps (a/z)^2 ~ 2e-8 relative; closer to the surface this conditioning gets worse.
    g = num(GRAD_PHI(rho, 0.0, 1e-4 * A)).ravel()
    assert g[2] == pytest.approx(expected, rel=1e-6)
    # Forward difference from the surface with h = 1e-3 a: truncation O((h/a)^2 a^2/(a^2 - rho^2))
    # <~ 5e-6, and phi next to 1 carries ~1e-9 absolute rounding (asin near 1), ~1e-6 after / h.
    h = 1e-3 * A
    fd = (float(PHI(rho, 0.0, Z_SURFACE + h)) - float(PHI(rho, 0.0, Z_SURFACE))) / h
    assert fd == pytest.approx(expected, rel=1e-4)


def _laplace_points():
    rng = np.random.default_rng(7)
    pts = [
        (0.3 * A, 0.2 * A, HEIGHT),  # plant height, above the disk
        (PITCH / 2, 0.0, HEIGHT),  # plant height, between electrodes
        (A, 0.0, 0.01 * A),  # just above the rim
        (0.99 * A, 0.0, 0.01 * A),
        (0.5 * A, 0.5 * A, 0.02 * A),
        (3.0 * A, 0.0, 0.01 * A),
        (0.0, 0.0, 0.1 * A),
    ]
    for _ in range(12):
        x, y = rng.uniform(-3 * A, 3 * A, 2)
        pts.append((x, y, rng.uniform(0.05 * A, 3 * A)))
    return pts


@pytest.mark.parametrize("point", _laplace_points())
def test_potential_is_harmonic_off_plane(point):
    x, y, z = point
    phi = float(PHI(x, y, z))
    lap = float(LAPLACE_PHI(x, y, z))
    scale = abs(phi) / (x * x + y * y + z * z)
    # Each Hessian entry is exact to ~1e-14 relative; next to the rim (z = 0.01 a) entries reach
    # ~1e3 |phi|/r^2, so the trace's rounding stays below ~1e-11 of the scale (observed <= 5e-12).
    # An error in the solution (a wrong factor, exponent or sign) gives a residual of order 1e-2..1.
    assert abs(lap) <= 1e-9 * scale, lap / scale


@pytest.mark.parametrize("elevation", [0.0, 0.1, 0.7, 1.4, math.pi / 2])
def test_far_field_monopole(elevation):
    errors = []
    for r_over_a in (100.0, 1000.0):
        R = r_over_a * A
        rho, z = R * math.cos(elevation), R * math.sin(elevation)
        phi = float(PHI(rho, 0.0, z))
        err = phi * math.pi * R / (2 * A) - 1.0
        # Expanding asin(2a/S): err = (a/R)^2 (1/6 - cos^2(beta)/2) + O((a/R)^4), beta the polar
        # angle from the axis (cos beta = z/R). Its coefficient lies in [-1/3, 1/6].
        assert abs(err) <= 0.34 * (A / R) ** 2, (r_over_a, err)
        second_order = (A / R) ** 2 * (1.0 / 6.0 - 0.5 * (z / R) ** 2)
        assert abs(err - second_order) <= 1.0 * (A / R) ** 4 + 1e-13, (r_over_a, err, second_order)
        errors.append(err)
    # Convergence, not just smallness: R -> 10 R shrinks the deviation 100-fold (unless it is zero
    # at second order, cos^2 beta = 1/3, which no elevation above hits).
    assert errors[1] == pytest.approx(errors[0] / 100.0, rel=1e-3)


# --------------------------------------------------------------------------------------------
# Disk electrode: the analytic field against gradients of the potential
# --------------------------------------------------------------------------------------------

FIELD_POINTS = [
    (0.3 * A, 0.2 * A, HEIGHT),
    (-0.8 * A, 0.5 * A, HEIGHT),
    (PITCH / 2, 0.0, HEIGHT),
    (1.1 * A, -0.4 * A, HEIGHT),
    (2.0 * PITCH, PITCH, HEIGHT),
    (0.5 * A, 0.0, 0.2 * A),
    (1.2 * A, 0.3 * A, 0.1 * A),
    (-0.2 * A, -0.9 * A, 2.0 * A),
]


@pytest.mark.parametrize("point", FIELD_POINTS)
def test_field_is_minus_fd_gradient_of_potential(point):
    x, y, z = point
    e = num(FIELD(x, y, z)).ravel()
    h = 1e-4 * A
    gx = (float(PHI(x + h, y, z)) - float(PHI(x - h, y, z))) / (2 * h)
    gy = (float(PHI(x, y + h, z)) - float(PHI(x, y - h, z))) / (2 * h)
    # Central difference: truncation (h^2/6) phi_xxx ~ 1e-8 * phi/a (phi_xxx ~ phi/min(z,a)^3 with
    # z >= 0.1 a) and rounding eps*phi/h ~ 2e-12 phi/a; the field itself is >~ 1e-3 phi/a here.
    tol = 1e-5 * np.linalg.norm(e) + 1e-7 * float(PHI(x, y, z)) / A
    assert np.all(np.abs(e + np.array([gx, gy])) <= tol), (e, -gx, -gy)


@pytest.mark.parametrize("point", FIELD_POINTS)
def test_field_is_minus_ad_gradient_of_potential(point):
    e = num(FIELD(*point)).ravel()
    g = num(GRAD_PHI(*point)).ravel()
    # Two algebraic forms of the same derivative: agreement to rounding (~1e-15, allow 1e-11).
    np.testing.assert_allclose(e, -g[:2], rtol=1e-11, atol=1e-11 * np.linalg.norm(e))


# --------------------------------------------------------------------------------------------
# On the electrode axis: finite field and derivatives, also through the plant model
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("z", [HEIGHT, 0.1 * A, 3 * A])
def test_single_disk_on_axis_finite_and_continuous(z):
    e = num(FIELD(0.0, 0.0, z)).ravel()
    jac = num(FIELD_JAC(0.0, 0.0, z))
    hx, hy = (num(h) for h in FIELD_HESS(0.0, 0.0, z))
    for arr in (e, jac, hx, hy):
        assert np.all(np.isfinite(arr)), arr
    assert np.all(e == 0.0)
    # By symmetry the axis Jacobian is g0 * I; g0 = lim E_rho/rho, compared with a central
    # difference of E_x at +-delta (truncation delta^2 * E_xxx / 6 ~ 1e-10 relative for delta=1e-5 a).
    delta = 1e-5 * A
    fd = (num(FIELD(delta, 0.0, z))[0, 0] - num(FIELD(-delta, 0.0, z))[0, 0]) / (2 * delta)
    assert jac[0, 0] > 0.0  # field points away from a positive electrode
    assert jac[0, 0] == pytest.approx(fd, rel=1e-8)
    assert jac[1, 1] == pytest.approx(jac[0, 0], rel=1e-12)
    assert abs(jac[0, 1]) <= 1e-12 * jac[0, 0] and abs(jac[1, 0]) <= 1e-12 * jac[0, 0]
    # Continuity of the Jacobian: a point 1e-9 a off axis differs by O(1e-18), i.e. rounding.
    jac_near = num(FIELD_JAC(1e-9 * A, 0.0, z))
    np.testing.assert_allclose(jac_near, jac, rtol=0, atol=1e-10 * jac[0, 0])


@pytest.mark.parametrize("electrostatics", [0, 1], ids=["superposition", "array"])
@pytest.mark.parametrize("rows, cols", [(2, 3), (3, 3)])
def test_plant_model_finite_with_wires_on_electrode_centres(rows, cols, electrostatics):
    structure = Structure(rows, cols, rows * cols)
    model = PlantModel(structure)
    n = structure.n_wires
    centres = physics.electrode_centres(rows, cols, PITCH)
    X0 = np.concatenate(
        [[c[0] for c in centres], [c[1] for c in centres], np.linspace(-1.0, 2.0, n)]
    )
    rng = np.random.default_rng(3)
    U0 = rng.uniform(-200.0, 200.0, structure.n_electrodes)
    P0 = default_params(structure)

    X, U = ca.SX.sym("X", structure.n_states), ca.SX.sym("U", structure.n_electrodes)
    s_ac, P = ca.SX.sym("s_ac"), ca.SX.sym("P", structure.n_params)
    C = model.coupling(P0, electrostatics)
    xdot = model.rhs(X, U, s_ac, P, C)
    jac_x = ca.jacobian(xdot, X)
    jac_u = ca.jacobian(xdot, U)
    ex, ey = model.fields(X, U, P, C)
    hessians = []
    for i in range(n):
        xy_i = ca.vertcat(X[i], X[n + i])
        hessians += [ca.hessian(ex[i], xy_i)[0], ca.hessian(ey[i], xy_i)[0]]
    f = ca.Function("f", [X, U, s_ac, P], [xdot, jac_x, jac_u, ex, ey, *hessians])
    out = [num(v) for v in f(X0, U0, 1.0, P0)]
    for name, arr in zip(["xdot", "dX", "dU", "Ex", "Ey"], out[:5]):
        assert np.all(np.isfinite(arr)), name
    for k, arr in enumerate(out[5:]):
        assert np.all(np.isfinite(arr)), f"hessian {k}"
    # The fields are real, not a NaN-free zero: the neighbours put a field at every centre.
    assert np.all(np.hypot(out[3], out[4]) > 1e3)

    # Above an electrode's centre its own field is zero where nothing breaks the symmetry: for an
    # isolated disk at every electrode; solved together, at the middle of a 3 x 3 array (the
    # neighbours' induced charges pull elsewhere).
    own = np.zeros(structure.n_electrodes)
    middle = [(rows // 2) * cols + cols // 2] if rows % 2 and cols % 2 else []
    for j in range(n) if electrostatics == 0 else middle:
        own[:] = 0.0
        own[j] = 1.0
        e_own = f(X0, own, 1.0, P0)
        scale = np.hypot(num(e_own[3]), num(e_own[4])).max()
        assert abs(float(e_own[3][j])) <= 1e-12 * scale and abs(float(e_own[4][j])) <= 1e-12 * scale


# --------------------------------------------------------------------------------------------
# Array: symmetry and linearity
# --------------------------------------------------------------------------------------------

ROWS, COLS = 2, 3
B23 = gain_function(ROWS, COLS)


def _array_field(u, x, y):
    return num(B23(x, y)) @ u


SYM_POINTS = [(0.37 * PITCH, 0.21 * PITCH), (1.6 * PITCH, 0.8 * PITCH), (-0.3 * PITCH, 1.2 * PITCH)]


@pytest.mark.parametrize("point", SYM_POINTS)
def test_mirror_symmetry_left_right_and_up_down(point):
    x, y = point
    u = np.random.default_rng(11).uniform(-200.0, 200.0, ROWS * COLS)
    grid = u.reshape(ROWS, COLS)
    e = _array_field(u, x, y)
    assert np.linalg.norm(e) > 1e3
    # Mirrored geometry reproduces each electrode offset up to rounding of x - c (~eps * pitch):
    # relative field error ~1e-15; allow 1e-12.
    tol = 1e-12 * np.linalg.norm(e)

    u_lr = grid[:, ::-1].ravel()
    e_lr = _array_field(u_lr, (COLS - 1) * PITCH - x, y)
    assert abs(e_lr[0] + e[0]) <= tol and abs(e_lr[1] - e[1]) <= tol, (e, e_lr)

    u_ud = grid[::-1, :].ravel()
    e_ud = _array_field(u_ud, x, (ROWS - 1) * PITCH - y)
    assert abs(e_ud[0] - e[0]) <= tol and abs(e_ud[1] + e[1]) <= tol, (e, e_ud)

    # The un-mirrored voltages at the mirrored point generally give a different field.
    e_wrong = _array_field(u, (COLS - 1) * PITCH - x, y)
    assert np.linalg.norm(e_wrong - np.array([-e[0], e[1]])) > 1e-3 * np.linalg.norm(e)


def test_superposition_and_linearity():
    rng = np.random.default_rng(5)
    u1, u2 = rng.uniform(-200, 200, (2, ROWS * COLS))
    # Symbolic: the array field as a function of U is linear, its Jacobian in U is field_gain.
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    U = ca.SX.sym("U", ROWS * COLS)
    gain = physics.field_gain(x, y, ROWS, COLS, PITCH, A, HEIGHT)
    e = ca.mtimes(gain, U)
    f = ca.Function("f", [x, y, U], [e, ca.jacobian(e, U), gain])
    for px, py in [(0.4 * PITCH, 0.3 * PITCH), (2.2 * PITCH, -0.5 * PITCH), (PITCH, 0.5 * PITCH)]:
        e1, e2, e12 = (num(f(px, py, u)[0]).ravel() for u in (u1, u2, u1 + u2))
        # Sum of products of O(1e5) fields: rounding ~1e-15 relative; allow 1e-12.
        np.testing.assert_allclose(e12, e1 + e2, rtol=0, atol=1e-12 * np.abs(e1).sum() + 1e-12 * np.abs(e2).sum())
        e_scaled = num(f(px, py, -3.5 * u1)[0]).ravel()
        np.testing.assert_allclose(e_scaled, -3.5 * e1, rtol=1e-13)
        _, jac, g = f(px, py, u1)
        np.testing.assert_array_equal(num(jac), num(g))
    assert ca.jacobian(ca.jacobian(e, U), U).nnz() == 0  # structurally linear in U


# --------------------------------------------------------------------------------------------
# Rotation
# --------------------------------------------------------------------------------------------

E_MAG = 2e5  # V/m, the typical field of docs/physics.md section 3
KAPPA = 1.0
RATE_SCALE = KAPPA * EPS_OIL / (2 * MU_OIL) * E_MAG**2  # kappa (eps/2mu)|E|^2

_th, _fx, _fy = ca.SX.sym("th"), ca.SX.sym("ex"), ca.SX.sym("ey")
ALIGN = ca.Function(
    "align", [_th, _fx, _fy], [physics.alignment_rate(_th, _fx, _fy, KAPPA, EPS_OIL, MU_OIL)]
)


def _align(theta, psi, mag=E_MAG):
    return float(ALIGN(theta, mag * math.cos(psi), mag * math.sin(psi)))


def test_typical_alignment_rate_magnitude():
    # docs/physics.md section 3: "about 1.8 rad/s" at 2e5 V/m in the default oil (two significant figures).
    assert RATE_SCALE == pytest.approx(1.8, rel=0.03), RATE_SCALE


@pytest.mark.parametrize("theta", [0.0, 0.4, -1.3, 2.9])
def test_alignment_torque_zero_when_aligned_max_at_45(theta):
    # Aligned and anti-aligned: e_perp = cos*sin - sin*cos is rounding, ~eps relative to the scale.
    for offset in (0.0, math.pi, math.pi / 2):
        assert abs(_align(theta, theta + offset)) <= 1e-12 * RATE_SCALE, offset
    # 45 degrees: sin(2 * pi/4) = 1, the maximum kappa (eps/2mu)|E|^2 (and -45 gives the minimum).
    assert _align(theta, theta + math.pi / 4) == pytest.approx(RATE_SCALE, rel=1e-12)
    assert _align(theta, theta - math.pi / 4) == pytest.approx(-RATE_SCALE, rel=1e-12)
    psis = theta + np.linspace(-math.pi, math.pi, 721)
    rates = np.array([_align(theta, p) for p in psis])
    assert rates.max() <= RATE_SCALE * (1 + 1e-12)
    # The maximum sits at psi - theta = pi/4 modulo pi (the wire has no head); the scan's grid
    # (step pi/360) contains pi/4 and -3pi/4 exactly up to rounding.
    best = (psis[rates.argmax()] - theta) % math.pi
    assert best == pytest.approx(math.pi / 4, abs=1e-9)


def test_alignment_matches_sin_two_angle_form():
    rng = np.random.default_rng(2)
    for theta, psi, mag in zip(rng.uniform(-4, 4, 20), rng.uniform(-4, 4, 20), rng.uniform(1e4, 5e5, 20)):
        expected = KAPPA * EPS_OIL / (2 * MU_OIL) * mag**2 * math.sin(2 * (psi - theta))
        scale = KAPPA * EPS_OIL / (2 * MU_OIL) * mag**2
        assert abs(_align(theta, psi, mag) - expected) <= 1e-12 * scale


@pytest.mark.parametrize("theta", [0.3, -2.0])
def test_dc_torque_turns_wire_toward_field(theta):
    for small in (1e-3, 0.1, 0.5):
        assert _align(theta, theta + small) > 0.0  # field ahead (psi > theta): theta increases
        assert _align(theta, theta - small) < 0.0
    # Headless body: theta and theta + pi feel the same torque (rounding only).
    for psi in (theta + 0.2, theta - 1.0):
        assert _align(theta + math.pi, psi) == pytest.approx(_align(theta, psi), rel=1e-10)
    # Integrate the pure alignment dynamics: the heading settles on the field direction.
    psi, th, dt = theta + 0.6, theta, 1e-3
    for _ in range(5000):
        th += dt * _align(th, psi)
    assert th == pytest.approx(psi, abs=1e-6)


def test_zero_field_leaves_ac_rate():
    th, eps_i, kappa, omega = ca.SX.sym("th"), ca.SX.sym("eps_i"), ca.SX.sym("k"), ca.SX.sym("w")
    s_ac = ca.SX.sym("s_ac")
    rate = ca.Function(
        "rate",
        [th, eps_i, kappa, omega, s_ac],
        [physics.rotation_rate(th, 0.0, 0.0, eps_i, kappa, omega, s_ac, EPS_OIL, MU_OIL)],
    )
    for theta, e_i, w in [(0.0, 0.6, 1.0), (1.7, 1.4, 2.5), (-3.0, 1.0, 0.3)]:
        full = float(rate(theta, e_i, 1.0, w, 1.0))
        assert full == pytest.approx(e_i * w, rel=1e-15)
        assert float(rate(theta, e_i, 1.0, w, 0.5)) == pytest.approx(full / 4.0, rel=1e-15)
        assert float(rate(theta, e_i, 1.0, w, 0.0)) == 0.0
    # And with a field the DC term adds on top of the AC rate.
    full_rate = physics.rotation_rate(0.2, 0.0, E_MAG, 1.0, KAPPA, 1.0, 1.0, EPS_OIL, MU_OIL)
    assert float(full_rate) == pytest.approx(1.0 + _align(0.2, math.pi / 2), rel=1e-12)


# --------------------------------------------------------------------------------------------
# Translation
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("theta", [0.0, 0.8, -2.2])
def test_velocity_along_and_across_wire(theta):
    zp, zq = 0.2, 0.07
    k = EPS_OIL / MU_OIL
    c, s = math.cos(theta), math.sin(theta)
    for sign in (1.0, -1.0):
        e_par = sign * E_MAG * np.array([c, s])
        v = np.array([float(v) for v in physics.velocity(theta, *e_par, zp, zq, EPS_OIL, MU_OIL)])
        # Products of O(1) factors: rounding ~1e-16 relative, allow 1e-12 of |v|.
        np.testing.assert_allclose(v, k * zp * e_par, rtol=0, atol=1e-12 * k * zp * E_MAG)
        e_perp = sign * E_MAG * np.array([-s, c])
        v = np.array([float(v) for v in physics.velocity(theta, *e_perp, zp, zq, EPS_OIL, MU_OIL)])
        np.testing.assert_allclose(v, k * zq * e_perp, rtol=0, atol=1e-12 * k * zp * E_MAG)
    # Typical speed: 2e5 V/m, zeta 0.1-0.3 V gives 1-10 um/s (docs/physics.md sections 1 and 6).
    assert 1e-6 <= k * 0.1 * E_MAG and k * 0.3 * E_MAG <= 10e-6
    # Headless body: theta + pi moves identically.
    e = (1.3e5, -0.4e5)
    v0 = [float(v) for v in physics.velocity(theta, *e, zp, zq, EPS_OIL, MU_OIL)]
    v1 = [float(v) for v in physics.velocity(theta + math.pi, *e, zp, zq, EPS_OIL, MU_OIL)]
    np.testing.assert_allclose(v1, v0, rtol=1e-12, atol=1e-12 * k * zp * E_MAG)


# --------------------------------------------------------------------------------------------
# Brownian motion
# --------------------------------------------------------------------------------------------


def test_brownian_scales_default_oil():
    d_t, d_r = (float(v) for v in physics.brownian_coefficients(10e-6, 200e-9, MU_OIL, T_ROOM))
    st_um = math.sqrt(2 * d_t) * 1e6
    sr_deg = math.degrees(math.sqrt(2 * d_r))
    msg = f"sqrt(2 D_t) = {st_um:.4f} um/sqrt(s), sqrt(2 D_r) = {sr_deg:.4f} deg/sqrt(s)"
    # docs/physics.md quotes one significant figure (0.04 um, 0.6 deg): 30 % around those figures.
    assert abs(st_um / 0.04 - 1) < 0.3, msg
    assert abs(sr_deg / 0.6 - 1) < 0.3, msg
    # The plant's noise scales are the same numbers.
    structure = Structure(1, 1, 1)
    st, sr = PlantModel(structure).noise_scales(default_params(structure))
    assert float(st) == pytest.approx(math.sqrt(2 * d_t), rel=1e-14), msg
    assert float(sr) == pytest.approx(math.sqrt(2 * d_r), rel=1e-14), msg


@pytest.mark.parametrize("length, diameter", [(10e-6, 200e-9), (5e-6, 100e-9), (20e-6, 1e-6)])
def test_brownian_matches_documented_correlation(length, diameter):
    """Tirado-Garcia de la Torre as written in docs/physics.md section 4, evaluated independently.

    The 30 % check above cannot see a wrong end correction (0.312 -> 1.312 moves sqrt(2 D_t) by
    only 11 %); this one can.
    """
    p = length / diameter
    kt = 1.380649e-23 * T_ROOM
    ln_p = math.log(p)
    d_t_ref = kt * (ln_p + 0.312 + 0.565 / p - 0.100 / p**2) / (3 * math.pi * MU_OIL * length)
    d_r_ref = 3 * kt * (ln_p - 0.662 + 0.917 / p - 0.050 / p**2) / (math.pi * MU_OIL * length**3)
    d_t, d_r = (float(v) for v in physics.brownian_coefficients(length, diameter, MU_OIL, T_ROOM))
    # Same arithmetic in a different order: rounding ~1e-15.
    assert d_t == pytest.approx(d_t_ref, rel=1e-12)
    assert d_r == pytest.approx(d_r_ref, rel=1e-12)


def test_brownian_inverse_in_viscosity():
    mu = ca.SX.sym("mu")
    d_t, d_r = physics.brownian_coefficients(10e-6, 200e-9, mu, T_ROOM)
    f = ca.Function("f", [mu], [d_t, d_r, ca.gradient(d_t, mu)])
    ref_t, ref_r, _ = (float(v) for v in f(MU_OIL))
    for m in (1e-3, 0.05, MU_OIL, 1.0, 3.0):
        dt_m, dr_m, ddt = (float(v) for v in f(m))
        # D proportional to 1/mu: D(mu) * mu is constant to rounding.
        assert dt_m * m == pytest.approx(ref_t * MU_OIL, rel=1e-13)
        assert dr_m * m == pytest.approx(ref_r * MU_OIL, rel=1e-13)
        assert ddt < 0.0 and ddt == pytest.approx(-dt_m / m, rel=1e-13)
    # Water (1 mPa s) diffuses ~217 times faster than the oil.
    assert float(f(1e-3)[0]) / ref_t == pytest.approx(MU_OIL / 1e-3, rel=1e-13)


# --------------------------------------------------------------------------------------------
# Typical field magnitude with bounded voltages (docs/physics.md section 1)
# --------------------------------------------------------------------------------------------

U_BOUND = 200.0
BETWEEN_POINTS = [
    (0.5 * PITCH, 0.0),  # between two electrodes of a row
    (1.5 * PITCH, PITCH),
    (0.5 * PITCH, 0.5 * PITCH),  # centre of a 2 x 2 cell
    (PITCH, 0.5 * PITCH),  # between the rows
    (0.0, 0.5 * PITCH),
    (0.25 * PITCH, 0.5 * PITCH),
]


@pytest.mark.parametrize("point", BETWEEN_POINTS)
def test_max_in_plane_field_with_bounded_voltages(point):
    b = num(B23(*point))
    # Exact maximum of the convex |B u| over the box: at one of its 2^6 vertices.
    vertices = np.array(list(itertools.product((-U_BOUND, U_BOUND), repeat=ROWS * COLS)))
    exact = np.linalg.norm(vertices @ b.T, axis=1).max()
    # Direction scan: the vertex u = u_bound sign(B^T d) maximises d . B u; the best direction
    # recovers the exact maximum (the optimal vertex is hit by d along its own field).
    best = 0.0
    for t in np.linspace(0.0, 2 * math.pi, 1441):
        d = np.array([math.cos(t), math.sin(t)])
        u = U_BOUND * np.where(d @ b >= 0.0, 1.0, -1.0)
        best = max(best, float(np.linalg.norm(b @ u)))
    assert best == pytest.approx(exact, rel=1e-12)
    assert 1.5e5 <= exact <= 6e5, f"max |E| at {np.array(point) * 1e6} um = {exact:.4g} V/m"


def test_top_speed_over_the_voltage_box_equals_the_corner_search():
    """The floor's top speed is exact without enumerating the 2^m corners."""
    import itertools

    from twin.floor import top_speed

    rng = np.random.default_rng(0)
    for m in range(1, 11):
        for _ in range(20):
            A = rng.normal(size=(2, m))
            corners = max(np.linalg.norm(A @ np.array(s)) for s in itertools.product([-1, 1], repeat=m))
            assert top_speed(A, 200.0) == pytest.approx(200.0 * corners, rel=1e-12)
