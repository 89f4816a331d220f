"""Run the two-stage controller against the plant FMU in process and print how it did.

    python bench/two_stage_probe.py paper-two-stage-3-k2500 [more scenarios] [--set key=value ...]
        [--full]

For each scenario: steps run, whether all wires arrived, the final error of every wire (um), the
largest deviation of the plant from the stage-1 trajectory, and the stage-2 time per step
(median / p95 / max, ms). The run stops at the first step at which every wire is within the
scenario's tolerance, or at max_steps. ``--full`` runs on to max_steps regardless and also prints
the error at the end of the plan (step k). ``--set`` overrides [controller] settings (value parsed
as TOML: numbers, true/false, "strings").

``--apart`` prints instead what keeping the field along two nearby wires costs: three wires on the
2 x 3 array at 500 V, two of them on a line 60 um above the lower row at a distance d, the third far
off; for random heading combinations, the largest voltage (in bounds) that 1e5 V/m along one wire
alone needs, median and 10th percentile per wire.
"""

from __future__ import annotations

import argparse
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller_service.two_stage import TwoStageController  # noqa: E402
from twin.inprocess import run_in_process  # noqa: E402
from nanowire_core.scenario import load_scenario  # noqa: E402

UM = 1e-6


@dataclass
class ProbeResult:
    name: str
    steps: int
    first_arrival: int | None  # first step with every wire within tolerance
    final_error_um: np.ndarray
    plan_end_error_um: np.ndarray | None
    max_deviation_um: float
    solve_times_s: np.ndarray
    plan_time_s: float
    statuses: dict

    def lines(self) -> list[str]:
        t = self.solve_times_s * 1e3
        err = ", ".join(f"{e:.2f}" for e in self.final_error_um)
        arrived = "no" if self.first_arrival is None else f"at step {self.first_arrival}"
        out = [
            f"{self.name}: steps {self.steps}, all within tolerance {arrived}, "
            f"max final error {self.final_error_um.max():.2f} um",
            f"  final error per wire (um): {err}",
        ]
        if self.plan_end_error_um is not None:
            e = ", ".join(f"{x:.2f}" for x in self.plan_end_error_um)
            worst = self.plan_end_error_um.max()
            out.append(f"  error at the end of the plan (um): {e}  (max {worst:.2f})")
        out.append(f"  max deviation from the stage-1 trajectory: {self.max_deviation_um:.2f} um")
        out.append(f"  stage-1 plan: {self.plan_time_s * 1e3:.0f} ms")
        if t.size:
            out.append(
                f"  stage-2 time per step: median {np.median(t):.3f} ms, "
                f"p95 {np.percentile(t, 95):.3f} ms, max {t.max():.3f} ms ({t.size} steps)"
            )
        out.append("  statuses: " + ", ".join(f"{k} {v}" for k, v in sorted(self.statuses.items())))
        return out


def run(scenario, full: bool = False, controller: TwoStageController | None = None) -> ProbeResult:
    """Co-simulate scenario with the two-stage controller; see the module docstring."""
    ctrl = controller or TwoStageController()
    targets = scenario.targets_m()
    tol = scenario.tolerance_m
    times, statuses = [], {}
    track = {"plan_end": None, "max_dev": 0.0, "first_arrival": None}

    def errors(x, y):
        return np.hypot(x - targets[:, 0], y - targets[:, 1])

    def seen(step, out, cmd) -> None:  # out: the poses this command answers
        track.setdefault("plan_time", ctrl.plan.solve_time_s)  # the first stage-1 plan's
        err = errors(out[0], out[1])
        if track["first_arrival"] is None and np.all(err <= tol):
            track["first_arrival"] = step
        d = cmd.diagnostics
        statuses[d.status] = statuses.get(d.status, 0) + 1
        if d.extra.get("stage") == "track":
            times.append(d.solve_time_s)
        plan = ctrl.plan
        j = step - plan.start
        if 0 <= j <= plan.steps:
            dev = np.hypot(out[0] - plan.trajectory[j][:, 0], out[1] - plan.trajectory[j][:, 1])
            track["max_dev"] = max(track["max_dev"], float(dev.max()))
        if step == plan.start + plan.steps:
            track["plan_end"] = err.copy()

    r = run_in_process(scenario, ctrl, stop_on_success=not full, on_command=seen)
    plan_time = track.get("plan_time", ctrl.plan.solve_time_s)
    steps, n = r.summary.steps, scenario.n_wires
    err = errors(r.states[-1, :n], r.states[-1, n : 2 * n])
    first_arrival, plan_end, max_dev = track["first_arrival"], track["plan_end"], track["max_dev"]
    if first_arrival is None and np.all(err <= tol):
        first_arrival = steps
    if plan_end is None and steps == ctrl.plan.start + ctrl.plan.steps:
        plan_end = err.copy()
    return ProbeResult(
        scenario.name,
        steps,
        first_arrival,
        err / UM,
        None if plan_end is None else plan_end / UM,
        max_dev / UM,
        np.asarray(times),
        plan_time,
        statuses,
    )


def _parse_set(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        out[key.strip()] = tomllib.loads(f"v = {value.strip()}")["v"]
    return out


def apart_costs(samples: int = 2000) -> None:
    """The table of ``--apart`` (module docstring)."""
    from controller_service.nominal import NominalModel
    from controller_service.two_stage import stage2_rows
    from controller_service.two_stage_wires import magnitude_voltages

    model = NominalModel(load_scenario("paper-two-stage-3-k2500"))
    rng = np.random.default_rng(0)
    print("distance (um): voltage per 1e5 V/m along one wire, in bounds, median (p10) for wires 1, 2 and the far 3")
    for d in (10, 20, 40, 60, 100, 150):
        pos = np.array([[350 + d / 2, 60], [350 - d / 2, 60], [106, 215]]) * UM
        gain = model.gains(pos)
        headings = rng.uniform(0, np.pi, (samples, 3))
        z = magnitude_voltages(*stage2_rows(np.broadcast_to(gain, (samples,) + gain.shape), headings, model.u_bound))
        need = np.max(np.abs(z), axis=1)
        med, p10 = np.median(need, axis=0), np.quantile(need, 0.1, axis=0)
        print(f"  {d:>4}: " + ", ".join(f"{a:.2f} ({b:.2f})" for a, b in zip(med, p10)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", help="bundled scenario names or TOML files")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a [controller] setting")  # fmt: skip
    ap.add_argument("--full", action="store_true", help="run to max_steps even after arrival")
    ap.add_argument("--apart", action="store_true", help="the cost of fields along two nearby wires")
    args = ap.parse_args(argv)
    if args.apart:
        apart_costs()
        return 0
    changes = _parse_set(args.set)
    for name in args.scenarios:
        s = load_scenario(name)
        if changes:
            s = s.with_changes(controller=changes)
        t0 = time.perf_counter()
        result = run(s, full=args.full)
        for line in result.lines():
            print(line)
        print(f"  wall time {time.perf_counter() - t0:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
