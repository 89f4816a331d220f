"""Plant FMU steps per second, in process, dt 0.1 s, 10 substeps: the 2 x 3 array with 6 wires
(goal >= 20,000 steps/s), and with --sizes the larger arrays, each with its build time, the size
of its generated C and the cost per wire-electrode pair per substep.

Prints medians over several runs.
Usage: python bench/plant_step.py [--steps N] [--runs R] [--sizes]
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from plant_fmu.build import build_fmu, cached_fmu, write_sources
from plant_fmu.model import Structure
from plant_fmu.variables import default_start_values
from twin.plant import PlantRunner

SIZES = [(2, 3, 6), (3, 3, 9), (4, 4, 16), (5, 5, 25)]
SUBSTEPS = 10


def steps_per_second(path, s: Structure, steps: int, voltages: np.ndarray) -> float:
    params = default_start_values(s)
    params.pop("u")
    params.pop("ac_scale")
    params["substeps"] = SUBSTEPS
    with PlantRunner(path) as plant:
        plant.initialize(params)
        t0 = time.perf_counter()
        for k in range(steps):
            plant.step(voltages[k % len(voltages)], 0.1)
        return steps / (time.perf_counter() - t0)


def generated_c_bytes(s: Structure) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        write_sources(s, 3, Path(tmp))
        return sum(p.stat().st_size for p in Path(tmp).rglob("*.c"))


def build_seconds(s: Structure) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        build_fmu(s, Path(tmp) / "plant.fmu", 3)
        return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--sizes", action="store_true", help="also 3 x 3/9, 4 x 4/16, 5 x 5/25, with build times")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print(f"machine: {platform.machine()}, {platform.processor() or 'cpu'}, python {platform.python_version()}")
    print(f"plant step, dt 0.1 s, {SUBSTEPS} RK4 substeps, medians of {args.runs} runs")
    print("| array | wires | steps/s | us per wire-electrode pair per substep | build s | generated C KB |")
    print("|---|---|---|---|---|---|")
    for rows, cols, n in SIZES if args.sizes else SIZES[:1]:
        s = Structure(rows, cols, n)
        m = rows * cols
        build = build_seconds(s) if args.sizes else float("nan")
        path = cached_fmu(s)
        # small voltages so the wires stay over the array during the whole run
        voltages = rng.uniform(-5, 5, size=(64, m))
        steps = args.steps if n <= 6 else max(500, args.steps * 6 * 6 // (n * m))
        rate = float(np.median([steps_per_second(path, s, steps, voltages) for _ in range(args.runs)]))
        pair_us = 1e6 / (rate * SUBSTEPS * n * m)
        print(f"| {rows} x {cols} | {n} | {rate:,.0f} | {pair_us:.3f} | {build:.1f} | {generated_c_bytes(s) / 1024:,.0f} |")
    print("goal: >= 20,000 steps/s on 2 x 3 with 6 wires")


if __name__ == "__main__":
    main()
