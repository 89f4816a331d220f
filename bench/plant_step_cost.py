"""What one plant substep costs in the FMU: the array solved together against a baseline FMU.

The plant's C is generated, so the baseline is an FMU built by an earlier version of this project
(superposed isolated disks), given with --baseline. Both run side by side in this process,
alternating rounds, with weak voltages (5 V) so that every step takes exactly the minimum
substeps and the time per step over the substeps is the cost of one substep.

    python bench/plant_step_cost.py --baseline old-r2c3w6.fmu --rows 2 --cols 3 --wires 6

Prints the median time per substep of each FMU (and of the current one with electrostatics 0, which
computes the same modes with the superposition's coupling) and the ratios.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from plant_fmu.build import cached_fmu  # noqa: E402
from plant_fmu.model import Structure  # noqa: E402
from twin.plant import PlantRunner  # noqa: E402

SUBSTEPS, STEPS, DT = 10, 200, 0.1


def _round(runner: PlantRunner, voltages: np.ndarray) -> float:
    t0 = time.perf_counter()
    for u in voltages:
        runner.step(u, DT)
    return (time.perf_counter() - t0) / (len(voltages) * SUBSTEPS)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", type=Path, help="an FMU of the same structure from an earlier version")
    ap.add_argument("--rows", type=int, default=2)
    ap.add_argument("--cols", type=int, default=3)
    ap.add_argument("--wires", type=int, default=6)
    ap.add_argument("--ac-electrodes", action="store_true", help="the current FMU with the four AC electrodes")
    ap.add_argument("--cover", choices=["none", "grounded", "insulating"], default="none", help="... under a cover")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--noise", action="store_true", help="Brownian increments on (18 normal draws per substep)")
    args = ap.parse_args()
    s = Structure(args.rows, args.cols, args.wires, args.ac_electrodes, args.cover)
    voltages = np.random.default_rng(0).choice([-5.0, 5.0], size=(STEPS, s.n_electrodes))
    common = {"substeps": SUBSTEPS, "noise": args.noise}
    runners = {"array": (cached_fmu(s), {**common, "electrostatics": 1}),
               "current, electrostatics 0": (cached_fmu(s), {**common, "electrostatics": 0})}  # fmt: skip
    if args.baseline:
        runners["baseline"] = (args.baseline, common)
    opened = {}
    try:
        for name, (path, params) in runners.items():
            opened[name] = PlantRunner(path, instance_name=name.split(",")[0])
            opened[name].initialize(params)
        times = {name: [] for name in opened}
        for _ in range(args.rounds):
            for name, runner in opened.items():
                times[name].append(_round(runner, voltages))
    finally:
        for runner in opened.values():
            runner.close()
    print(f"{s.rows} x {s.cols}, {s.n_wires} wires{', AC electrodes' if s.ac_electrodes else ''}"
          f"{f', {s.cover} cover' if s.cover != 'none' else ''}"
          f"{', noise on' if args.noise else ''}: "
          f"median of {args.rounds} rounds of {STEPS} steps x {SUBSTEPS} substeps")  # fmt: skip
    med = {name: statistics.median(t) for name, t in times.items()}
    for name, m in med.items():
        print(f"  {name:24s} {1e6 * m:8.2f} us per substep  (min {1e6 * min(times[name]):.2f})")
    if "baseline" in med:
        for name in med:
            if name != "baseline":
                ratios = [a / b for a, b in zip(times[name], times["baseline"])]
                print(f"  {name} / baseline: {med[name] / med['baseline']:.3f} "
                      f"(round by round {min(ratios):.3f}-{max(ratios):.3f})")  # fmt: skip


if __name__ == "__main__":
    main()
