"""What the supervised worker process costs a controller step: the same controller inline and
behind the worker's pipe, side by side, on one wire of the 2 x 3 array.

Prints medians over several runs. Usage: python bench/controller_worker.py [--controller NAME] [--steps N] [--runs R]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from controller_service import registry  # noqa: E402
from controller_service.base import Observation  # noqa: E402
from controller_service.worker import SupervisedController  # noqa: E402
from nanowire_core.scenario import load_scenario  # noqa: E402


def per_step_us(step, steps: int, x: np.ndarray) -> float:
    t = time.perf_counter()
    for k in range(steps):
        step(Observation(k, 0.1 * k, x[:1], x[1:2], x[2:3]))
    return (time.perf_counter() - t) / steps * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="independent")
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    scenario = load_scenario("one-wire")
    x = scenario.initial_state()
    inline = registry.create(args.controller)
    inline.reset(scenario)
    worker = SupervisedController(args.controller)
    worker.reset(scenario)
    try:
        a, b = [], []
        for _ in range(args.runs):  # interleaved, so drifts of the machine hit both alike
            a.append(per_step_us(inline.step, args.steps, x))
            b.append(per_step_us(lambda o: worker.step(o, 2.0), args.steps, x))
    finally:
        worker.close()
    ma, mb = float(np.median(a)), float(np.median(b))
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}")
    print(f"controller {args.controller}, one wire, {args.steps} steps x {args.runs} runs (medians)")
    print(f"inline:            {ma:8.1f} us per step")
    print(f"supervised worker: {mb:8.1f} us per step  -> the worker costs {mb - ma:.1f} us per step")


if __name__ == "__main__":
    main()
