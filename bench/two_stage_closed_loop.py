"""The two-stage closed loop (estimator rls, re-planned from the observed poses) on fresh random
cases, side by side in one run: the fixed plan horizon (re-plans for the steps left of k), the
receding horizon (setting ``horizon = "receding"``), the receding horizon with a magnitude per wire
(setting ``magnitudes``; the closed loop's default up to rows*cols / 2 wires), and that with pairs
routed apart (setting ``pass_apart_um``). ``--only`` runs some of them.

    python bench/two_stage_closed_loop.py [--cases 20] [--seed 2027] [--base paper-two-stage-3-k2500]
        [--wires 2 3] [--mismatch 0.3] [--max-steps 6000] [--jobs 2] [--only SETTING ...] [--draws NAME]

Each case is drawn by ``twin.sweep.family_scenario`` (nobody picks them), noise on, zeta and
epsilon off by up to +-mismatch in the controller's model. Prints, per setting, the success rate
with its 95 % Wilson interval, the median and largest steps of the successes, the largest final
error over all cases, and each case's wires, steps and final error.
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nanowire_core.scenario import Scenario
from twin.inprocess import run_in_process
from twin.sweep import Family, family_scenario, wilson

SETTINGS = {
    "fixed k": {"name": "two-stage", "estimator": "rls", "horizon": "k"},
    "receding": {"name": "two-stage", "estimator": "rls", "horizon": "receding", "magnitudes": "common"},
    "receding per-wire": {"name": "two-stage", "estimator": "rls", "horizon": "receding", "magnitudes": "per-wire"},
    "per-wire passing apart": {"name": "two-stage", "estimator": "rls", "horizon": "receding", "magnitudes": "per-wire",
                               "pass_apart_um": 100.0},
}


def run_case(args: tuple) -> dict:
    fam, index, seed, controller = args
    d = family_scenario(fam, index, seed)
    d["controller"] = dict(controller)
    s = Scenario.from_dict(d, source=d["name"])
    t0 = time.perf_counter()
    r = run_in_process(s)
    return {"index": index, "wires": s.n_wires, "success": r.summary.success, "steps": r.summary.steps,
            "error_um": r.summary.max_final_error_um, "wall_s": time.perf_counter() - t0}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=20)
    ap.add_argument("--seed", type=int, default=2027)
    ap.add_argument("--base", default="paper-two-stage-3-k2500")
    ap.add_argument("--wires", type=int, nargs=2, default=(2, 3))
    ap.add_argument("--mismatch", type=float, default=0.3)
    ap.add_argument("--max-steps", type=int, default=6000)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--draws", default=None, help="draw the cases as the sweep family of this name does")
    ap.add_argument("--only", nargs="+", choices=list(SETTINGS), help="run only these settings")
    a = ap.parse_args()
    settings = {k: v for k, v in SETTINGS.items() if not a.only or k in a.only}
    fam = Family(name="two-stage-closed-loop", base=a.base, cases=a.cases, wires=tuple(a.wires),
                 mismatch=a.mismatch, noise=True, max_steps=a.max_steps, draws=a.draws)  # fmt: skip
    jobs = [(fam, i, a.seed, c) for c in settings.values() for i in range(a.cases)]
    with ProcessPoolExecutor(a.jobs) as pool:
        rows = list(pool.map(run_case, jobs))
    print(f"family: {a.base}, {a.cases} cases, {a.wires[0]}-{a.wires[1]} wires, +-{a.mismatch:.0%} mismatch, "
          f"noise, {a.max_steps} steps, seed {a.seed}")  # fmt: skip
    for k, name in enumerate(settings):
        rs = rows[k * a.cases : (k + 1) * a.cases]
        ok = [r for r in rs if r["success"]]
        lo, hi = wilson(len(ok), len(rs))
        steps = np.array([r["steps"] for r in ok]) if ok else np.array([np.nan])
        print(f"{name:>18}: {len(ok)}/{len(rs)} arrived ({lo:.0%}-{hi:.0%}), steps median {np.median(steps):.0f} "
              f"max {np.max(steps):.0f}, largest final error {max(r['error_um'] for r in rs):.1f} um, "
              f"wall {sum(r['wall_s'] for r in rs):.0f} s")  # fmt: skip
        print("                  " + ", ".join(
            f"#{r['index']} {r['wires']}w {r['steps']} {r['error_um']:.1f}um" for r in rs))  # fmt: skip


if __name__ == "__main__":
    main()
