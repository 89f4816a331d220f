"""What the observer costs a controller per step: ``Observer.see`` plus ``commanded``, with the
rls estimator, with a camera's filter, with both, side by side on the same poses (median over
steps, microseconds). Usage: python bench/estimator_step.py [--steps N]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from controller_service.base import Observation  # noqa: E402
from controller_service.estimation import NoEstimator, Observer, RLSEstimator  # noqa: E402
from controller_service.nominal import NominalModel  # noqa: E402
from twin.sweep import Family, family_scenario  # noqa: E402
from nanowire_core.scenario import Scenario  # noqa: E402

CAMERA = {"position_noise_um": 0.5, "heading_noise_deg": 3.0, "latency_steps": 1, "dropout": 0.02}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=400)
    a = ap.parse_args()
    print(f"{platform.processor() or platform.machine()}, Python {platform.python_version()}")
    print("| array | wires | rls | camera filter | rls + camera filter |")
    print("|---|---|---|---|---|")
    for rows, cols, n in ((2, 3, 6), (3, 3, 18)):
        d = family_scenario(Family(name="bench", rows=rows, cols=cols, wires=(n, n)), 0, 1)
        base = Scenario.from_dict(d)
        cam = Scenario.from_dict({**d, "sensing": CAMERA})
        model = NominalModel(base)
        variants = {"rls": (base, RLSEstimator), "filter": (cam, NoEstimator), "both": (cam, RLSEstimator)}
        observers = {k: Observer(model, sc, cls()) for k, (sc, cls) in variants.items()}
        times = {k: [] for k in observers}
        rng = np.random.default_rng(0)
        x = base.initial_state()
        u = np.zeros(model.n_electrodes)
        for k in range(a.steps):
            x = x + np.concatenate([rng.normal(0, 1e-7, 2 * n), rng.normal(0.1, 0.01, n)])
            obs = Observation(k, 0.1 * k, x[:n], x[n:2 * n], x[2 * n:])
            u = rng.uniform(-200, 200, model.n_electrodes)
            for name, ob in observers.items():  # interleaved: the same machine state for each
                t0 = time.perf_counter()
                ob.see(obs)
                ob.commanded(k, u, 1.0)
                times[name].append(time.perf_counter() - t0)
        med = {k: 1e6 * float(np.median(v[10:])) for k, v in times.items()}
        print(f"| {rows} x {cols} | {n} | {med['rls']:.0f} | {med['filter']:.0f} | {med['both']:.0f} |")


if __name__ == "__main__":
    main()
