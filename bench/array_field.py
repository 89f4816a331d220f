"""How far the array's field moves when its electrodes are solved together, and how well the
moment method does it: the superposition of isolated disks, the moment method with one mode per
disk and with three, each against boundary-element solves of the same geometry at three panel
counts (its own error shrinks with them), at the wires' height over the array plus one pitch.
Also the coupling matrix's cost per array size.

Figures (``plant_fmu.field_errors``): for random voltages in [-1, 1] at random points,
|E - E_bem| / |E_bem| (median) and |E - E_bem| / rms |E_bem| (90th percentile).
Usage: python bench/array_field.py [--points N] [--rings 6 8 10]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from plant_fmu.coupling import coupling_matrix  # noqa: E402
from plant_fmu.field_errors import MODELS, field_errors, model_fields  # noqa: E402
from plant_fmu.reference_bem import ArrayBEM  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=2000)
    ap.add_argument("--rings", type=int, nargs="+", default=[6, 8, 10])
    a = ap.parse_args()
    rows, cols, p, h = 2, 3, 4.0, 4.0 / 3.0  # radii: 300 um pitch, 100 um height, 75 um radius
    print(f"{platform.processor() or platform.machine()}, Python {platform.python_version()}; "
          f"2 x 3 disks, pitch 4 radii, height 4/3 radii")  # fmt: skip
    rng = np.random.default_rng(7)
    n = a.points
    x, y = rng.uniform(-p, cols * p, n), rng.uniform(-p, rows * p, n)
    models = {name: model_fields(name, rows, cols, p, h, x, y) for name in MODELS}
    refs = {}
    for rings in a.rings:
        t0 = time.perf_counter()
        bem = ArrayBEM(rows, cols, p, 1.0, rings)
        refs[rings] = (bem.fields(x, y, h), bem.panels_per_disk * rows * cols, time.perf_counter() - t0)
    print("| model | " + " | ".join(f"vs BEM, {refs[r][1]} panels: median / p90 (rms)" for r in a.rings) + " |")
    print("|---|" + "---|" * len(a.rings))
    for name, E in models.items():
        cells = [field_errors(E, refs[rings][0]) for rings in a.rings]
        print(f"| {name} | " + " | ".join(f"{100 * m:.2f} % / {100 * q:.2f} %" for m, q in cells) + " |")
    print("BEM solve times: " + ", ".join(f"{refs[r][1]} panels {refs[r][2]:.1f} s" for r in a.rings))
    for R, C in ((2, 3), (3, 3), (4, 4), (5, 5)):
        times = []
        for _ in range(5):
            coupling_matrix.cache_clear()
            t0 = time.perf_counter()
            coupling_matrix(R, C, p)
            times.append(time.perf_counter() - t0)
        print(f"coupling matrix {R} x {C} ({3 * R * C} unknowns): median {1e3 * np.median(times):.1f} ms")


if __name__ == "__main__":
    main()
