"""An independent reference for the array's field: a brute-force boundary-element solve.

Not used by the plant or the controllers: it checks ``plant_fmu.coupling`` by a method that shares
nothing with it but the geometry. Every disk is cut into small panels (rings graded towards the
rim, where the charge density has its 1 / sqrt singularity, times sectors); each panel carries a
constant charge density, and the potential at every panel's centre is its disk's voltage
(collocation). The self term of a panel is the exact integral of 1 / r over a rectangle of its
size; other panels are point charges at Gauss points. The field at the wires' height is the sum of
the panels' point charges (2 x 2 Gauss points each), which at h > a is accurate far beyond the
panels' own discretisation error.

Potentials are the integral of density over distance, as in ``physics.disk_mode_potentials``
(the 1 / (4 pi eps0) absorbed into the density), so the fields come out in V/m per volt.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ArrayBEM"]


def _rectangle_self(half_u: np.ndarray, half_v: np.ndarray) -> np.ndarray:
    """Integral of 1 / r over a rectangle of half sides (u, v), seen from its centre."""
    return 4.0 * (half_u * np.arcsinh(half_v / half_u) + half_v * np.arcsinh(half_u / half_v))


class ArrayBEM:
    """Panels on every disk of a rows x cols array (pitch, radius in any unit of length)."""

    def __init__(self, rows: int, cols: int, pitch: float, radius: float, rings: int = 12) -> None:
        self.centres = np.array([(c * pitch, r * pitch) for r in range(rows) for c in range(cols)], dtype=float)
        edges = radius * np.sin(np.linspace(0.0, np.pi / 2, rings + 1))  # graded towards the rim
        g, gw = np.polynomial.legendre.leggauss(2)
        cx, cy, hu, hv, qx, qy, qw = [], [], [], [], [], [], []
        for r0, r1 in zip(edges[:-1], edges[1:]):
            dr, rm = r1 - r0, 0.5 * (r0 + r1)
            sectors = max(6, int(np.ceil(2 * np.pi * rm / dr)))  # panels about square
            dphi = 2 * np.pi / sectors
            mid = (np.arange(sectors) + 0.5) * dphi
            cx.append(rm * np.cos(mid))
            cy.append(rm * np.sin(mid))
            hu.append(np.full(sectors, dr / 2))
            hv.append(np.full(sectors, rm * dphi / 2))
            # 2 x 2 Gauss points per panel in (rho, phi), rows of (4, sectors), with the area element rho
            rho = np.repeat(rm + g * dr / 2, 2)[:, None]
            phi = mid[None, :] + np.tile(g, 2)[:, None] * dphi / 2
            weight = (np.repeat(gw, 2) * np.tile(gw, 2))[:, None] * rho * (dr / 2) * (dphi / 2)
            qx.append(rho * np.cos(phi))
            qy.append(rho * np.sin(phi))
            qw.append(np.broadcast_to(weight, phi.shape))
        self._cx, self._cy = np.concatenate(cx), np.concatenate(cy)
        self._hu, self._hv = np.concatenate(hu), np.concatenate(hv)
        self._qx, self._qy, self._qw = (np.concatenate(q, axis=1) for q in (qx, qy, qw))
        self.panels_per_disk = self._cx.size
        self._sigma = self._solve()

    def _points(self):
        """Every panel's centre and Gauss points over the whole array."""
        M, n = len(self.centres), self.panels_per_disk
        ox, oy = np.repeat(self.centres[:, 0], n), np.repeat(self.centres[:, 1], n)
        return (np.tile(self._cx, M) + ox, np.tile(self._cy, M) + oy, np.tile(self._qx, M) + ox,
                np.tile(self._qy, M) + oy, np.tile(self._qw, M))  # fmt: skip

    def _solve(self) -> np.ndarray:
        """Panel densities (panels, M): column j with disk j at 1 and the others at 0."""
        cx, cy, qx, qy, qw = self._points()
        N, M, n = cx.size, len(self.centres), self.panels_per_disk
        A = np.zeros((N, N))
        for j in range(4):  # the other panels as point charges at their Gauss points
            d = np.hypot(cx[:, None] - qx[j][None, :], cy[:, None] - qy[j][None, :])
            np.fill_diagonal(d, np.inf)
            A += qw[j][None, :] / d
        A[np.diag_indices(N)] = np.tile(_rectangle_self(self._hu, self._hv), M)
        rhs = np.kron(np.eye(M), np.ones((n, 1)))
        return np.linalg.solve(A, rhs)

    def fields(self, x: np.ndarray, y: np.ndarray, height: float) -> np.ndarray:
        """In-plane field of every electrode at 1 V (others at 0 V) at points (x, y, height):
        an array (M, 2, points), V/m per volt in the units of the lengths given."""
        _, _, qx, qy, qw = self._points()
        out = np.zeros((len(self.centres), 2, np.size(x)))
        x, y = np.ravel(x), np.ravel(y)
        for j in range(4):
            dx, dy = x[:, None] - qx[j][None, :], y[:, None] - qy[j][None, :]
            r3 = (dx * dx + dy * dy + height * height) ** 1.5
            w = qw[j][None, :] / r3  # (points, panels)
            out[:, 0, :] += ((w * dx) @ self._sigma).T
            out[:, 1, :] += ((w * dy) @ self._sigma).T
        return out
