"""The paper's results beside ours: every bundled paper scenario, in process, with the real FMU.

For each scenario: the paper's result, our steps, our max final error, success, the controller's
solve time (median / p95), and the physical floor - the fewest steps any controller could need:
max over wires of distance / (largest speed the bounded voltages can give that wire at its start,
times dt) - with our steps divided by it, and the joint floor of the array moved by one field
(``twin.floor.joint_floor``) with our steps divided by that.

The two-stage law is open loop and its paper figure is the error after its k steps, so it is run
for exactly k steps (and the step at which every wire was first within tolerance is given too).
Usage: python bench/paper_table.py [--only NAME ...] [--baseline] [--field F] [--nominal-field F]
(F: array or superposition; --nominal-field superposition measures a controller that predicts with
superposed disks against the array solved together.)
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path


sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from twin.floor import joint_floor, physical_floor  # noqa: E402
from twin.inprocess import run_in_process  # noqa: E402
from nanowire_core.scenario import FIELD_MODELS, bundled_scenarios  # noqa: E402

PAPER = {
    "paper-two-stage-3-k800": "max error 16.7 um",
    "paper-two-stage-3-k2500": "max error 2.81 um",
    "paper-two-stage-4-k800": "max error 4.27 um",
    "paper-two-stage-5-k3000": "failed",
    "paper-mpc-4": "236 steps",
    "paper-mpc-5": "1052 steps",
    "paper-mpc-6": "13700 steps",
}


def row(scenario, controller: str) -> dict:
    floor, joint = physical_floor(scenario), joint_floor(scenario)
    t0 = time.perf_counter()
    if controller == "two-stage":
        k = int(scenario.controller["k"])
        first = run_in_process(scenario, controller, max_steps=k)
        after_k = run_in_process(scenario, controller, max_steps=k, stop_on_success=False)
        s = after_k.summary
        steps, success, err = (first.summary.steps if first.summary.success else None), s.success, s.max_final_error_um
        solve = s.solve_ms
    else:
        s = run_in_process(scenario, controller).summary
        steps, success, err, solve = s.steps, s.success, s.max_final_error_um, s.solve_ms
    return {
        "scenario": scenario.name,
        "method": controller,
        "wires": scenario.n_wires,
        "paper": PAPER.get(scenario.name, "-") if controller == scenario.controller["name"] else "-",
        "steps": steps,
        "max_err": err,
        "success": success,
        "solve": solve,
        "floor": floor,
        "joint": joint,
        "wall": time.perf_counter() - t0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", metavar="NAME", help="only these scenarios")
    ap.add_argument("--baseline", action="store_true", help="also run the independent-control baseline")
    ap.add_argument("--field", choices=FIELD_MODELS, help="the plant's field model (default: each scenario's)")
    ap.add_argument("--nominal-field", choices=FIELD_MODELS, help="the controllers' (default: the plant's)")
    args = ap.parse_args()
    scenarios = [s for s in bundled_scenarios() if s.name in PAPER and (not args.only or s.name in args.only)]
    for i, sc in enumerate(scenarios):
        if args.field:
            sc = sc.with_changes(device={"field": args.field})
        if args.nominal_field:
            sc = sc.with_changes(nominal={"field": args.nominal_field})
        scenarios[i] = sc
    rows = []
    for sc in scenarios:
        names = [sc.controller["name"]] + (["independent"] if args.baseline else [])
        for name in names:
            r = row(sc, name)
            rows.append(r)
            print(f"{r['scenario']} {r['method']}: steps {r['steps']}, max error {r['max_err']:.2f} um, "
                  f"{r['wall']:.0f} s", file=sys.stderr)  # fmt: skip
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}; "
          f"plant field {args.field or 'as bundled'}, controllers' field {args.nominal_field or 'as the plant'}\n")
    print("| scenario | method | wires | paper | our steps | our max final error (um) | success | "
          "solve median / p95 (ms) | floor (steps) | steps / floor | joint floor | steps / joint |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        steps = "-" if r["steps"] is None else str(r["steps"])
        ratio = "-" if r["steps"] is None else f"{r['steps'] / r['floor']:.1f}"
        per_joint = "-" if r["steps"] is None else f"{r['steps'] / r['joint']:.2f}"
        print(f"| {r['scenario']} | {r['method']} | {r['wires']} | {r['paper']} | {steps} | {r['max_err']:.2f} | "
              f"{'yes' if r['success'] else 'no'} | {r['solve']['median']:.2f} / {r['solve']['p95']:.2f} | "
              f"{r['floor']:.0f} | {ratio} | {r['joint']:.0f} | {per_joint} |")  # fmt: skip
    print("\ntwo-stage rows: error after the k planned steps; 'our steps' is the first step with every wire "
          "within tolerance ('-' if never).")


if __name__ == "__main__":
    main()
