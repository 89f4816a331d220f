"""The chip's layout in plain Python: its conductors, its covers, where the wires may be, and the
sizes and limits an FMU is built with.

No CasADi here: the scenario (``nanowire_core.scenario``) validates a file against these, and every
client that reads a scenario imports this module only. ``physics``, ``coupling`` and ``model`` take
their names and limits from here. The geometry functions are plain arithmetic, so they take floats
as well as CasADi symbols (the FMU's pitch and radii are parameters).
"""

from __future__ import annotations

COVERS = ("none", "grounded", "insulating")
AC_ELECTRODES = ("west", "south", "east", "north")

# The solve's generated C grows with the square of the unknowns (its dense QR factors): up to 100
# conductors (10 x 10) it stays near 1 MB; beyond, an FMU carries only the superposition.
MAX_SOLVED_CONDUCTORS = 100

# An FMU's rows, columns and wires: each in 1..MAX_STRUCTURE_SIZE (two digits of its model
# identifier; the per-wire C grows with wires x conductors, and the controllers' problems with the
# wires' 3 states each).
MAX_STRUCTURE_SIZE = 99
# The most RK4 substeps an FMU takes in one step (plant_fmu.model.substeps_for).
MAX_SUBSTEPS = 100_000


def electrode_centres(rows: int, cols: int, pitch) -> list[tuple]:
    """Centres of the electrodes, row-major (index j = row * cols + col), x along columns."""
    return [(col * pitch, row * pitch) for row in range(rows) for col in range(cols)]


def region_bounds(rows: int, cols: int, pitch) -> tuple:
    """(x_min, x_max, y_min, y_max) the wires may use: the array plus one pitch on every side."""
    return (-pitch, cols * pitch, -pitch, rows * pitch)


def ac_electrode_centres(rows: int, cols: int, pitch, ac_radius, ac_gap) -> list[tuple]:
    """Centres of the four AC electrodes as disks of radius ac_radius, on the array's two middle
    lines, their edges ac_gap beyond the region of ``region_bounds`` (AC_ELECTRODES order)."""
    x0, x1, y0, y1 = region_bounds(rows, cols, pitch)
    xm, ym, off = 0.5 * (cols - 1) * pitch, 0.5 * (rows - 1) * pitch, ac_gap + ac_radius
    return [(x0 - off, ym), (xm, y0 - off), (x1 + off, ym), (xm, y1 + off)]
