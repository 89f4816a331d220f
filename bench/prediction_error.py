"""One-second-ahead prediction error of a shadow, uncalibrated and calibrated, against the camera's
measurements and against the rig's truth.

For each random family case (the rig's truth 30 % off the nominal; camera 0.5 um / 3 degrees, one
step late, 2 % lost; Brownian motion): the excitation plan (``twin calibrate --plan``, 300 steps)
is run in process on the truth and calibrated from its recording; then a held-out run on the truth
(``--held-out excitation``: the excitation controller with another seed, the wires moving at the
voltage bound; ``mpc``: the MPC, told the nominal scenario, steering to the targets) is fed, as the
bus carries it, to three shadows: told the nominal scenario (as the device tells it), the same one
learning online (its "estimated" predictions), and told the calibrated scenario. The shadow starts
its 10-step predictions from its estimate of the poses (``twin.pose_filter``); each shadow is also
replayed with them started from the measured pose instead, as it did before it had the estimate.
Each prediction of a measured State is compared with that State (what the shadow's residuals
hold: the camera's noise at the end is in it) and with the plant's true pose the State depicts (the
recording's ``truth``). The model's own error shows in another figure: the 10-step prediction
started from the true pose, against the true pose 10 steps on; the estimate's own, in the distance
of the estimate (and of the measurement) to the true pose. Per wire the median distance over the
run; the goal is a median of at most 2 um on every wire and at most a third of the uncalibrated
shadow's.

Usage: python bench/prediction_error.py [--cases 6] [--seed 0] [--held-out excitation,mpc] [--steps 300]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
from pathlib import Path

import msgspec
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from nanowire_core.bus import Keys  # noqa: E402
from nanowire_core.messages import Prediction, decode_command, decode_state  # noqa: E402
from nanowire_core.scenario import Scenario  # noqa: E402
from twin.calibration.plan import excitation_plan  # noqa: E402
from twin.calibration.report import calibrate, calibrated_scenario  # noqa: E402
from twin.inprocess import run_in_process  # noqa: E402
from twin.recording import Recorder  # noqa: E402
from twin.shadow import Shadow  # noqa: E402
from twin.sweep import Family, family_scenario  # noqa: E402

CAMERA = {"position_noise_um": 0.5, "heading_noise_deg": 3.0, "latency_steps": 1, "dropout": 0.02}
FAMILY = Family("calibrate", mismatch=0.3, noise=True, sensing=CAMERA)
TRUTH_KEYS = ("zeta_par_V", "zeta_perp_V", "epsilon", "kappa")
HORIZON = 10
DEVICE = "rig0"
HELD_OUT_SEED = 1000  # the held-out excitation's seed offset: other voltages than the plan's


def nominal_scenario(truth: dict) -> dict:
    """What the device tells: the truth's scenario with the nominal values in its wires."""
    wires = [dict(w) for w in truth["wires"]]
    for k, values in truth.get("nominal", {}).items():
        if k in TRUTH_KEYS:
            for w, v in zip(wires, values):
                w[k] = v
    return {**truth, "wires": wires, "nominal": {}}


class _Sink:
    def __init__(self) -> None:
        self.messages: list[tuple[str, bytes]] = []

    def write_raw(self, topic: str, payload: bytes, log_time_ns=None) -> None:
        self.messages.append((topic, payload))


def held_out_run(truth: dict, kind: str, steps: int) -> _Sink:
    sc = Scenario.from_dict(truth).with_changes(run={"max_steps": steps})
    if kind == "excitation":
        sc = Scenario.from_dict(excitation_plan(sc, steps, seed=sc.run.seed + HELD_OUT_SEED))
        stop = False
    else:
        sc = sc.with_changes(controller={**truth.get("controller", {}), "name": kind})
        stop = True
    sink = _Sink()
    run_in_process(sc, record=sink, stop_on_success=stop, keys=Keys(DEVICE))
    return sink


class MeasuredStart(Shadow):
    """The shadow with its K-step predictions started from the measured pose instead of its
    estimate: what it published before it had one."""

    def _estimate(self, j, model, wires):
        for k in (j, j + 1):
            self.estimates[model][k] = self.poses[k].poses
        return []


def follow(scenario: Scenario, sink: _Sink, estimator: str | None,
           shadow_type: type[Shadow] = Shadow) -> dict[tuple[str, int], dict[int, np.ndarray]]:  # fmt: skip
    """(model 'nominal' or 'estimated', horizon 0 or K) -> {State step: poses (n, 3)}: the
    shadow's estimates and its K-step predictions."""
    shadow = shadow_type(scenario, "shadow0", DEVICE, horizon=HORIZON, estimator=estimator)
    keys = Keys(DEVICE)
    out: dict[tuple[str, int], dict[int, np.ndarray]] = {(m, h): {} for m in ("nominal", "estimated")
                                                          for h in (0, HORIZON)}  # fmt: skip
    try:
        for topic, payload in sink.messages:
            if topic == keys.state:
                published = shadow.state(decode_state(payload))
            elif topic == keys.command:
                c = decode_command(payload)
                published = shadow.command(c.step, c.u_V, c.ac_scale)
            else:
                continue
            for k, p in published:
                if k.endswith("/shadow/prediction"):
                    m = msgspec.json.decode(p, type=Prediction)
                    if m.horizon in (0, HORIZON):
                        out[m.model, m.horizon][m.step] = np.column_stack([m.x_m, m.y_m, m.theta_rad])
    finally:
        shadow.close()
    return out


def _poses(sink: _Sink) -> tuple[dict, dict]:
    """{step: (measured (n, 2), detected (n,))} of the States and {step: true (n, 2)}."""
    keys = Keys(DEVICE)
    measured, truth = {}, {}
    for topic, payload in sink.messages:
        if topic in (keys.state, keys.truth):
            s = decode_state(payload)
            pose = np.column_stack([s.x_m, s.y_m])
            if topic == keys.state:
                measured[s.step] = (pose, np.ones(len(pose), bool) if s.detected is None else np.asarray(s.detected))
            else:
                truth[s.step] = pose
    return measured, truth


def errors(pred: dict[int, np.ndarray], sink: _Sink, latency: int, horizon: int = HORIZON) -> tuple[np.ndarray, np.ndarray]:
    """Per wire, the median distance (um) of the predictions to the measured poses and to the true
    ones, over the steps whose wire was detected at the prediction's start and end."""
    measured, truth = _poses(sink)
    to_measured, to_truth = [], []
    for step, p in sorted(pred.items()):
        if step not in measured or step - horizon not in measured or step - latency not in truth:
            continue
        pose, seen = measured[step]
        ok = seen & measured[step - horizon][1]
        d_m = np.where(ok, np.hypot(*(p[:, :2] - pose).T), np.nan)
        d_t = np.where(ok, np.hypot(*(p[:, :2] - truth[step - latency]).T), np.nan)
        to_measured.append(d_m)
        to_truth.append(d_t)
    return 1e6 * np.nanmedian(to_measured, axis=0), 1e6 * np.nanmedian(to_truth, axis=0)


def from_truth(scenario: Scenario, sink: _Sink) -> np.ndarray:
    """Per wire, the median distance (um) of the model's 10-step prediction started from the true
    pose to the true pose 10 steps on: the model's own error, without the camera's noise at the start."""
    from twin.shadow import SyncedPlant

    keys = Keys(DEVICE)
    truth, commands = {}, {}
    for topic, payload in sink.messages:
        if topic == keys.truth:
            s = decode_state(payload)
            truth[s.step] = np.column_stack([s.x_m, s.y_m, s.theta_rad])
        elif topic == keys.command:
            c = decode_command(payload)
            commands[c.step] = (np.asarray(c.u_V, dtype=float), float(c.ac_scale))
    plant = SyncedPlant(scenario)
    out = []
    try:
        for k in sorted(truth):
            steps = range(k, k + HORIZON)
            if k + HORIZON in truth and all(j in commands for j in steps):
                p = plant.predict(truth[k], [commands[j] for j in steps])
                out.append(np.hypot(*(p[:, :2] - truth[k + HORIZON][:, :2]).T))
    finally:
        plant.close()
    return 1e6 * np.median(out, axis=0)


def run_case(index: int, seed: int, folder: Path, held_out: list[str], steps: int) -> list[dict]:
    truth = family_scenario(FAMILY, index, seed)
    told = Scenario.from_dict(nominal_scenario(truth))
    plan = Scenario.from_dict(excitation_plan(told, 300))
    # the plan runs on the truth: the device's plant, the nominal told (as the rig records it)
    path = folder / f"plan-{index}.mcap"
    stepped = Scenario.from_dict({**excitation_plan(Scenario.from_dict(truth), 300), "nominal": {}})
    with Recorder(path, plan.to_dict(), metadata={"command": "bench"}) as rec:
        run_in_process(stepped, record=rec, stop_on_success=False)
    calibrated = Scenario.from_dict(calibrated_scenario(calibrate(path)))
    latency = CAMERA["latency_steps"]
    rows = []
    for kind in held_out:
        sink = held_out_run(truth, kind, steps)
        figures = {}
        for start, shadow_type in (("measured", MeasuredStart), ("estimate", Shadow)):
            nominal = follow(told, sink, "rls", shadow_type)
            cal = follow(calibrated, sink, None, shadow_type)
            for m, pred in (("uncalibrated", nominal["nominal", HORIZON]), ("online", nominal["estimated", HORIZON]),
                            ("calibrated", cal["nominal", HORIZON])):  # fmt: skip
                figures[f"{m}_{start}_measured"], figures[f"{m}_{start}_truth"] = errors(pred, sink, latency)
            if start == "estimate":
                for m, est in (("uncalibrated", nominal["nominal", 0]), ("online", nominal["estimated", 0]),
                               ("calibrated", cal["nominal", 0])):  # fmt: skip
                    figures[f"{m}_filtered"] = errors(est, sink, latency, horizon=0)[1]
                raw = {step: np.column_stack([p, np.zeros(len(p))]) for step, (p, _) in _poses(sink)[0].items()}
                figures["camera"] = errors(raw, sink, latency, horizon=0)[1]
        exact = {"uncalibrated": from_truth(told, sink), "calibrated": from_truth(calibrated, sink)}
        for w in range(told.n_wires):
            rows.append({"case": index, "wire": w, "run": kind, **{k: float(v[w]) for k, v in figures.items()},
                         **{f"{m}_exact": float(v[w]) for m, v in exact.items()}})  # fmt: skip
    return rows


AGAINST = {  # row: what the prediction starts from, against what
    "measured_measured": "the measured State, started from the measured pose",
    "measured_truth": "the true pose, started from the measured pose",
    "estimate_measured": "the measured State, started from the shadow's estimate (what the residuals hold)",
    "estimate_truth": "the true pose, started from the shadow's estimate",
    "exact": "the true pose, started from the true pose",
    "filtered": "the estimate itself (horizon 0), against the true pose",
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--held-out", default="excitation", help="comma-separated: excitation, mpc")
    ap.add_argument("--steps", type=int, default=300, help="the held-out run's steps at most")
    a = ap.parse_args()
    kinds = a.held_out.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        rows = [r for i in range(a.cases) for r in run_case(i, a.seed, Path(tmp), kinds, a.steps)]
    models = ("uncalibrated", "online", "calibrated")
    print(f"{platform.node()} {platform.machine()}: {a.cases} cases, seed {a.seed}; median {HORIZON}-step "
          "prediction error per wire (um), load average " + " ".join(f"{x:.1f}" for x in os.getloadavg()))  # fmt: skip
    print("(started from the measured pose, against the true pose / started from the estimate, against the true pose"
          " / the model's own: started from the true pose)")  # fmt: skip
    print(f"{'run':>10} {'case':>4} {'wire':>4} " + " ".join(f"{m:>26}" for m in models))
    for r in rows:
        print(f"{r['run']:>10} {r['case']:>4} {r['wire']:>4} " + " ".join(
            f"{r[m + '_measured_truth']:>8.2f} /{r[m + '_estimate_truth']:>6.2f} /{r.get(m + '_exact', float('nan')):>6.2f}"
            for m in models))  # fmt: skip
    for kind in kinds:
        mine = [r for r in rows if r["run"] == kind]
        print(f"{kind}: the camera's own error against the true pose, median over wires "
              f"{np.median([r['camera'] for r in mine]):.2f} um")  # fmt: skip
        for against, what in AGAINST.items():
            ms = models if against != "exact" else ("uncalibrated", "calibrated")
            med = {m: np.array([r[f"{m}_{against}"] for r in mine]) for m in ms}
            ratio = med["calibrated"] / med["uncalibrated"]
            print(f"{kind}, {what}: median over wires " + ", ".join(
                f"{m} {np.median(med[m]):.2f} um (max {np.max(med[m]):.2f})" for m in ms)
                + f"; calibrated / uncalibrated per wire: median {np.median(ratio):.2f}, max {np.max(ratio):.2f}, "
                f"at most 1/3 on {np.mean(ratio <= 1 / 3):.0%} of {len(mine)} wires")  # fmt: skip


if __name__ == "__main__":
    main()
