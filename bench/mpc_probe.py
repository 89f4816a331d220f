"""Run one scenario in process with the MPC controller and the plant FMU, and print the figures.

The loop stops at the first step at which every wire is within the scenario's tolerance of its
target (all at the same step) or after max_steps. Printed: steps, final error per wire (um),
solve time median / p95 / max, solver statuses.

    python bench/mpc_probe.py paper-mpc-4
    python bench/mpc_probe.py paper-mpc-6 --max-steps 3000 --set horizon=8 --set solver=ipopt
    python bench/mpc_probe.py one-wire --json

``--set KEY=VALUE`` overrides a [controller] setting for the run (VALUE is read as JSON, else as
a string); the settings themselves are documented in docs/controllers.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller_service.mpc import MPCController  # noqa: E402
from twin.inprocess import run_in_process  # noqa: E402
from nanowire_core.scenario import load_scenario  # noqa: E402



def _value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def run(scenario, max_steps: int | None = None, progress: bool = True, controller=None) -> dict:
    """Closed loop of scenario: steps, arrival, final errors (um), solve times (ms), statuses."""
    ctrl = controller or MPCController()
    statuses, u_max = Counter(), [0.0]

    def seen(k, outputs, cmd) -> None:
        statuses[cmd.diagnostics.status] += 1
        u_max[0] = max(u_max[0], float(np.max(np.abs(cmd.u_V))))

    t_wall = time.perf_counter()
    r = run_in_process(scenario, ctrl, progress=progress, max_steps=max_steps, on_command=seen)
    s = r.summary
    return {
        "scenario": scenario.name,
        "steps": s.steps,
        "arrived": bool(s.success),
        "final_error_um": list(s.final_error_um),
        "solve_ms_median": s.solve_ms["median"],
        "solve_ms_p95": s.solve_ms["p95"],
        "solve_ms_max": s.solve_ms["max"],
        "u_max_V": u_max[0],
        "statuses": dict(statuses),
        "wall_s": time.perf_counter() - t_wall,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", help="bundled scenario name or TOML file")
    ap.add_argument("--max-steps", type=int, default=None, help="default: the scenario's max_steps")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a [controller] setting (JSON value), repeatable")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    args = ap.parse_args(argv)
    scenario = load_scenario(args.scenario)
    if args.set:
        changes = {}
        for item in args.set:
            key, _, val = item.partition("=")
            changes[key.strip()] = _value(val.strip())
        scenario = scenario.with_changes(controller=changes)
    r = run(scenario, args.max_steps, progress=not (args.no_progress or args.json))
    if args.json:
        print(json.dumps(r))
        return 0
    errs = ", ".join(f"{e:.2f}" for e in r["final_error_um"])
    verdict = "arrived" if r["arrived"] else "NOT arrived"
    print(f"{r['scenario']}: {verdict} after {r['steps']} steps")
    print(f"  final error per wire (um): {errs}")
    print(f"  solve time ms: median {r['solve_ms_median']:.2f}  p95 {r['solve_ms_p95']:.2f}  "
          f"max {r['solve_ms_max']:.2f}")
    print(f"  max |u| {r['u_max_V']:.1f} V, statuses {r['statuses']}, wall {r['wall_s']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
