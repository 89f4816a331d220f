"""Estimators, the observer, the camera and [sensing]: unit tests of the logic, then closed loops
with the plant FMU in process and a run across processes on the bus."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from busutil import ENV, cli, summary_of
from controller_service import registry
from controller_service.base import Observation
from controller_service.estimation import ESTIMATED, NoEstimator, Observer, RLSEstimator, wire_step_function
from controller_service.nominal import NominalModel
from nanowire_core.messages import MessageRejected, decode_diagnostics, decode_state, encode_json, encode_state
from nanowire_core.scenario import Scenario, ScenarioError, load_scenario
from twin.camera import Camera
from twin.inprocess import run_in_process
from twin.recording import read_recording
from twin.sweep import Family, family_scenario

SENSING = {"position_noise_um": 0.5, "heading_noise_deg": 3.0, "latency_steps": 1, "dropout": 0.02}


def _truth(sc: Scenario) -> np.ndarray:
    return np.vstack([sc.wire_values(k) for k in ("zeta_par_V", "zeta_perp_V", "epsilon", "kappa")])


def _mismatched(index: int, mismatch: float, wires=(3, 3), controller=None, **changes) -> Scenario:
    fam = Family(name="est", rows=2, cols=3, wires=wires, mismatch=mismatch, noise=True, max_steps=4000)
    d = family_scenario(fam, index, 21)
    d["controller"] = controller or {"name": "mpc", "estimator": "rls"}
    d.update(changes)
    return Scenario.from_dict(d)


# ---- the registry and settings ----


def test_estimators_are_registered_and_unknown_ones_named():
    assert {"none", "rls"} <= set(registry.available_estimators())
    assert isinstance(registry.create_estimator("rls"), RLSEstimator)
    with pytest.raises(ValueError, match="controller.estimator: unknown estimator 'kalmann'.*rls"):
        registry.check_estimator("kalmann")
    sc = load_scenario("paper-mpc-4").with_changes(controller={"estimator": "nope"})
    with pytest.raises(ValueError, match="controller.estimator"):
        registry.controller_class("mpc").check_settings(sc)
    ts = load_scenario("paper-two-stage-3-k800").with_changes(controller={"estimator": 3})
    with pytest.raises(ValueError, match="controller.estimator"):
        registry.controller_class("two-stage").check_settings(ts)


# ---- rls on the model's own steps (pure logic) ----


def test_rls_recovers_parameters_from_the_models_own_steps():
    """Steps made by the model with known parameters 40 % off nominal: the estimates find them."""
    sc = load_scenario("paper-mpc-4")
    model = NominalModel(sc)
    n = model.n_wires
    rng = np.random.default_rng(3)
    true = np.vstack([getattr(model, k) for k in ESTIMATED]) * rng.uniform(0.6, 1.4, (4, model.n_wires))
    est = RLSEstimator()
    est.reset(model, sc.with_changes(run={"noise": False}), sc.sensing or _exact())
    step = wire_step_function(model, 4)
    pose = np.column_stack([sc.targets_m(), np.zeros(n)])
    start = np.abs(est.estimate().values / true - 1).max()
    for _ in range(300):
        fields = rng.normal(0.0, 3e4, (n, 2))  # V/m: along and across every wire in turn
        nxt = np.asarray(step(pose.T, fields.T, true, 1.0)[0]).T
        nxt[:, :2] += rng.normal(0.0, 2e-9, (n, 2))  # a little noise: an exact fit is no test
        est.learn(pose, nxt, fields, 1.0, np.ones(n, dtype=bool))
        pose = nxt
    got = est.estimate()
    assert start > 0.2
    assert np.abs(got.values / true - 1).max() < 0.01, got.values / true
    assert got.updates >= 290 and np.all(got.std > 0) and np.all(got.std < 0.05 * np.abs(true))


def _exact():
    from nanowire_core.scenario import Sensing

    return Sensing()


def test_rls_skips_wires_not_seen_and_residuals_beyond_the_gate():
    sc = load_scenario("paper-mpc-4")
    model = NominalModel(sc)
    est = RLSEstimator()
    est.reset(model, sc, _exact())
    before = est.estimate()
    pose = np.column_stack([sc.targets_m(), np.zeros(4)])
    far = pose + np.array([1e-3, 0.0, 0.0])  # a millimetre in one step: no wire moves so
    est.learn(pose, far, np.full((4, 2), 1e4), 1.0, np.ones(4, dtype=bool))
    est.learn(pose, pose, np.full((4, 2), 1e4), 1.0, np.zeros(4, dtype=bool))
    assert np.array_equal(est.estimate().values, before.values) and est.estimate().updates == 0
    bad = pose.copy()
    bad[0, 0] = np.nan  # wire 1 not measured; the others stood still in the field: that is data
    est.learn(bad, pose, np.full((4, 2), 1e4), 1.0, np.ones(4, dtype=bool))
    after = est.estimate()
    assert np.array_equal(after.values[:, 0], before.values[:, 0])
    assert np.all(after.values[0, 1:] < before.values[0, 1:])


# ---- the observer ----


def test_observer_without_estimator_or_camera_passes_observations_through():
    sc = load_scenario("paper-mpc-4")
    obs = Observation(0, 0.0, np.zeros(4), np.zeros(4), np.zeros(4))
    ob = Observer(NominalModel(sc), sc, NoEstimator())
    assert not ob.active and ob.see(obs) is obs and ob.estimate() is None


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    poses=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=12, max_size=12),
    detected=st.one_of(st.none(), st.lists(st.booleans(), min_size=4, max_size=4)),
    step=st.integers(0, 10_000),
)
def test_observer_with_a_camera_never_raises_and_keeps_finite_poses(poses, detected, step):
    """Whatever a State holds (it passed the bus's checks, or not), the observer answers with
    poses a controller can use: finite wherever the camera's last good frame was."""
    sc = load_scenario("paper-mpc-4").with_changes(sensing=SENSING, controller={"estimator": "rls"})
    ob = _OBSERVER.get("o") or _OBSERVER.setdefault("o", Observer(NominalModel(sc), sc, RLSEstimator()))
    x0 = sc.initial_state()
    good = Observation(step, 0.1 * step, x0[:4], x0[4:8], x0[8:])
    ob.see(good)
    ob.commanded(step, np.full(6, 50.0), 1.0)
    p = np.asarray(poses).reshape(3, 4) * 1e-6
    got = ob.see(Observation(step + 1, 0.1 * step + 0.1, p[0], p[1], p[2],
                             None if detected is None else np.array(detected)))  # fmt: skip
    out = np.column_stack([got.x_m, got.y_m, got.theta_rad])
    assert out.shape == (4, 3)
    finite_in = np.all(np.isfinite(p.T), axis=1)
    assert np.all(np.isfinite(out[~finite_in])), "a wire with no usable measurement keeps its prediction"
    assert np.all(np.isfinite(ob.parameters()))


_OBSERVER: dict = {}


def test_observer_leaves_malformed_observations_to_the_controller():
    sc = load_scenario("paper-mpc-4").with_changes(sensing=SENSING)
    ob = Observer(NominalModel(sc), sc, RLSEstimator())
    for bad in (Observation(1, 0.1, np.zeros(3), np.zeros(4), np.zeros(4)),
                Observation(1, 0.1, np.zeros(4), np.zeros(4), np.zeros(4), np.array([True, False])),
                Observation(1, 0.1, np.zeros(4), np.zeros(4), ["a", "b", "c", "d"])):  # fmt: skip
        assert ob.see(bad) is bad


# ---- the camera and [sensing] ----


def test_camera_noise_latency_and_dropouts():
    sc = load_scenario("paper-mpc-4").with_changes(sensing=SENSING, run={"seed": 4})
    cam = Camera(sc)
    frames = [np.vstack([np.full(4, 1e-4 + 1e-6 * k), np.full(4, 2e-4), np.full(4, 0.1 * k), np.ones((2, 4))])
              for k in range(4000)]  # fmt: skip
    seen, det = zip(*(cam.measure(f) for f in frames))
    seen, det = np.array(seen), np.array(det)
    assert det[0].all()
    # latency: frame k shows step k - 1 (the first frame itself)
    fresh = det[1:] & det[:-1]  # detected twice in a row: a new measurement, not a held one
    dx = (seen[1:, 0] - np.array([f[0] for f in frames[:-1]]))[fresh]
    dth = (seen[1:, 2] - np.array([f[2] for f in frames[:-1]]))[fresh]
    assert abs(np.std(dx) / 0.5e-6 - 1) < 0.05 and abs(np.mean(dx)) < 0.05e-6
    assert abs(np.std(dth) / math.radians(3.0) - 1) < 0.05
    assert np.array_equal(seen[:, 3:], np.array(frames)[:, 3:]), "the field rows pass unchanged"
    rate = 1 - det[1:].mean()
    assert 0.015 < rate < 0.025
    held = ~det[1:]
    assert np.array_equal(seen[1:, :3][np.broadcast_to(held[:, None, :], seen[1:, :3].shape)],
                          seen[:-1, :3][np.broadcast_to(held[:, None, :], seen[1:, :3].shape)])  # fmt: skip
    again = Camera(sc)
    assert np.array_equal(np.array([again.measure(f)[0] for f in frames[:50]]), seen[:50]), "seeded"


@pytest.mark.parametrize("bad, key", [
    ({"position_noise_um": -1.0}, "sensing.position_noise_um"),
    ({"heading_noise_deg": 120.0}, "sensing.heading_noise_deg"),
    ({"latency_steps": 1.5}, "sensing.latency_steps"),
    ({"dropout": 1.0}, "sensing.dropout"),
    ({"blur": 1.0}, "sensing"),
])  # fmt: skip
def test_sensing_table_is_checked(bad, key):
    with pytest.raises(ScenarioError, match=key.replace(".", r"\.")):
        load_scenario("paper-mpc-4").with_changes(sensing=bad)


def test_sensing_round_trips_and_absent_means_exact():
    sc = load_scenario("paper-mpc-4")
    assert sc.sensing is None and "sensing" not in sc.to_dict()
    with_cam = sc.with_changes(sensing=SENSING)
    assert Scenario.from_dict(with_cam.to_dict()) == with_cam
    import tomllib

    assert Scenario.from_dict(tomllib.loads(with_cam.to_toml())).sensing == with_cam.sensing


def test_state_and_diagnostics_messages_carry_detections_and_estimates():
    out = np.vstack([np.arange(3.0), np.ones(3), np.zeros(3), np.ones((2, 3))])
    s = decode_state(encode_state(3, 0.3, out, np.array([True, False, True])), 3)
    assert s.detected.tolist() == [True, False, True]
    assert decode_state(encode_state(3, 0.3, out), 3).detected is None
    assert b"detected" not in encode_state(3, 0.3, out), "a State without a camera is as before"
    raw = json.loads(encode_state(3, 0.3, out, np.array([True, False, True])))
    with pytest.raises(MessageRejected, match="detected"):
        decode_state(json.dumps({**raw, "detected": [True]}).encode(), 3)
    sc = load_scenario("paper-mpc-4")
    est = RLSEstimator()
    est.reset(NominalModel(sc), sc, _exact())
    diag = {"controller": "mpc", "step": 1, "solve_time_s": 0.01, "estimate": est.estimate().to_message()}
    assert decode_diagnostics(encode_json(diag)).step == 1
    with pytest.raises(MessageRejected):
        decode_diagnostics(encode_json({**diag, "estimate": {**diag["estimate"], "zeta_par": "high"}}))


# ---- closed loops with the plant FMU ----


def test_mpc_with_rls_learns_the_wires_and_arrives_despite_50_percent_mismatch():
    sc = _mismatched(0, 0.5)
    truth = _truth(sc)
    nominal = np.vstack([sc.wire_values(k, nominal=True) for k in ("zeta_par_V", "zeta_perp_V", "epsilon", "kappa")])
    at: dict[int, np.ndarray] = {}

    def on_command(k, out, cmd):
        e = cmd.diagnostics.extra.get("estimate")
        if e is not None and k <= 300:
            at[k] = np.array([e[name] for name in ESTIMATED])

    r = run_in_process(sc, on_command=on_command)
    assert np.abs(nominal[:3] / truth[:3] - 1).max() > 0.3  # the model was far off
    assert np.array_equal(at[0], nominal)
    last = max(at)  # step 300, or the last step if the wires arrive sooner
    assert last >= 200, f"the run ended after {last} steps: too few to judge the learning"
    err300 = np.abs(at[last] / truth - 1)
    assert err300[[0, 2]].max() < 0.05, err300  # zeta_par and epsilon within 5 % after <= 300 steps
    assert err300[1].max() < 0.10, err300
    assert r.summary.success, r.summary


@pytest.mark.parametrize("draws", [range(0, 3), range(3, 6)], ids=["draws 0-2", "draws 3-5"])
def test_two_stage_closed_loop_with_rls_arrives_where_open_loop_does_not(draws):
    """The first six draws of a family with zeta and epsilon 30 % off, in two halves (each a
    worker's): open loop, none arrives; re-planned with the estimates, most of each half do (so
    four of the six), and each ends nearer its targets."""
    ctrl = {"name": "two-stage", "k": 2500}
    open_loop = [run_in_process(_mismatched(i, 0.3, (2, 2), ctrl)).summary for i in draws]
    closed = [run_in_process(_mismatched(i, 0.3, (2, 2), {**ctrl, "estimator": "rls"})).summary for i in draws]
    assert not any(r.success for r in open_loop), open_loop
    assert sum(r.success for r in closed) > len(draws) / 2, closed
    assert all(c.max_final_error_um < o.max_final_error_um for c, o in zip(closed, open_loop)), (closed, open_loop)


def test_mpc_copes_with_camera_noise_latency_and_dropouts():
    sc = _mismatched(1, 0.0, (3, 3), {"name": "mpc"}, sensing=SENSING)
    seen = []

    def on_command(k, out, cmd):
        seen.append(k)

    r = run_in_process(sc, on_command=on_command)
    assert r.summary.success, r.summary
    final = r.states[-1]
    n = sc.n_wires
    err = np.hypot(final[:n] - sc.targets_m()[:, 0], final[n:2 * n] - sc.targets_m()[:, 1]) * 1e6
    assert np.all(err <= sc.run.tolerance_um), "success is judged on the plant's truth"


# ---- across processes ----


def test_bus_run_with_camera_records_truth_and_estimates(tmp_path):
    sc = load_scenario("one-wire").with_changes(
        name="one-wire-camera", run={"noise": True, "seed": 3, "max_steps": 400}, sensing=SENSING,
        controller={"estimator": "rls"})  # fmt: skip
    path = tmp_path / "cam.toml"
    path.write_text(sc.to_toml())
    rec = tmp_path / "cam.mcap"
    proc = subprocess.run(cli("run", str(path), "--record", str(rec), "--json"),
                          capture_output=True, text=True, timeout=300, env=ENV)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    summary = summary_of(proc.stdout)
    r = read_recording(rec)
    states = {s["step"]: s for s in r.states()}
    truths = {s["step"]: s for s in r.truths()}
    assert set(states) == set(truths) and len(states) == summary["steps"] + 1
    later = [k for k in states if k > 5]
    # a State is the camera's view of the step before (latency 1): noisy, never the truth itself
    dev = np.array([states[k]["x_m"][0] - truths[k - 1]["x_m"][0] for k in later if states[k]["detected"][0]])
    assert 0.3e-6 < np.std(dev) < 0.7e-6
    diags = [d for d in r.diagnostics() if "estimate" in d]
    assert len(diags) >= summary["steps"] - 2
    assert diags[-1]["estimate"]["updates"] > 0
    res = subprocess.run(cli("replay", str(rec), "--resimulate", "--json"), capture_output=True, text=True,
                         env=ENV, timeout=120)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["identical"] is True
    from twin.plot import load_run, plot_recording

    run = load_run(rec)
    assert run.measured and np.allclose(run.x[:, 0], [t["x_m"][0] * 1e6 for t in sorted(truths.values(),
                                                                                       key=lambda t: t["step"])])
    assert run.estimates.shape == (len(diags), 4, 1) and np.all(run.estimate_std >= 0)
    assert plot_recording(rec, tmp_path / "cam.png").stat().st_size > 10_000
    # the estimates panel draws the diagnostics' own estimates, over the scenario's true values
    from twin.plot import figure

    fig = figure(run)
    assert len(fig.axes) >= 6, "a third row for the estimates"
    truth = sc.plant_parameters()
    ordered = sorted(diags, key=lambda d: d["step"])
    for ax, names in zip(fig.axes[4:6], (ESTIMATED[:2], ESTIMATED[2:])):
        lines = [line for line in ax.get_lines() if len(line.get_xdata()) == len(ordered)]
        assert len(lines) == 2, "one curve per estimated parameter of the one wire"
        for line, name in zip(lines, names):
            assert np.array_equal(line.get_xdata(), [d["step"] for d in ordered])
            want = [d["estimate"][name][0] / truth[name][0] for d in ordered]
            assert np.allclose(line.get_ydata(), want), name


def test_the_scene_of_a_camera_run_shows_the_plants_poses():
    from nanowire_core.bus import Keys
    from twin.outputs import RunOutputs

    class Collect:
        def __init__(self):
            self.got = []

        def write_raw(self, topic, payload, t_ns=None, publish_ns=None):
            self.got.append((topic, json.loads(payload)))

    sc = load_scenario("paper-mpc-4").with_changes(sensing=SENSING)
    keys = Keys()
    sink = Collect()
    out = RunOutputs(sc, keys, [sink], truth=True)
    true = np.vstack([np.full(4, 1e-4), np.full(4, 2e-4), np.zeros(4), np.zeros((2, 4))])
    seen = true.copy()
    seen[0] += 5e-6
    out.write_raw(keys.truth, encode_state(0, 0.0, true))
    out.write_raw(keys.state, encode_state(0, 0.0, seen, np.ones(4, dtype=bool)))
    errors = [m for t, m in sink.got if t == keys.errors]
    assert len(errors) == 1, "one errors message per step, from the truth"
    want = np.hypot(1e-4 - sc.targets_m()[:, 0], 2e-4 - sc.targets_m()[:, 1]) * 1e6
    assert np.allclose(errors[0]["error_um"], want, atol=1e-3)


def test_rls_keeps_the_sign_of_negative_parameters():
    """A negative zeta (a negatively charged wire) or epsilon (the other sense of rotation) is
    learnt within its own range, not clipped to the other sign."""
    sc = load_scenario("paper-mpc-4")
    sc = sc.with_changes(wires=[{**dataclasses.asdict(w), "zeta_par_V": -w.zeta_par_V, "epsilon": -w.epsilon}
                                for w in sc.wires])  # fmt: skip
    model = NominalModel(sc)
    est = RLSEstimator()
    est.reset(model, sc, _exact())
    true = np.vstack([getattr(model, k) for k in ESTIMATED]) * 1.3
    step = wire_step_function(model, 4)
    rng = np.random.default_rng(2)
    pose = np.column_stack([sc.targets_m(), np.zeros(4)])
    for _ in range(200):
        fields = rng.normal(0.0, 3e4, (4, 2))
        nxt = np.asarray(step(pose.T, fields.T, true, 1.0)[0]).T
        nxt[:, :2] += rng.normal(0.0, 2e-9, (4, 2))
        est.learn(pose, nxt, fields, 1.0, np.ones(4, dtype=bool))
        pose = nxt
    got = est.estimate().values
    assert np.all(got[0] < 0) and np.all(got[2] < 0)
    assert np.abs(got / true - 1).max() < 0.02
