"""How long the MPC takes on the states of the run where fatrop once hung
(tests/data/mpc_hang_states.json, 25 steps from 1441), step by step, over several runs: each step's
time, the steps that fell back (the hang, when it strikes, is ended at the solve limit: the default
max_solve_time_s, 1 s, where the test gives ten), and how the slowest step compares with the
controller service's lockstep step budget (2 s).

tests/test_mpc_repro.py holds the behaviour (every step returns with a safe command, solved or a
fallback its killed solve reports); the seconds are this bench's, since one sample of them on a
shared machine proves nothing. Prints one line per run, then the median and spread over the runs.
Usage: python bench/mpc_repro.py [--runs N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from test_mpc_repro import SCRIPT, STATES  # noqa: E402

STEP_BUDGET_S = 2.0  # controller_service.service.LOCKSTEP_BUDGET_S


def one_run() -> list[dict]:
    done = subprocess.run([sys.executable, "-c", SCRIPT, str(STATES)], cwd=ROOT, capture_output=True, text=True,
                          timeout=1800, check=False)  # fmt: skip
    if done.returncode != 0:
        raise SystemExit(done.stderr[-3000:])
    return [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")][1:]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    print(f"{platform.node()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; {args.runs} runs of 25 steps")
    medians, slowest, over = [], [], 0
    for i in range(args.runs):
        steps = one_run()
        t = np.array([r["elapsed_s"] for r in steps])
        fell = [f"{r['step']}: {r['status']}" for r in steps if r["fallback"]]
        medians.append(float(np.median(t)))
        slowest.append(float(t.max()))
        over += int(np.sum(t > STEP_BUDGET_S))
        print(f"run {i + 1}: step median {np.median(t) * 1e3:.0f} ms, p95 {np.percentile(t, 95) * 1e3:.0f} ms, "
              f"max {t.max():.2f} s (step {steps[int(t.argmax())]['step']}); fallbacks: {fell or 'none'}")  # fmt: skip
    m, s = np.array(medians), np.array(slowest)
    print(f"over {args.runs} runs: step median {np.median(m) * 1e3:.0f} ms ({m.min() * 1e3:.0f}-{m.max() * 1e3:.0f}); "
          f"slowest step {np.median(s):.2f} s ({s.min():.2f}-{s.max():.2f}), {np.median(s) / STEP_BUDGET_S:.2f} x the "
          f"{STEP_BUDGET_S:g} s step budget; {over} steps over it")  # fmt: skip


if __name__ == "__main__":
    main()
