"""MPC in realtime over the bus: the share of steps answered with a fallback (the worker's budget
overrun or a failed solve), the solve median and p95, whether every wire arrived and the distance
the farthest one was left from its target, for random family cases (--cases per size, drawn with
--seed), each variant on the same cases in the same run (the bus's diagnostics carry no iteration
counts: bench/mpc_solve.py's in-process runs have them).

Each case is written as a scenario file with [run] mode = "realtime" and run by ``twin run`` (twin,
FMU and controller worker as separate processes on Zenoh); the figures are read back from its
recording (``diagnostics()``'s "fallback"). Variants as bench/mpc_solve.py's. Usage:
  python bench/realtime.py [--sizes 2x3:12,3x3:18,5x5:25] [--variants "full=scheme:full;rti=scheme:rti"] [--seed 7]
                           [--cases 3] [--max-steps 3000]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
from mpc_solve import DEFAULT_VARIANTS, parse_variants  # noqa: E402

from nanowire_core.scenario import Scenario  # noqa: E402
from twin.recording import read_recording  # noqa: E402
from twin.sweep import Family, family_scenario  # noqa: E402

DEFAULT_SIZES = "2x3:12,3x3:18"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default=DEFAULT_SIZES, help=f"rowsxcols:wires (default {DEFAULT_SIZES}; 5x5:25 too if time allows)")
    ap.add_argument("--variants", default=DEFAULT_VARIANTS, help="name=setting:value+...;... (MPC settings)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--max-steps", type=int, default=3000)
    ap.add_argument("--cases", type=int, default=1, help="random cases per size")
    args = ap.parse_args()
    variants = parse_variants(args.variants)
    for name, settings in variants:
        print(f"  {name}: {settings or 'defaults'}")
    print("| array | wires | case | variant | steps | fallback steps | share | solve median (ms) | p95 (ms) | arrived "
          "| farthest left (um) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory(prefix="realtime-") as tmp:
        for item in args.sizes.split(","):
            shape, wires = item.split(":")
            rows, cols = (int(v) for v in shape.split("x"))
            fam = Family(name=f"rt-{rows}x{cols}-{wires}", base="paper-mpc-4", rows=rows, cols=cols,
                         wires=(int(wires), int(wires)), max_steps=args.max_steps)  # fmt: skip
            for index in range(args.cases):
                case = family_scenario(fam, index, args.seed)
                for name, settings in variants:
                    row = run_realtime(case, settings, Path(tmp) / f"{rows}x{cols}-{wires}-{index}-{name}")
                    print(f"| {rows} x {cols} | {wires} | {index} | {name} | {row['steps']} | {row['fallbacks']} | "
                          f"{100 * row['fallbacks'] / max(row['steps'], 1):.1f} % | {row['median_ms']:.1f} | "
                          f"{row['p95_ms']:.1f} | {row['arrived']} | {row['left_um']:.1f} |", flush=True)


def run_realtime(case: dict, settings: dict, stem: Path) -> dict:
    """One realtime bus run of the case with the MPC's settings: its steps, fallbacks, solve
    median and p95."""
    scenario = {**case, "run": {**case.get("run", {}), "mode": "realtime"},
                "controller": {**case.get("controller", {}), "name": "mpc", **settings}}  # fmt: skip
    path, record = stem.with_suffix(".toml"), stem.with_suffix(".mcap")
    path.write_text(Scenario.from_dict(scenario).to_toml())
    out = subprocess.run(["twin", "run", str(path), "--record", str(record), "--force", "--json"],
                         capture_output=True, text=True)  # fmt: skip
    summary = json.loads(out.stdout.strip().splitlines()[-1]) if out.returncode in (0, 1) and out.stdout.strip() else {}
    diags = read_recording(record).diagnostics() if record.exists() else []
    fallbacks = sum(bool(d.get("fallback")) for d in diags)
    times = [d["solve_time_s"] for d in diags if d.get("solve_time_s") is not None]
    return {"steps": len(diags), "fallbacks": fallbacks, "arrived": bool(summary.get("success")),
            "left_um": float(summary.get("max_final_error_um", float("nan"))),
            "median_ms": 1e3 * float(np.median(times)) if times else float("nan"),
            "p95_ms": 1e3 * float(np.percentile(times, 95)) if times else float("nan")}


if __name__ == "__main__":
    main()
