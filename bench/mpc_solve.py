"""MPC solve time, median and p95, against wire count and array size: random family scenarios
(seeded), each run in process for a fixed number of steps.

Prints one row per size. Usage: python bench/mpc_solve.py [--steps N] [--sizes 2x3:6,4x4:16]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from twin.inprocess import run_in_process  # noqa: E402
from twin.scenario import Scenario  # noqa: E402
from twin.sweep import Family, family_scenario  # noqa: E402

DEFAULT_SIZES = "2x3:4,2x3:6,3x3:9,4x4:16"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--sizes", default=DEFAULT_SIZES, help=f"rowsxcols:wires, comma separated (default {DEFAULT_SIZES})")
    ap.add_argument("--seed", type=int, default=2)
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}")
    print(f"MPC (fatrop, horizon 5, full heading model), {args.steps} steps in process per size, one random case")
    print("| array | wires | solve median (ms) | p95 (ms) | max (ms) |")
    print("|---|---|---|---|---|")
    for item in args.sizes.split(","):
        shape, wires = item.split(":")
        rows, cols = (int(v) for v in shape.split("x"))
        fam = Family(name=f"solve-{rows}x{cols}-{wires}", base="paper-mpc-4", rows=rows, cols=cols,
                     wires=(int(wires), int(wires)), move_um=(40.0, 80.0), max_steps=args.steps)  # fmt: skip
        scenario = Scenario.from_dict(family_scenario(fam, 0, args.seed))
        s = run_in_process(scenario, "mpc").summary
        print(f"| {rows} x {cols} | {wires} | {s.solve_ms['median']:.1f} | {s.solve_ms['p95']:.1f} | {s.solve_ms['max']:.1f} |")


if __name__ == "__main__":
    main()
