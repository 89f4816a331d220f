"""Plant FMU steps per second, in process: the 2 x 3 array with 6 wires, dt 0.1 s, 10 substeps.

Prints the median over several runs; the goal is at least 20,000 steps/s.
Usage: python bench/plant_step.py [--steps N] [--runs R]
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from plant_fmu.build import cached_fmu
from plant_fmu.model import Structure
from plant_fmu.variables import default_start_values
from twin.plant import PlantRunner


def steps_per_second(path, steps: int, voltages: np.ndarray) -> float:
    s = Structure(2, 3, 6)
    params = default_start_values(s)
    params.pop("u")
    params.pop("ac_scale")
    params["substeps"] = 10
    with PlantRunner(path) as plant:
        plant.initialize(params)
        t0 = time.perf_counter()
        for k in range(steps):
            plant.step(voltages[k % len(voltages)], 0.1)
        return steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--runs", type=int, default=7)
    args = ap.parse_args()
    path = cached_fmu(Structure(2, 3, 6))
    rng = np.random.default_rng(0)
    # small voltages so the wires stay over the array during the whole run
    voltages = rng.uniform(-5, 5, size=(64, 6))
    rates = [steps_per_second(path, args.steps, voltages) for _ in range(args.runs)]
    print(f"machine: {platform.machine()}, {platform.processor() or 'cpu'}, python {platform.python_version()}")
    print(f"plant step, 2 x 3 array, 6 wires, dt 0.1 s, 10 RK4 substeps, {args.steps} steps x {args.runs} runs")
    print(f"median {np.median(rates):,.0f} steps/s (min {min(rates):,.0f}, max {max(rates):,.0f}); goal 20,000")


if __name__ == "__main__":
    main()
