"""False drift alarms on a matched rig: random family cases (12 wires on a 4 x 4 array by default;
camera 0.5 um / 3 degrees, one step late, 2 % lost; Brownian motion), each driven for 5,000 steps
by the excitation controller (seeded random voltages at a fraction of the bound, so the wires keep
moving), the plant and camera run in process as the rig's run core steps them, and every State and
applied command handed to a shadow (``twin.shadow.Shadow``, the drift test of ``twin shadow``) in
the order the bus carries them. The shadow's model is the plant's own parameters: any alarm is a
false one. Besides the alarms, how often each statistic passes lenient thresholds (tail
probabilities 1e-2 and 1e-3 per window) against how often it should: a test whose null
distribution is right passes them at those rates.

Usage: python bench/drift_false_alarms.py [--runs 10] [--steps 5000] [--wires 12] [--seed 0]
       [--amplitude 0.5] [--jobs 1]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from nanowire_core.messages import decode_command, decode_state  # noqa: E402
from nanowire_core.scenario import Scenario  # noqa: E402
from twin.calibration.plan import excitation_plan  # noqa: E402
from twin.drift import STATISTICS  # noqa: E402
from twin.inprocess import run_in_process  # noqa: E402
from twin.shadow import Shadow  # noqa: E402
from twin.sweep import Family, family_scenario  # noqa: E402

CAMERA = {"position_noise_um": 0.5, "heading_noise_deg": 3.0, "latency_steps": 1, "dropout": 0.02}
LENIENT = (1e-2, 1e-3)  # tail probabilities per window whose passing rates are counted
DEVICE = "rig0"


class _Feed:
    """A run's recording sink that hands the States and applied commands to the shadow as they come."""

    def __init__(self, shadow: Shadow) -> None:
        self.shadow = shadow
        self.events: list[bytes] = []
        self.state_key, self.command_key = f"nanowire/{DEVICE}/state", f"nanowire/{DEVICE}/command"

    def write_raw(self, topic: str, payload: bytes, log_time_ns=None) -> None:
        if topic == self.state_key:
            out = self.shadow.state(decode_state(payload))
        elif topic == self.command_key:
            c = decode_command(payload)
            out = self.shadow.command(c.step, c.u_V, c.ac_scale)
        else:
            return
        self.events += [p for k, p in out if k.endswith("/events")]


def _tail_thresholds(test) -> dict[str, dict[float, float]]:
    """Each statistic's threshold at the lenient tail probabilities, as the test builds its own."""
    from scipy import stats

    out = {}
    for name in STATISTICS:
        t = {}
        for p in LENIENT:
            if name == "gain":
                t[p] = float(stats.chi2.isf(p, 1))
            elif name == "bias":
                t[p] = float(stats.chi2.isf(p, 2))
            else:
                t[p] = float(test.spread_scale * stats.chi2.isf(p, test.spread_dof))
        out[name] = t
    return out


def run_case(index: int, steps: int, wires: int, seed: int, amplitude: float, rows: int, cols: int) -> dict:
    fam = Family("drift-false-alarms", rows=rows, cols=cols, wires=(wires, wires), noise=True, sensing=CAMERA,
                 max_steps=steps)  # fmt: skip
    matched = Scenario.from_dict(family_scenario(fam, index, seed))
    plan = Scenario.from_dict(excitation_plan(matched, steps, amplitude=amplitude))
    shadow = Shadow(plan, "shadow0", DEVICE, horizon=1, estimator=None)
    tails = _tail_thresholds(shadow.drift.wires[0])
    passed = {name: dict.fromkeys(LENIENT, 0) for name in STATISTICS}
    worst = dict.fromkeys(STATISTICS, 0.0)
    verdicts = 0
    add = shadow.drift.add

    def counting_add(*args, **kwargs):
        nonlocal verdicts
        out = add(*args, **kwargs)
        for v in out:
            verdicts += 1
            for name in STATISTICS:
                worst[name] = max(worst[name], v.values[name] / v.thresholds[name])
                for p in LENIENT:
                    passed[name][p] += v.values[name] > tails[name][p]
        return out

    shadow.drift.add = counting_add
    feed = _Feed(shadow)
    t0 = time.perf_counter()
    try:
        result = run_in_process(plan, record=feed, stop_on_success=False, keys=_keys())
    finally:
        shadow.close()
    return {"case": index, "wires": plan.n_wires, "steps": result.summary.steps, "alarms": shadow.stats.alarms,
            "events": [e.decode() for e in feed.events], "predicted": shadow.stats.predicted,
            "skipped": shadow.stats.skipped, "verdicts": verdicts, "passed": passed, "worst": worst,
            "collisions": result.collisions, "wall_s": time.perf_counter() - t0,
            "travel_um": float(1e6 * np.median(np.abs(np.diff(result.states[:, :2 * plan.n_wires], axis=0)).sum(0)))}  # fmt: skip


def _keys():
    from nanowire_core.bus import Keys

    return Keys(DEVICE)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--wires", type=int, default=12)
    ap.add_argument("--rows", type=int, default=4)
    ap.add_argument("--cols", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--amplitude", type=float, default=0.5, help="the excitation's fraction of the voltage bound")
    ap.add_argument("--jobs", type=int, default=1, help="cases run side by side (processes)")
    a = ap.parse_args()
    args = [(i, a.steps, a.wires, a.seed, a.amplitude, a.rows, a.cols) for i in range(a.runs)]
    rows = []
    with ProcessPoolExecutor(a.jobs) as pool:
        for r in pool.map(run_case, *zip(*args)):
            rows.append(r)  # each case as it ends: a long bench says what it has so far
            print(f"case {r['case']}: {r['alarms']} alarms in {r['steps']} steps, {r['verdicts']} wire windows, "
                  f"worst statistic/threshold {max(r['worst'].values()):.3f}", file=sys.stderr, flush=True)
    print(f"{platform.node()} {platform.machine()}: {a.runs} matched runs of {a.steps} steps, "
          f"{a.wires} wires on {a.rows} x {a.cols}, excitation at {a.amplitude:g} of the bound, seed {a.seed}")  # fmt: skip
    print(f"{'case':>4} {'wires':>5} {'steps':>5} {'verdicts':>8} {'alarms':>6} {'travel um':>9} "
          + " ".join(f"{'max ' + k + '/thr':>15}" for k in STATISTICS) + f" {'wall s':>7}")  # fmt: skip
    for r in rows:
        print(f"{r['case']:>4} {r['wires']:>5} {r['steps']:>5} {r['verdicts']:>8} {r['alarms']:>6} "
              f"{r['travel_um']:>9.0f} " + " ".join(f"{r['worst'][k]:>15.3f}" for k in STATISTICS)
              + f" {r['wall_s']:>7.0f}")  # fmt: skip
        for e in r["events"]:
            print(f"     alarm: {e}")
    total = sum(r["verdicts"] for r in rows)
    print(f"alarms: {sum(r['alarms'] for r in rows)} in {sum(r['steps'] for r in rows)} steps "
          f"({total} wire windows tested); runs without an alarm: {sum(r['alarms'] == 0 for r in rows)} of {len(rows)}")
    for k in STATISTICS:
        print(f"{k:<7} " + ", ".join(
            f"passed its {p:g} threshold in {sum(r['passed'][k][p] for r in rows) / max(total, 1):.2e} of windows"
            for p in LENIENT))  # fmt: skip


if __name__ == "__main__":
    main()
