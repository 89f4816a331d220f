"""Closed-loop steps of MPC variants on the same cases, side by side: the bundled MPC scenarios and
random families nobody tuned (2 x 3 with 2-6 wires, with and without +-30 % model mismatch, 3 x 3
with 5-9 wires), run as one `twin sweep` on the local cluster.

Prints per variant the successes and the steps, and against the first variant the ratio of steps
on the cases both reached (total and per-case median). Solve times here come from two workers
sharing two cores: take those from bench/mpc_solve.py. Usage:
  python bench/mpc_steps.py [--cases N] [--variants NAME=k:v+k:v;...] [-o DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.mpc_solve import parse_variants  # noqa: E402
from twin.sweep import ControllerSpec, run_sweep  # noqa: E402

# the solver as it was (exact field, interpreted, unscaled cost, fatrop's default bound push), then
# the defaults and the first-order field
DEFAULT_VARIANTS = (
    "before=field_model:exact+compile:false+expand:true+cost_scale:1+bound_push:0.01+solver:fatrop;"
    "now=;linear=field_model:linear"
)

SPEC = """
seed = 23
time_limit_s = 1200
scenarios = ["paper-mpc-4", "paper-mpc-5", "paper-mpc-6"]
controllers = [{controllers}]

[[family]]
name = "random-2x3"
cases = {cases}
wires = [2, 6]
move_um = [50, 150]
max_steps = 3000

[[family]]
name = "random-2x3-mismatch"
cases = {half}
wires = [2, 4]
move_um = [50, 150]
mismatch = 0.3
max_steps = 3000

[[family]]
name = "random-3x3"
cases = {half}
rows = 3
cols = 3
wires = [5, 9]
move_um = [50, 150]
max_steps = 3000
"""


def toml_table(name: str, settings: dict) -> str:
    return "{ " + ", ".join([f'name = "{name}"'] + [f"{k} = {json.dumps(v)}" for k, v in settings.items()]) + " }"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=10, help="random 2 x 3 cases (half as many in the other families)")
    ap.add_argument("--variants", default=DEFAULT_VARIANTS, help="name=setting:value+...;... (MPC settings)")
    ap.add_argument("-o", "--output", help="sweep directory (default: a temporary one)")
    args = ap.parse_args()
    variants = parse_variants(args.variants)
    controllers = ", ".join(toml_table("mpc", s) for _, s in variants)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.output or tmp)
        out.mkdir(parents=True, exist_ok=True)
        spec = out / "spec.toml"
        spec.write_text(SPEC.format(controllers=controllers, cases=args.cases, half=max(1, args.cases // 2)))
        rows = run_sweep(spec, out / "sweep", progress=True)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}")
    by: dict[str, dict[str, dict]] = {}
    for r in rows:
        by.setdefault(r["controller"], {})[r["scenario"]] = r
    names = [name for name, _ in variants]
    keys = [ControllerSpec("mpc", tuple(sorted(s.items()))).label for _, s in variants]
    base = by[keys[0]]
    print("| variant | cases | reached | steps (reached by all) | ratio to " + names[0] + " | per-case ratio: median | worst |")
    print("|---|---|---|---|---|---|---|")
    common = [s for s in base if all(by[k].get(s, {}).get("success") == "True" for k in keys)]
    for name, key in zip(names, keys):
        rs = by[key]
        ok = sum(1 for r in rs.values() if r["success"] == "True")
        steps = sum(int(rs[s]["steps"]) for s in common)
        ratios = [int(rs[s]["steps"]) / int(base[s]["steps"]) for s in common]
        total0 = sum(int(base[s]["steps"]) for s in common)
        print(f"| {name} | {len(rs)} | {ok} | {steps} | {steps / total0:.3f} | {np.median(ratios):.3f} | "
              f"{max(ratios):.3f} |")
    errors = [(r["controller"], r["scenario"], r["error"]) for r in rows if r["error"]]
    for e in errors:
        print("error:", *e)


if __name__ == "__main__":
    main()
