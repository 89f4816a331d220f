"""MPC solve time, median and p95, against wire count and array size, solver variants side by side:
random family scenarios (seeded), each run in process for a fixed number of steps, every variant on
the same cases in the same run; the figures pool every step of the cases of a size.

Prints one row per size and variant. Usage:
  python bench/mpc_solve.py [--steps N] [--sizes 2x3:6,4x4:16] [--variants NAME=k:v+k:v;...]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tomllib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from twin.inprocess import run_in_process  # noqa: E402
from nanowire_core.scenario import Scenario  # noqa: E402
from twin.sweep import Family, family_scenario  # noqa: E402

DEFAULT_SIZES = "2x3:4,2x3:6,3x3:9,4x4:16"
# the solver as it was (exact field, interpreted, unscaled cost, fatrop's default bound push), and
# the alternatives now: the two solvers with the frozen and the first-order field
DEFAULT_VARIANTS = (
    "before=field_model:exact+compile:false+expand:true+cost_scale:1+bound_push:0.01+solver:fatrop;"
    "fatrop=solver:fatrop;ipopt=solver:ipopt;"
    "fatrop-linear=solver:fatrop+field_model:linear;ipopt-linear=solver:ipopt+field_model:linear;"
    "fatrop-exact=solver:fatrop+field_model:exact"
)


def parse_variants(text: str) -> list[tuple[str, dict]]:
    """'name=k:v+k:v;name2=' -> [(name, {k: v})], values as TOML would read them."""
    out = []
    for item in filter(None, text.split(";")):
        name, _, body = item.partition("=")
        settings = {}
        for kv in filter(None, body.split("+")):
            k, _, v = kv.partition(":")
            try:
                settings[k] = tomllib.loads(f"v = {v}")["v"]
            except tomllib.TOMLDecodeError:  # a bare word: a string
                settings[k] = v
        out.append((name, settings))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--sizes", default=DEFAULT_SIZES, help=f"rowsxcols:wires, comma separated (default {DEFAULT_SIZES})")
    ap.add_argument("--variants", default=DEFAULT_VARIANTS, help="name=setting:value+...;... (MPC settings)")
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--cases", type=int, default=3, help="random cases per size")
    args = ap.parse_args()
    variants = parse_variants(args.variants)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}")
    print(f"MPC (horizon 5, full heading model), {args.steps} steps in process, {args.cases} random cases per size")
    for name, settings in variants:
        print(f"  {name}: {settings or 'defaults'}")
    print("| array | wires | variant | solve median (ms) | p95 (ms) | max (ms) |")
    print("|---|---|---|---|---|---|")
    for item in args.sizes.split(","):
        shape, wires = item.split(":")
        rows, cols = (int(v) for v in shape.split("x"))
        fam = Family(name=f"solve-{rows}x{cols}-{wires}", base="paper-mpc-4", rows=rows, cols=cols,
                     wires=(int(wires), int(wires)), move_um=(40.0, 80.0), max_steps=args.steps)  # fmt: skip
        cases = [family_scenario(fam, i, args.seed) for i in range(args.cases)]
        for name, settings in variants:
            times = []
            for case in cases:
                scenario = Scenario.from_dict({**case, "controller": {"name": "mpc", **settings}})
                times += solve_times(scenario)
            ms = 1e3 * np.array(times)
            print(f"| {rows} x {cols} | {wires} | {name} | {np.median(ms):.1f} | {np.percentile(ms, 95):.1f} | "
                  f"{ms.max():.1f} |", flush=True)


def solve_times(scenario) -> list[float]:
    """Every step's solve time (s) of the MPC on the scenario, in process."""
    times = []
    run_in_process(scenario, "mpc", on_command=lambda k, out, cmd: times.append(cmd.diagnostics.solve_time_s))
    return times


if __name__ == "__main__":
    main()
