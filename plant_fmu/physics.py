"""The device physics, written once, as CasADi expressions.

Everything the plant FMU computes and everything the controllers predict comes from the functions
in this module: the FMU's C code is generated from them (see ``plant_fmu.model``) and the
controllers call them with their nominal parameters. Equations and their sources: docs/physics.md.

All quantities are SI. Functions accept CasADi SX/MX/DM or plain floats.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

# the chip's names and layout, defined once in plain Python for the clients that must not load CasADi
from plant_fmu.chip import AC_ELECTRODES, COVERS, ac_electrode_centres, electrode_centres, region_bounds  # noqa: F401

EPS0 = 8.8541878128e-12  # vacuum permittivity, F/m
K_BOLTZMANN = 1.380649e-23  # J/K



def disk_terms(r2, z, a):
    """Shared sub-expressions of the disk-electrode solution, as functions of rho^2.

    Written through rho^2 = dx^2 + dy^2 (never rho itself) so that the field and its derivatives are
    finite on the electrode axis: d1*d2 = sqrt((rho^2 + a^2 + z^2)^2 - 4 a^2 rho^2) and
    S^2 = (d1 + d2)^2 = 2 (rho^2 + a^2 + z^2 + d1 d2).
    The radicand is evaluated as the equal sum of squares w^2 + 4 a^2 z^2, w = rho^2 - a^2 + z^2:
    the difference form cancels near the disk surface and can round to S < 2a (asin of more than 1).
    """
    q = r2 + a * a + z * z
    w = r2 - a * a + z * z
    d1d2 = ca.sqrt(w * w + 4.0 * a * a * z * z)
    s2 = 2.0 * (q + d1d2)
    return d1d2, s2


def disk_potential(dx, dy, z, a):
    """Potential of one disk electrode of radius a at unit voltage, at offset (dx, dy) and height z.

    phi = (2 / pi) asin(2 a / S) (docs/physics.md section 1).
    """
    _, s2 = disk_terms(dx * dx + dy * dy, z, a)
    return (2.0 / math.pi) * ca.asin(2.0 * a / ca.sqrt(s2))


def disk_field(dx, dy, z, a):
    """In-plane field (E_x, E_y) of one disk electrode at unit voltage, in V/m.

    E_rho = 4 a / (pi S sqrt(S^2 - 4a^2)) ((rho - a)/d1 + (rho + a)/d2); with
    (rho - a)/d1 + (rho + a)/d2 = rho (S^2 - 4 a^2) / (S d1 d2) this becomes
    E_rho / rho = 4 a sqrt(S^2 - 4 a^2) / (pi S^2 d1 d2), which has no 1/rho: no NaN on the axis.
    """
    d1d2, s2 = disk_terms(dx * dx + dy * dy, z, a)
    g = 4.0 * a * ca.sqrt(s2 - 4.0 * a * a) / (math.pi * s2 * d1d2)
    return g * dx, g * dy


# ---- charge modes of one disk (docs/physics.md section 1.2) ------------------------------------
#
# The isolated disk's charge density is proportional to 1 / sqrt(a^2 - rho^2). A disk among others
# also carries induced charge; the moment method writes each disk's density as a sum of modes
# f(x, y) / sqrt(a^2 - rho^2) with f = 1, dx, dy (the uniform mode and the two tilts), whose
# exterior potentials are closed forms (the ellipsoid method with one semi-axis -> 0):
#
#   phi_1 = 2 pi theta,  phi_x = pi a^3 dx A1,  phi_y = pi a^3 dy A1,  A1 = (theta - a T / q) / a^3
#
# with theta = atan2(a, T) (= asin(2a/S)), q = S^2 / 4 and T = sqrt(q - a^2) the oblate
# spheroidal coordinate sqrt(lambda). Potentials here are the integral of density / distance over
# the disk (the 1 / (4 pi eps0) is absorbed into the amplitudes, which are in volts per f): on the
# disk the modes' potentials are pi^2, (pi^2 / 2) dx and (pi^2 / 2) dy.

DISK_MODES = ("uniform", "tilt_x", "tilt_y")


def disk_mode_terms(r2, z, a):
    """(s, q, T, theta) of the disk modes at rho^2 = r2 and height z, from ``disk_terms``.

    theta = atan(a / T), which is atan2(a, T) for T > 0 (everywhere off the disk itself, where
    a / T = inf still gives pi / 2) at about half atan2's cost in the plant's C.
    """
    s, s2 = disk_terms(r2, z, a)
    q = 0.25 * s2
    t = ca.sqrt(ca.fmax(q - a * a, 0.0))
    return s, q, t, ca.atan(a / t)


def disk_mode_potentials(dx, dy, z, a):
    """Potentials of the unit modes (DISK_MODES) of a disk at offset (dx, dy) and height z."""
    _, q, t, th = disk_mode_terms(dx * dx + dy * dy, z, a)
    a1 = (th - a * t / q) / a**3
    return [2.0 * math.pi * th, math.pi * a**3 * dx * a1, math.pi * a**3 * dy * a1]


def disk_mode_fields(dx, dy, z, a):
    """In-plane fields (E_x, E_y) of the unit modes (DISK_MODES) at offset (dx, dy), height z > 0.

    E = -grad phi with dT/dx = T dx / s: no 1/rho anywhere, finite on the axis. The uniform mode
    divided by pi^2 is ``disk_field``.
    """
    s, q, t, th = disk_mode_terms(dx * dx + dy * dy, z, a)
    inv = 1.0 / (q * s)  # the one division: 1 / q = s * inv
    g0 = 2.0 * math.pi * a * t * inv
    h1 = g0 * a * a * (s * inv)  # pi a^3 2 T / (q^2 s)
    c1 = math.pi * (th - a * t * (s * inv))  # pi a^3 A1
    return [(g0 * dx, g0 * dy), (h1 * dx * dx - c1, h1 * dx * dy), (h1 * dx * dy, h1 * dy * dy - c1)]


# ---- the channel's cover (docs/physics.md section 1.3) ------------------------------------------
#
# A cover at z = H over the fluid, grounded (phi = 0) or insulating (no normal field), with the
# substrate plane z = 0 as a symmetry plane: the same as the conductors' images at z = 2 n H, of
# sign (-1)^n (grounded) or +1 (insulating), n = +-1, +-2, ... The sums are cut after
# COVER_IMAGES pairs. The grounded ones alternate: the last pair counts half (the mean of two
# partial sums). The insulating ones do not: their far images are summed as a line of charge
# (the uniform mode's monopole; its potentials less their 1 / Z, which the conductors'
# neutrality in an insulated channel makes exact, see ``plant_fmu.coupling``).

COVER_IMAGES = 8


def cover_images(cover: str):
    """[(n, weight)] of the images that are summed one by one, n != 0, for a cover kind."""
    if cover not in COVERS[1:]:
        raise ValueError(f"cover must be one of {COVERS[1:]}, got {cover!r}")
    out = []
    for n in range(1, COVER_IMAGES + 1):
        w = (-1.0) ** n if cover == "grounded" else 1.0
        if cover == "grounded" and n == COVER_IMAGES:
            w *= 0.5
        out += [(n, w), (-n, w)]
    return out


def line_tail_field(dx, dy, z0, cover_height):
    """In-plane field of a line of charge 1 / (2 H) from vertical distance z0 to infinity, at
    in-plane offset (dx, dy): (dx, dy) / (2 H R (R + z0)), R = sqrt(rho^2 + z0^2); finite on the axis."""
    r = ca.sqrt(dx * dx + dy * dy + z0 * z0)
    g = 1.0 / (2.0 * cover_height * r * (r + z0))
    return g * dx, g * dy


def mode_fields(x, y, centres, radii, height, modes: int = 3, cover: str = "none", cover_height=None):
    """2 x (D modes): the in-plane unit-mode fields of every disk (centres (x, y), radii) at (x, y),
    columns (disk, mode) disk-major as in ``plant_fmu.coupling``; with a cover, their images too."""
    images = [(0, 1.0)] + (cover_images(cover) if cover != "none" else [])
    ex, ey = [], []
    for (cx, cy), b in zip(centres, radii):
        dx, dy = x - cx, y - cy
        col = [[0.0, 0.0] for _ in range(modes)]
        for n, w in images:
            z = height - 2.0 * n * cover_height if n else height
            for m, (fx, fy) in enumerate(disk_mode_fields(dx, dy, z, b)[:modes]):
                col[m][0] += w * fx
                col[m][1] += w * fy
        if cover == "insulating":  # the uniform mode's far images above and below, charge 2 pi b each
            for z0 in ((2 * COVER_IMAGES + 1) * cover_height - height, (2 * COVER_IMAGES + 1) * cover_height + height):
                tx, ty = line_tail_field(dx, dy, z0, cover_height)
                col[0][0] += 2.0 * math.pi * b * tx
                col[0][1] += 2.0 * math.pi * b * ty
        for fx, fy in col:
            ex.append(fx)
            ey.append(fy)
    return ca.vertcat(ca.horzcat(*ex), ca.horzcat(*ey))


def coupled_field_gain(x, y, centres, radii, height, coupling, modes: int = 3, cover: str = "none",
                       cover_height=None):  # fmt: skip
    """Field per unit voltage of every driven electrode at (x, y), 2 x M, with the array solved
    together: the disks' mode fields times the coupling X (D modes x M, SI; ``plant_fmu.coupling``).

    With X of ``coupling.superposition_coupling`` and no cover this is ``field_gain``.
    """
    return ca.mtimes(mode_fields(x, y, centres, radii, height, modes, cover, cover_height), coupling)


def chip_disks(rows: int, cols: int, pitch, radius, ac_radius=None, ac_gap=None) -> tuple[list, list]:
    """(centres, radii) of every conductor of the chip: the array's electrodes row-major, then,
    when ac_radius is given, the four AC electrodes (held at 0 V DC)."""
    centres = electrode_centres(rows, cols, pitch)
    radii = [radius] * len(centres)
    if ac_radius is not None:
        centres += ac_electrode_centres(rows, cols, pitch, ac_radius, ac_gap)
        radii += [ac_radius] * len(AC_ELECTRODES)
    return centres, radii


def field_gain(x, y, rows: int, cols: int, pitch, radius, height):
    """Field per unit voltage of every electrode at point (x, y): a 2 x (rows*cols) matrix.

    Its columns are E_j(r) of the paper's Eq. 2; the array field is field_gain(...) @ u.
    """
    cols_ex, cols_ey = [], []
    for cx, cy in electrode_centres(rows, cols, pitch):
        ex, ey = disk_field(x - cx, y - cy, height, radius)
        cols_ex.append(ex)
        cols_ey.append(ey)
    return ca.vertcat(ca.horzcat(*cols_ex), ca.horzcat(*cols_ey))


def permittivity(relative_permittivity):
    return relative_permittivity * EPS0


def field_along_across(theta, ex, ey):
    """The field's components along a wire with heading theta and across it (90 degrees on).

    Also for numpy arrays of any shape that broadcast (the two-stage controller's rows per step).
    """
    if isinstance(theta, np.ndarray):
        c, s = np.cos(theta), np.sin(theta)
    else:
        c, s = ca.cos(theta), ca.sin(theta)
    return c * ex + s * ey, c * ey - s * ex


def velocity(theta, ex, ey, zeta_par, zeta_perp, eps_fluid, mu):
    """Electrophoretic velocity (v_x, v_y) of a wire with heading theta in field (ex, ey).

    v = (eps/mu) (zeta_par (p.E) p + zeta_perp (E - (p.E) p)), p = (cos theta, sin theta).
    """
    c, s = ca.cos(theta), ca.sin(theta)
    e_par, _ = field_along_across(theta, ex, ey)
    k = eps_fluid / mu
    vx = k * (zeta_par * e_par * c + zeta_perp * (ex - e_par * c))
    vy = k * (zeta_par * e_par * s + zeta_perp * (ey - e_par * s))
    return vx, vy


def ac_rotation_rate(epsilon, omega_ac, ac_scale):
    """Electro-rotation by the quadrupole: eps_i * omega_ac * s_ac^2, constant per wire."""
    return epsilon * omega_ac * ac_scale * ac_scale


def alignment_rate(theta, ex, ey, kappa, eps_fluid, mu):
    """DC alignment rate kappa (eps / 2 mu) |E|^2 sin(2 (psi - theta)), psi the field direction.

    |E|^2 sin(2 (psi - theta)) = 2 (E x p_perp)(E . p) is used so no atan2 is needed.
    """
    e_par, e_perp = field_along_across(theta, ex, ey)
    return kappa * (eps_fluid / (2.0 * mu)) * 2.0 * e_perp * e_par


def rotation_rate(theta, ex, ey, epsilon, kappa, omega_ac, ac_scale, eps_fluid, mu):
    """d theta / dt = AC rotation + DC alignment (docs/physics.md section 3)."""
    return ac_rotation_rate(epsilon, omega_ac, ac_scale) + alignment_rate(
        theta, ex, ey, kappa, eps_fluid, mu
    )


def brownian_coefficients(length, diameter, mu, temperature):
    """Translational and rotational diffusion (D_t in m^2/s, D_r in rad^2/s) of a slender rod.

    Tirado and Garcia de la Torre, aspect ratio p = length / diameter (docs/physics.md section 4).
    """
    p = length / diameter
    lnp = ca.log(p)
    kt = K_BOLTZMANN * temperature
    d_t = kt * (lnp + 0.312 + 0.565 / p - 0.100 / (p * p)) / (3.0 * math.pi * mu * length)
    d_r = 3.0 * kt * (lnp - 0.662 + 0.917 / p - 0.050 / (p * p)) / (math.pi * mu * length**3)
    return d_t, d_r


def as_array(value) -> np.ndarray:
    """A CasADi numeric result as a flat numpy array."""
    return np.asarray(ca.DM(value)).ravel()
