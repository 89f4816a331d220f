"""MPC solve time (median, p95, p99), steps and path length against wire count and array size,
variants side by side (by default the full solve against the real-time iteration): bundled
scenarios and random family scenarios (seeded; the plant's noise on with --noise), each run in
process until it arrives (or for --steps), every variant on the same cases in the same run; the
solve figures pool every step of the cases of a row, steps are summed, and the path figure is
the median wire's path length over its start-to-target distance. "steps / first" is the median
over the row's cases of each case's steps against the first variant's on the same case (issue
23's ratio of the new scheme to the full solve), and "steps / floor" the median over the row's
cases that arrived of each case's steps against its physical floor (``twin.floor``: the fewest
steps any controller could need, each wire alone at its top speed), and "steps / joint" the same
against the joint floor of the array moved by one field (``twin.floor.joint_floor``; "-" beyond
its electrode count).

Prints one row per case set and variant. Usage:
  python bench/mpc_solve.py [--steps N] [--scenarios paper-mpc-6] [--sizes 2x3:6,4x4:16]
                            [--variants NAME=k:v+k:v;...] [--noise]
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

from twin.floor import JOINT_MAX_ELECTRODES, joint_floor, physical_floor  # noqa: E402
from twin.inprocess import run_in_process  # noqa: E402
from nanowire_core.scenario import Scenario, load_scenario  # noqa: E402
from twin.sweep import Family, family_scenario  # noqa: E402
from twin.sweep.cases import path_ratios  # noqa: E402

DEFAULT_SIZES = "4x4:16"
DEFAULT_VARIANTS = "full=scheme:full;rti=scheme:rti"
# the solver as it was (exact field, interpreted, unscaled cost, fatrop's default bound push), and
# the alternatives of the full solve: the two solvers with the frozen and the first-order field
SOLVER_VARIANTS = (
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
    ap.add_argument("--steps", type=int, default=None, help="steps per case (default: until it arrives)")
    ap.add_argument("--scenarios", default="paper-mpc-6", help="bundled scenarios, comma separated ('' for none)")
    ap.add_argument("--sizes", default=DEFAULT_SIZES, help=f"rowsxcols:wires, comma separated (default {DEFAULT_SIZES})")
    ap.add_argument("--variants", default=DEFAULT_VARIANTS,
                    help=f"name=setting:value+...;... (MPC settings; the solvers': {SOLVER_VARIANTS})")
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--cases", type=int, default=1, help="random cases per size")
    ap.add_argument("--noise", action="store_true",
                    help="the random cases with the plant's Brownian noise on ([run] noise)")
    args = ap.parse_args()
    variants = parse_variants(args.variants)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}")
    print(f"MPC, {args.steps or 'until arrival,'} steps in process, {args.cases} random cases per size"
          f"{', noise on' if args.noise else ''}")
    for name, settings in variants:
        print(f"  {name}: {settings or 'defaults'}")
    print("| cases | wires | variant | solve median (ms) | p95 (ms) | p99 (ms) | max (ms) | steps | steps / first "
          "| steps / floor | steps / joint | arrived | path / distance |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for label, wires, cases in case_sets(args):
        floors = np.array([physical_floor(Scenario.from_dict(case)) for case in cases])
        joints = np.array([_joint(Scenario.from_dict(case)) for case in cases])
        first = None
        for name, settings in variants:
            figures = [run_figures(Scenario.from_dict({**case, "controller": {**case.get("controller", {}),
                                                                           "name": "mpc", **settings}}), args.steps)
                       for case in cases]  # fmt: skip
            ms = 1e3 * np.concatenate([f["times"] for f in figures])
            ratio = np.median(np.concatenate([f["path_ratio"] for f in figures]))
            steps = np.array([f["steps"] for f in figures], dtype=float)
            first = steps if first is None else first
            arrived = np.array([f["arrived"] for f in figures])
            # a case that did not arrive has no steps to the floor: its run was cut, not finished
            per_floor = f"{np.median(steps[arrived] / floors[arrived]):.2f}" if arrived.any() else "-"
            joint = arrived & np.isfinite(joints)
            per_joint = f"{np.median(steps[joint] / joints[joint]):.2f}" if joint.any() else "-"
            print(f"| {label} | {wires} | {name} | {np.median(ms):.1f} | {np.percentile(ms, 95):.1f} | "
                  f"{np.percentile(ms, 99):.1f} | {ms.max():.1f} | {int(steps.sum())} | "
                  f"{np.median(steps / first):.3f} | {per_floor} | {per_joint} | {int(arrived.sum())}/{len(figures)} | "
                  f"{ratio:.2f} |", flush=True)


def case_sets(args) -> list[tuple[str, int, list[dict]]]:
    """(label, wires, scenario dicts) of every row: the bundled scenarios, then the random sizes."""
    out = []
    for name in filter(None, args.scenarios.split(",")):
        sc = load_scenario(name)
        out.append((name, sc.n_wires, [sc.to_dict()]))
    for item in filter(None, args.sizes.split(",")):
        shape, wires = item.split(":")
        rows, cols = (int(v) for v in shape.split("x"))
        fam = Family(name=f"solve-{rows}x{cols}-{wires}", base="paper-mpc-4", rows=rows, cols=cols,
                     wires=(int(wires), int(wires)), move_um=(40.0, 80.0), noise=args.noise)  # fmt: skip
        out.append((f"{rows} x {cols} random", int(wires), [family_scenario(fam, i, args.seed) for i in range(args.cases)]))
    return out


def _joint(scenario) -> float:
    """The joint floor, NaN beyond the electrodes whose sign patterns it visits."""
    return joint_floor(scenario) if scenario.n_electrodes <= JOINT_MAX_ELECTRODES else float("nan")


def run_figures(scenario, steps: int | None) -> dict:
    """One run's solve times (s), steps, whether it arrived and each wire's path length over its
    start-to-target distance."""
    times = []
    r = run_in_process(scenario, "mpc", max_steps=steps,
                       on_command=lambda k, out, cmd: times.append(cmd.diagnostics.solve_time_s))  # fmt: skip
    return {"times": np.array(times), "steps": len(times), "arrived": bool(r.summary.success),
            "path_ratio": path_ratios(r.states, scenario.targets_m())}


if __name__ == "__main__":
    main()
