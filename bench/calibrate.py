"""Calibration on random families nobody picked: for each case, the excitation plan of a family
scenario (the truth 30 % off the nominal; camera 0.5 um / 3 degrees, one step late, 2 % lost) is
run in process and recorded, then calibrated from the recording; prints each wire's relative error
of zeta_par and epsilon and whether the standard errors cover the truth (within 2 of them).
Usage: python bench/calibrate.py [--cases 10] [--steps 300] [--seed 0] [--hold 3] [--amplitude 1]
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from nanowire_core.scenario import Scenario  # noqa: E402
from twin.calibration.plan import excitation_plan  # noqa: E402
from twin.calibration.report import calibrate  # noqa: E402
from twin.inprocess import run_in_process  # noqa: E402
from twin.recording import Recorder  # noqa: E402
from twin.sweep import Family, family_scenario  # noqa: E402

CAMERA = {"position_noise_um": 0.5, "heading_noise_deg": 3.0, "latency_steps": 1, "dropout": 0.02}
FAMILY = Family("calibrate", mismatch=0.3, noise=True, sensing=CAMERA)
KEYS = {"zeta_par": "zeta_par_V", "zeta_perp": "zeta_perp_V", "epsilon": "epsilon", "kappa": "kappa"}
COVER_SIGMA = 2.0  # a standard error covers the truth when the error is within this many of it


def calibrate_case(index: int, steps: int, seed: int, folder: Path, family: Family = FAMILY, **plan) -> list[dict]:
    """One case: a row per wire with the relative error, std error and cover of each parameter
    (``plan``: excitation_plan's settings)."""
    truth = family_scenario(family, index, seed)
    plan = Scenario.from_dict(excitation_plan(Scenario.from_dict(truth), steps, **plan))
    path = folder / f"case-{index}.mcap"
    with Recorder(path, plan.to_dict(), metadata={"command": "bench"}) as rec:
        run_in_process(plan, record=rec, stop_on_success=False)
    cal = calibrate(path)
    rows = []
    for w, wire in enumerate(truth["wires"]):
        row = {"case": index, "wire": w}
        for name, key in KEYS.items():
            r = cal.row(name, w)
            row[name] = (r.estimate - wire.get(key, 1.0)) / wire.get(key, 1.0)
            row[f"{name}_cover"] = abs(r.estimate - wire.get(key, 1.0)) <= COVER_SIGMA * r.std
            row[f"{name}_known"] = r.identifiable
        rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=10)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hold", type=int, default=3, help="the excitation's hold_steps")
    ap.add_argument("--amplitude", type=float, default=1.0, help="the excitation's amplitude")
    ap.add_argument("--heading-noise", type=float, default=CAMERA["heading_noise_deg"], help="the camera's, degrees")
    ap.add_argument("--position-noise", type=float, default=CAMERA["position_noise_um"], help="the camera's, um")
    a = ap.parse_args()
    camera = {**CAMERA, "heading_noise_deg": a.heading_noise, "position_noise_um": a.position_noise}
    family = Family(FAMILY.name, mismatch=FAMILY.mismatch, noise=FAMILY.noise, sensing=camera)
    with tempfile.TemporaryDirectory() as tmp:
        rows = [r for i in range(a.cases) for r in calibrate_case(
            i, a.steps, a.seed, Path(tmp), family, hold_steps=a.hold, amplitude=a.amplitude)]  # fmt: skip
    print(f"{platform.node()} {platform.machine()}: {a.cases} cases, {len(rows)} wires, {a.steps} steps each; "
          f"camera {a.position_noise:g} um / {a.heading_noise:g} degrees")  # fmt: skip
    print(f"{'case':>4} {'wire':>4} " + " ".join(f"{k + ' %':>12}" for k in KEYS))
    for r in rows:
        print(f"{r['case']:>4} {r['wire']:>4} " + " ".join(
            f"{100 * r[k]:>11.2f}{'' if r[k + '_cover'] else '*'}" for k in KEYS))  # fmt: skip
    print("(* : the standard error does not cover the truth)")
    for k in KEYS:
        err = np.abs([r[k] for r in rows])
        cover = np.mean([r[f"{k}_cover"] for r in rows])
        signed = np.median([r[k] for r in rows])
        print(f"{k:<10} max |error| {100 * err.max():5.2f} %, median {100 * np.median(err):5.2f} % "
              f"(signed {100 * signed:+5.2f} %), "
              f"within 3 %: {np.mean(err <= 0.03):4.0%}, covered ({COVER_SIGMA:g} std errors): {cover:4.0%}, "
              f"identified: {np.mean([r[f'{k}_known'] for r in rows]):4.0%}")  # fmt: skip


if __name__ == "__main__":
    main()
