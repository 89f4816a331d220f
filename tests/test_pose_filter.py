"""The shadow's estimate of the poses (twin.pose_filter, through twin.shadow with its plant FMU):
on a matched model it is far closer to the true poses than the camera's measurements are, the
K-step predictions the shadow publishes start from it, and on a model 30 % off the device it stays
on the measurements instead of lagging behind the wires."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from nanowire_core.messages import Prediction, decode_command, decode_state
from nanowire_core.scenario import load_scenario
from twin.inprocess import run_in_process
from twin.shadow import Shadow, SyncedPlant

CAMERA_SD = 0.5e-6
SENSING = {"position_noise_um": 0.5, "heading_noise_deg": 3.0, "latency_steps": 1, "dropout": 0.02}
DEVICE = "twin0"
STEPS = 100
SETTLED = 20  # steps the estimate takes to become better than one measurement


def _scenario():
    return load_scenario("paper-two-stage-3-k800").with_changes(
        run={"noise": True, "seed": 3, "max_steps": STEPS}, sensing=SENSING)  # fmt: skip


class _Sink:
    def __init__(self) -> None:
        self.messages: list[tuple[str, bytes]] = []

    def write_raw(self, topic: str, payload: bytes, log_time_ns=None) -> None:
        self.messages.append((topic, payload))


def _run(device) -> list[tuple[str, bytes]]:
    """The device run in process: what it put on the bus and recorded, in order."""
    sink = _Sink()
    run_in_process(device, record=sink, stop_on_success=False)
    return sink.messages


def _follow(messages: list[tuple[str, bytes]], told, lost: tuple[int, ...] = ()) -> dict:
    """The device's States (but those of the steps lost) and applied commands fed to a shadow
    told ``told``: the measured, true and estimated positions and the published predictions, by step."""
    shadow = Shadow(told, "shadow0", DEVICE, estimator=None)
    got: dict = {"measured": {}, "truth": {}, "commands": {}, "predictions": {}}
    try:
        for topic, payload in messages:
            kind = topic.rsplit("/", 1)[1]
            if kind in ("state", "truth"):
                s = decode_state(payload)
                if s.step in lost:
                    continue
                got["measured" if kind == "state" else "truth"][s.step] = np.column_stack([s.x_m, s.y_m, s.theta_rad])
            if kind == "state":
                out = shadow.state(decode_state(payload))
            elif kind == "command":
                c = decode_command(payload)
                got["commands"][c.step] = (np.asarray(c.u_V, dtype=float), float(c.ac_scale))
                out = shadow.command(c.step, c.u_V, c.ac_scale)
            else:
                continue
            for k, p in out:
                if k.endswith("/shadow/prediction"):
                    m = msgspec.json.decode(p, type=Prediction)
                    got["predictions"][m.step, m.horizon] = np.column_stack([m.x_m, m.y_m, m.theta_rad])
    finally:
        shadow.close()
    return got


def _rms_to_truth(got: dict, poses: dict) -> float:
    """RMS per position coordinate of poses {State step: (n, 3)} to the true poses they depict
    (one step late: the camera's latency), once the estimate has settled."""
    steps = [s for s in sorted(poses) if s >= SETTLED and s - 1 in got["truth"]]
    d = np.array([poses[s][:, :2] - got["truth"][s - 1][:, :2] for s in steps])
    return float(np.sqrt(np.mean(d**2)))


@pytest.fixture(scope="module")
def run():
    return _run(_scenario())


@pytest.fixture(scope="module")
def matched(run):
    return _follow(run, _scenario())


def test_on_a_matched_model_the_estimate_is_well_inside_the_cameras_noise(matched):
    estimates = {s: p for (s, h), p in matched["predictions"].items() if h == 0}
    assert len(estimates) >= STEPS - 5
    raw = _rms_to_truth(matched, matched["measured"])
    assert raw == pytest.approx(CAMERA_SD, rel=0.2)  # the camera as its model says, so the margin below means something
    assert _rms_to_truth(matched, estimates) < 0.5 * CAMERA_SD < raw


def test_the_published_k_step_predictions_start_from_the_estimate(matched):
    """Each 10-step prediction is the FMU started from the estimate published 10 steps before,
    bit for bit, through the commands applied since (the camera one step late: the command of
    step - 1); the one-step prediction, the drift test's, still starts from the measured pose."""
    sc = _scenario()
    pred, commands = matched["predictions"], matched["commands"]
    plant = SyncedPlant(sc)
    try:
        checked = 0
        for step in (30, 60, 90):
            through = [commands[k - 1] for k in range(step - 10, step)]
            published = pred[step, 10]
            np.testing.assert_array_equal(published, plant.predict(pred[step - 10, 0], through))
            assert np.max(np.abs(published - plant.predict(matched["measured"][step - 10], through))[:, :2]) > 1e-8
            np.testing.assert_array_equal(pred[step, 1], plant.predict(matched["measured"][step - 1], through[-1:]))
            checked += 1
        assert checked == 3
    finally:
        plant.close()


def test_on_a_model_30_percent_off_the_estimate_follows_the_measurements():
    """The device's wires 30 % more mobile than the shadow's model says: a filter that trusted the
    model would lag behind them by more than the camera's noise; the one that matches its model's
    error to its innovations stays closer to the truth than the measurements are (one that took
    the measurements as they are would be no closer)."""
    told = _scenario()
    wires = [dict(w) for w in told.to_dict()["wires"]]
    for w in wires:
        w["zeta_par_V"] *= 1.3
        w["zeta_perp_V"] *= 1.3
    got = _follow(_run(told.with_changes(wires=wires)), told)
    estimates = {s: p for (s, h), p in got["predictions"].items() if h == 0}
    assert _rms_to_truth(got, estimates) < 0.8 * _rms_to_truth(got, got["measured"])


def test_lost_states_are_bridged_by_the_model_not_a_fresh_start(run):
    """Two States lost: the estimate goes on from the one before them through the commands applied
    meanwhile, so the next is not the measurement taken as it is (a fresh start would be), and
    it stays as close to the truth as without the loss."""
    got = _follow(run, _scenario(), lost=(40, 41))
    estimates = {s: p for (s, h), p in got["predictions"].items() if h == 0}
    assert 40 not in estimates and 41 not in estimates and {39, 42, 43} <= set(estimates)
    assert np.all(np.abs(estimates[42] - got["measured"][42])[:, :2] > 0)
    assert _rms_to_truth(got, estimates) < 0.5 * CAMERA_SD
