"""The chip's field against finite elements of the same geometry (``plant_fmu.reference_fem``).

For each mesh level, a finite-element solve of every electrode at 1 V with the other conductors at
0 V; then the field models of ``plant_fmu.field_errors`` (superposition, the moment method with one
mode and with three) against it at random points at the wires' height over the array plus one
pitch: the median of |dE| / |E| and the 90th percentile of |dE| / rms |E|, over random voltages.
The coarser levels are also compared with the finest: the finite elements' own error.

With --ac-electrodes the four AC electrodes (disks at 0 V, radius 150 um, 75 um beyond the region)
are conductors of the finite-element problem too, and the moment method is shown with and without
them. With --cover grounded|insulating the fluid is a cylinder under the channel's cover at
--cover-height radii (4: 300 um), the moment method shown with and without the cover's images;
an insulating cover needs a wide cylinder (--ball 80), whose side is insulating too.

    python bench/array_field_fem.py --levels coarse medium fine     # fine: about 5 GB, 5 minutes
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from plant_fmu import physics  # noqa: E402
from plant_fmu.field_errors import MODELS, field_errors, model_fields  # noqa: E402
from plant_fmu.reference_fem import ArrayFEM, MeshSizes  # noqa: E402

LEVELS = {
    "coarse": MeshSizes(rim=0.08, disk=0.16, slab=0.4, ball=20.0),  # the test suite's
    "medium": MeshSizes(rim=0.05, disk=0.1, slab=0.25, ball=40.0),
    "fine": MeshSizes(rim=0.025, disk=0.07, slab=0.2, ball=40.0),
}
ROWS, COLS, PITCH, HEIGHT = 2, 3, 4.0, 4.0 / 3.0  # radii: 300 um pitch and 100 um height at 75 um
AC = (2.0, 1.0)  # radius and gap of the AC electrodes, radii


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--levels", nargs="+", choices=list(LEVELS), default=["coarse", "medium"])
    ap.add_argument("--points", type=int, default=2000)
    ap.add_argument("--ac-electrodes", action="store_true")
    ap.add_argument("--cover", choices=["grounded", "insulating"])
    ap.add_argument("--cover-height", type=float, default=4.0, help="radii")
    ap.add_argument("--ball", type=float, help="the domain's radius in radii (default: each level's)")
    a = ap.parse_args()
    cover = (a.cover, a.cover_height) if a.cover else None
    print(f"{platform.processor() or platform.machine()}, Python {platform.python_version()}; {ROWS} x {COLS} disks, "
          f"pitch {PITCH:g} radii, height {HEIGHT:.3f} radii{', with the AC electrodes' if a.ac_electrodes else ''}"
          f"{f', under a {a.cover} cover at {a.cover_height:g} radii' if cover else ''}")
    rng = np.random.default_rng(11)
    x, y = rng.uniform(-PITCH, COLS * PITCH, a.points), rng.uniform(-PITCH, ROWS * PITCH, a.points)
    extra = []
    if a.ac_electrodes:
        extra = [(cx, cy, AC[0]) for cx, cy in physics.ac_electrode_centres(ROWS, COLS, PITCH, *AC)]
    refs = {}
    for level in a.levels:
        t0 = time.perf_counter()
        sizes = LEVELS[level] if a.ball is None else dataclasses.replace(LEVELS[level], ball=a.ball)
        fem = ArrayFEM(ROWS, COLS, PITCH, sizes, extra=extra, cover=cover)
        refs[level] = fem.fields(x, y, HEIGHT)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
        print(f"{level}: {sizes}: {fem.n_tets} tetrahedra, {fem.n_dofs} DOFs; "
              + ", ".join(f"{k} {v:.1f} s" for k, v in fem.timings.items())
              + f"; CG iterations {fem.iterations}; {time.perf_counter() - t0:.0f} s in all; peak RSS {peak:.1f} GB")
        del fem
    models = {name: model_fields(name, ROWS, COLS, PITCH, HEIGHT, x, y) for name in MODELS}
    suffix = ", ".join(w for w, on in (("no AC electrodes", a.ac_electrodes), ("no cover", cover)) if on)
    if suffix:
        models = {f"{k} ({suffix})": v for k, v in models.items()}
    if a.ac_electrodes or cover:
        what = ", ".join(w for w, on in (("the AC electrodes", a.ac_electrodes), (f"the {a.cover} cover", cover)) if on)
        models[f"moment, 3 modes, with {what}"] = model_fields("moment, 3 modes", ROWS, COLS, PITCH, HEIGHT, x, y,
                                                               ac=AC if a.ac_electrodes else None, cover=cover)  # fmt: skip
    finest = a.levels[-1]
    for level in a.levels[:-1]:
        models[f"finite elements, {level}"] = refs[level]
    print("| model | " + " | ".join(f"vs FEM {lv}: median / p90 (rms)" for lv in a.levels) + " |")
    print("|---|" + "---|" * len(a.levels))
    for name, E in models.items():
        cells = [field_errors(E, refs[lv]) if not name.endswith(lv) else None for lv in a.levels]
        print(f"| {name} | " + " | ".join("" if c is None else f"{100 * c[0]:.2f} % / {100 * c[1]:.2f} %"
                                          for c in cells) + " |")  # fmt: skip
    print(f"(finite elements at the finest level here: {finest})")


if __name__ == "__main__":
    main()
