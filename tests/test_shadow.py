"""The shadow without the bus (twin.shadow): its FMU started from a measured pose is the FMU a
fresh start there gives, bit for bit; following a run it predicts the measured poses within the
camera's noise, raises no drift alarm when the device is the scenario's, names the wire whose
zeta_par is 20 % off, and learns that zeta_par."""

from __future__ import annotations

import json

import msgspec
import numpy as np
import pytest

from nanowire_core.messages import (
    Estimate,
    Prediction,
    Residual,
    ShadowEstimate,
    decode_command,
    decode_state,
)
from nanowire_core.scenario import load_scenario
from twin.inprocess import run_in_process
from twin.plant import PlantRunner, fmu_parameters
from twin.shadow import Shadow, SyncedPlant

SENSING = {"position_noise_um": 0.5, "heading_noise_deg": 3.0, "latency_steps": 1, "dropout": 0.02}
DEVICE = "twin0"


def _scenario(steps: int = 300):
    return load_scenario("paper-two-stage-3-k800").with_changes(
        run={"noise": True, "seed": 3, "max_steps": steps}, sensing=SENSING)  # fmt: skip


def test_a_synced_fmu_steps_as_a_fresh_fmu_started_at_that_pose():
    sc = _scenario()
    rng = np.random.default_rng(1)
    pose = np.column_stack([sc.initial_state()[:3] + 20e-6 * rng.standard_normal(3),
                            sc.initial_state()[3:6] + 20e-6 * rng.standard_normal(3),
                            rng.uniform(-3, 3, 3)])  # fmt: skip
    u = rng.uniform(-150, 150, sc.n_electrodes)
    synced = SyncedPlant(sc)
    fresh = PlantRunner(synced.runner.fmu_path)
    try:
        synced.predict(pose[::-1].copy(), [(-u, 1.0)] * 5)  # somewhere else first
        after_sync = synced.predict(pose, [(u, 0.8)])
        fresh.initialize(dict(fmu_parameters(sc), noise=False, x0=pose[:, 0], y0=pose[:, 1], theta0=pose[:, 2]))
        np.testing.assert_array_equal(fresh.state(), np.concatenate([pose[:, 0], pose[:, 1], pose[:, 2]]))
        fresh.step(u, sc.run.dt_s, 0.8)
        np.testing.assert_array_equal(after_sync, fresh.state().reshape(3, -1).T)
        assert not np.array_equal(after_sync, pose)
    finally:
        synced.close()
        fresh.close()


class _Sink:
    def __init__(self) -> None:
        self.messages: list[tuple[str, bytes]] = []

    def write_raw(self, topic: str, payload: bytes, log_time_ns=None) -> None:
        self.messages.append((topic, payload))


def _follow(device, shadow_scenario) -> tuple[Shadow, list[tuple[str, bytes]]]:
    """Run device in process and feed its States and applied commands to a shadow, in the order
    the bus carries them."""
    sink = _Sink()
    run_in_process(device, record=sink, stop_on_success=False)
    shadow = Shadow(shadow_scenario, "shadow0", DEVICE)
    out: list[tuple[str, bytes]] = []
    try:
        for topic, payload in sink.messages:
            if topic == f"nanowire/{DEVICE}/state":
                out += shadow.state(decode_state(payload))
            elif topic == f"nanowire/{DEVICE}/command":
                c = decode_command(payload)
                out += shadow.command(c.step, c.u_V, c.ac_scale)
    finally:
        shadow.close()
    return shadow, out


def _of(out, suffix: str, struct):
    return [msgspec.json.decode(p, type=struct) for k, p in out if k == f"nanowire/shadow0/{suffix}"]


@pytest.fixture(scope="module")
def matched():
    sc = _scenario()
    return _follow(sc, sc)


def test_a_matched_device_is_predicted_within_the_cameras_noise_and_raises_no_alarm(matched):
    shadow, out = matched
    assert shadow.stats.predicted == 299 and shadow.stats.skipped == 0
    assert not [k for k, _ in out if k.endswith("/events")]
    residuals = _of(out, "shadow/residual", Residual)
    assert {(r.horizon, r.model) for r in residuals} == {(1, "nominal"), (10, "nominal"), (1, "estimated"),
                                                        (10, "estimated")}  # fmt: skip
    one = np.array([[r.dx_m, r.dy_m] for r in residuals if (r.horizon, r.model) == (1, "nominal")])  # (k, 2, n)
    valid = np.array([r.valid for r in residuals if (r.horizon, r.model) == (1, "nominal")])
    rms = np.sqrt(np.mean(one.transpose(0, 2, 1)[valid] ** 2))
    # measured minus predicted: the camera's noise at both ends, 0.5 um each per coordinate
    assert 0.6e-6 < rms < 0.85e-6
    preds = _of(out, "shadow/prediction", Prediction)
    assert {p.horizon for p in preds} == {0, 1, 10}  # 0: the shadow's estimate of the poses
    assert min(p.step for p in preds if p.horizon == 1) == 2  # latency 1: step 1 to 2 is command 0


def test_a_wire_20_percent_faster_is_named_and_learnt():
    sc = _scenario()
    wires = [dict(w) for w in sc.to_dict()["wires"]]
    wires[1]["zeta_par_V"] *= 1.2
    _, out = _follow(sc.with_changes(wires=wires), sc)
    events = [json.loads(p) for k, p in out if k == "nanowire/shadow0/events"]
    assert events and {e["kind"] for e in events} == {"drift"}
    assert {e["detail"]["wire"] for e in events} == {1}, events
    assert events[0]["step"] <= 100, events[0]  # the window is full from step 51
    last = _of(out, "shadow/estimate", ShadowEstimate)[-1]
    assert isinstance(last.estimate, Estimate)
    assert last.estimate.zeta_par[1] == pytest.approx(wires[1]["zeta_par_V"], rel=0.05)
    assert last.estimate.zeta_par[0] == pytest.approx(wires[0]["zeta_par_V"], rel=0.05)


def test_the_shadows_predicted_wires_are_ghost_rods_in_the_scene(matched):
    """Foxglove: the K-step predictions drawn beside the measured wires, as scene entities that fit
    the recorded scene schema."""
    import jsonschema

    from nanowire_core.bus import Keys
    from twin.recording.schemas import SCHEMAS
    from twin.scene import SceneChannels

    _, out = matched
    sc = _scenario()
    channels = SceneChannels(sc, Keys(DEVICE), max_rate_hz=0, shadow=Keys("shadow0"), ghost_horizon=10)
    prediction = next(msgspec.json.decode(p) for k, p in out
                      if k == "nanowire/shadow0/shadow/prediction" and b'"horizon":10' in p)  # fmt: skip
    (topic, scene), = channels.derive("nanowire/shadow0/shadow/prediction", prediction, 1)
    assert topic == f"nanowire/{DEVICE}/scene"
    (ghosts,) = scene["entities"]
    assert ghosts["id"] == "predicted_wires" and len(ghosts["cubes"]) == sc.n_wires
    assert all(c["color"]["a"] < 0.5 for c in ghosts["cubes"])
    assert ghosts["cubes"][0]["pose"]["position"]["x"] == pytest.approx(prediction["x_m"][0] * 1e3)
    jsonschema.Draft202012Validator(SCHEMAS["scene"]).validate(scene)


def test_a_new_run_of_the_device_starts_the_shadow_afresh_and_a_repeated_state_changes_nothing():
    sc = _scenario(40)
    sink = _Sink()
    run_in_process(sc, record=sink, stop_on_success=False)
    stream = [(t, p) for t, p in sink.messages if t in (f"nanowire/{DEVICE}/state", f"nanowire/{DEVICE}/command")]
    shadow = Shadow(sc, "shadow0", DEVICE)
    try:
        outs = []
        for _ in range(2):  # the same run twice, each State put twice as a twin waiting for a controller does
            out = []
            for topic, payload in stream:
                for _ in range(2 if topic.endswith("/state") else 1):
                    if topic.endswith("/state"):
                        out += shadow.state(decode_state(payload))
                    else:
                        c = decode_command(payload)
                        out += shadow.command(c.step, c.u_V, c.ac_scale)
            outs.append(out)
        assert shadow.stats.restarts == 1 and shadow.stats.predicted == 2 * 39
        first, second = ([p for k, p in out if k.endswith("/prediction")] for out in outs)
        assert first == second  # a fresh start: the same predictions, the estimator's included
    finally:
        shadow.close()
