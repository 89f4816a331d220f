"""Cases per minute of `twin sweep` with one worker process and with one per core, on the same
cases, side by side: the scaling efficiency of the local cluster.

A family of random 2 x 3 scenarios (2-3 wires) run with the `independent` controller, which is
quick; each configuration runs the same cases into a fresh directory. Prints medians over runs.
Usage: python bench/sweep.py [--cases N] [--runs R]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from twin.sweep import run_sweep  # noqa: E402

SPEC = """
seed = 11
time_limit_s = 300
controllers = ["independent"]

[[family]]
name = "bench"
base = "paper-mpc-4"
cases = {cases}
wires = [2, 3]
move_um = [40, 80]
max_steps = 1500
"""


def rate(spec: Path, workers: int, out: Path) -> float:
    t = time.perf_counter()
    rows = run_sweep(spec, out, workers=workers, progress=False)
    return len(rows) / (time.perf_counter() - t) * 60


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=24)
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as tmp:
        spec = Path(tmp) / "bench.toml"
        spec.write_text(SPEC.format(cases=args.cases))
        run_sweep(spec, Path(tmp) / "warm", workers=1, progress=False)  # FMUs built, caches warm
        one, many = [], []
        for r in range(args.runs):  # interleaved, so drifts of the machine hit both alike
            one.append(rate(spec, 1, Path(tmp) / f"one{r}"))
            many.append(rate(spec, cores, Path(tmp) / f"many{r}"))
            print(f"run {r + 1}: 1 worker {one[-1]:.1f} cases/min, {cores} workers {many[-1]:.1f} cases/min",
                  file=sys.stderr)  # fmt: skip
    a, b = float(np.median(one)), float(np.median(many))
    print(f"machine: {platform.machine()}, {cores} cores, python {platform.python_version()}")
    print(f"{args.cases} cases (random 2 x 3, 2-3 wires, independent), {args.runs} runs, medians, cluster start included")
    print(f"1 worker:         {a:.1f} cases/min")
    print(f"{cores} workers:        {b:.1f} cases/min  -> scaling efficiency {b / (a * cores):.0%} (goal >= 80 %)")


if __name__ == "__main__":
    main()
