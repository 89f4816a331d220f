"""`twin shadow` with real processes on loopback: a device (a realtime twin that publishes the
commands it applied, or `twin rig` with a hidden drift), a controller and a shadow. A matched
device raises no drift alarm; a wire whose zeta_par changes by 20 % mid-run is named within 50
steps; twelve wires at 10 steps/s leave no backlog (the shadow's cost per State is printed)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from busutil import ENV, cli, start_twin, stop_all, wait_listening

from nanowire_core.bus import free_port, loopback_endpoint
from nanowire_core.scenario import load_scenario
from twin.recording.reader import read_recording

SENSING = {"position_noise_um": 0.5, "heading_noise_deg": 3.0, "latency_steps": 1, "dropout": 0.02}


def _scenario(tmp_path: Path, steps: int) -> Path:
    sc = load_scenario("paper-two-stage-3-k800").with_changes(
        name="shadowed", run={"noise": True, "seed": 3, "max_steps": steps, "mode": "realtime"}, sensing=SENSING)  # fmt: skip
    path = tmp_path / "scenario.toml"
    path.write_text(sc.to_toml())
    return path


def _twelve_wires(tmp_path: Path, steps: int) -> Path:
    """paper-mpc-6's wires and six more beside them, 20 um away."""
    sc = load_scenario("paper-mpc-6")
    wires = [dict(w) for w in sc.to_dict()["wires"]]
    more = []
    for w in wires:
        m = dict(w)
        for key in ("y_um", "target_y_um"):
            m[key] = w[key] + 20.0 if w[key] < 250.0 else w[key] - 20.0
        more.append(m)
    sc = sc.with_changes(name="twelve", wires=wires + more, sensing=SENSING,
                         run={"noise": True, "seed": 5, "max_steps": steps, "mode": "realtime"})  # fmt: skip
    path = tmp_path / "twelve.toml"
    path.write_text(sc.to_toml())
    return path


def start_shadow(endpoint: str, device: str, record: Path, *args: str) -> subprocess.Popen:
    """A shadow that follows device once it has said so (subscribed), before any controller starts."""
    proc = subprocess.Popen(cli("shadow", "--follow", device, "--connect", endpoint, "--once", "--json",
                                "--record", str(record), "--device-timeout", "60", *args),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
    said = []
    while len(said) < 3 and not any(f"follows {device}" in line for line in said):
        said.append(proc.stderr.readline())  # the live view's address may come first
    if not any(f"follows {device}" in line for line in said):
        proc.kill()
        raise AssertionError("".join(said) + proc.stderr.read())
    return proc


def start_controller(name: str, endpoint: str, device: str) -> subprocess.Popen:
    return subprocess.Popen(cli("controller", "--controller", name, "--connect", endpoint, "--twin-id", device,
                                "--once"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip


def _summary(proc: subprocess.Popen, timeout_s: float = 240.0) -> dict:
    out, err = proc.communicate(timeout=timeout_s)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def _drift_events(record: Path) -> list[dict]:
    return [e for e in read_recording(record).events("shadow0") if e["kind"] == "drift"]


def test_a_matched_twin_followed_over_the_bus_raises_no_alarm(tmp_path):
    record = tmp_path / "shadow.mcap"
    twin, endpoint = start_twin(str(_scenario(tmp_path, 150)), "--publish-applied", "--controller", "two-stage")
    shadow = start_shadow(endpoint, "twin0", record)
    controller = start_controller("two-stage", endpoint, "twin0")
    try:
        summary = _summary(shadow)
        twin.communicate(timeout=60)
    finally:
        stop_all(twin, shadow, controller)
    assert summary["states"] == 151 and summary["predicted"] >= 146, summary
    assert summary["drift_alarms"] == 0 and summary["dropped"] == 0, summary
    topics = read_recording(record).topics()
    for key in ("nanowire/twin0/state", "nanowire/twin0/command", "nanowire/shadow0/shadow/prediction",
                "nanowire/shadow0/shadow/residual", "nanowire/shadow0/shadow/estimate"):  # fmt: skip
        assert topics.get(key, 0) >= 140, (key, topics)
    assert not _drift_events(record)


def start_rig(scenario: Path, truth: Path, *args: str) -> tuple[subprocess.Popen, str]:
    port = free_port()
    endpoint = loopback_endpoint(port)
    proc = subprocess.Popen(cli("rig", str(scenario), "--truth", str(truth), "--listen", endpoint, "--json", *args),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
    wait_listening(port, proc)
    return proc, endpoint


@pytest.mark.parametrize("drift", [False, True], ids=["matched", "drifted"])
def test_a_rig_whose_wire_drifts_mid_run_is_named_within_50_steps(tmp_path, drift):
    truth = tmp_path / "truth.toml"
    truth.write_text("[[wires]]\n[[wires]]\n[[wires]]\n"
                     + ("[[drift]]\nstep = 100\nwire = 0\nzeta_par_factor = 1.2\n" if drift else ""))  # fmt: skip
    record = tmp_path / "shadow.mcap"
    rig, endpoint = start_rig(_scenario(tmp_path, 200), truth, "--controller", "two-stage")
    shadow = start_shadow(endpoint, "rig0", record)
    controller = start_controller("two-stage", endpoint, "rig0")
    try:
        summary = _summary(shadow)
        rig.communicate(timeout=60)
    finally:
        stop_all(rig, shadow, controller)
    events = _drift_events(record)
    if not drift:
        assert summary["drift_alarms"] == 0 and not events, events
        return
    assert events, summary
    assert events[0]["detail"]["wire"] == 0 and 100 < events[0]["step"] <= 150, events
    assert {e["detail"]["wire"] for e in events} == {0}, events
    # twin info names the drift; twin plot draws the shadow's recording
    info = subprocess.run(cli("info", str(record)), capture_output=True, text=True, env=ENV, check=True).stdout
    assert f"step {events[0]['step']}: wire 0" in info, info
    plot = subprocess.run(cli("plot", str(record)), capture_output=True, text=True, env=ENV, check=True).stdout
    assert record.with_suffix(".png").stat().st_size > 10_000, plot


def test_twelve_wires_at_10_steps_per_second_leave_no_backlog(tmp_path):
    record = tmp_path / "shadow.mcap"
    twin, endpoint = start_twin(str(_twelve_wires(tmp_path, 150)), "--publish-applied", "--controller", "zero")
    shadow = start_shadow(endpoint, "twin0", record)
    controller = start_controller("zero", endpoint, "twin0")
    try:
        summary = _summary(shadow)
        twin.communicate(timeout=60)
    finally:
        stop_all(twin, shadow, controller)
    print(f"shadow of 12 wires: per State wall {summary['cost_ms']}, CPU {summary['cpu_ms']}, "
          f"largest backlog {summary['backlog_max']} samples")  # fmt: skip
    assert summary["states"] == 151 and summary["predicted"] >= 146, summary
    # the shadow's own work per State fits in a step of 100 ms with room to spare (its wall time
    # and backlog are what a loaded machine leaves of it: printed, not asserted)
    assert summary["cpu_ms"]["median"] < 50.0, summary
    assert summary["drift_alarms"] == 0 and summary["dropped"] == 0, summary


def test_a_shadow_follows_a_rig_in_secure_mode_with_its_own_credentials(tmp_path):
    secure = tmp_path / "secure"
    port = free_port()
    subprocess.run(cli("secure", "init", str(secure), "--device", "rig0", "--controller", "two-stage",
                       "--shadow", "shadow0", "--listen", loopback_endpoint(port)),
                   check=True, capture_output=True, env=ENV)  # fmt: skip
    truth = tmp_path / "truth.toml"
    truth.write_text("[[wires]]\n[[wires]]\n[[wires]]\n")
    rig = subprocess.Popen(cli("rig", str(_scenario(tmp_path, 40)), "--truth", str(truth), "--secure", str(secure),
                               "--controller", "two-stage", "--json"),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
    wait_listening(port, rig)
    shadow = subprocess.Popen(cli("shadow", "--follow", "rig0", "--secure", str(secure), "--once", "--json"),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
    line = shadow.stderr.readline()
    assert "follows rig0" in line, line + shadow.stderr.read()
    controller = subprocess.Popen(cli("controller", "--controller", "two-stage", "--twin-id", "rig0", "--secure",
                                      str(secure), "--once"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                  text=True, env=ENV)  # fmt: skip
    try:
        summary = _summary(shadow)
        rig.communicate(timeout=60)
    finally:
        stop_all(rig, shadow, controller)
    assert summary["states"] == 41 and summary["predicted"] >= 36 and summary["drift_alarms"] == 0, summary


def test_a_rig_30_percent_off_its_nominal_alarms_until_the_shadow_predicts_with_its_calibration(tmp_path):
    """Two shadows follow one rig whose wires are 30 % off the scenario it tells: the one that
    predicts with that nominal scenario names every wire, the one given the calibrated scenario
    (--scenario) none, and its one-second-ahead predictions are the better ones."""
    scenario = _scenario(tmp_path, 150)
    nominal = load_scenario(str(scenario))
    wires = [dict(w) for w in nominal.to_dict()["wires"]]
    factors = ((1.3, 0.7, 1.3), (0.7, 1.3, 0.7), (1.3, 1.3, 0.7))
    truth = tmp_path / "truth.toml"
    truth.write_text("".join(f"[[wires]]\nzeta_par_V = {w['zeta_par_V'] * a}\nzeta_perp_V = {w['zeta_perp_V'] * b}\n"
                             f"epsilon = {w['epsilon'] * c}\n" for w, (a, b, c) in zip(wires, factors)))  # fmt: skip
    for w, (a, b, c) in zip(wires, factors):
        w.update(zeta_par_V=w["zeta_par_V"] * a, zeta_perp_V=w["zeta_perp_V"] * b, epsilon=w["epsilon"] * c)
    calibrated = tmp_path / "calibrated.toml"
    calibrated.write_text(nominal.with_changes(name="calibrated", wires=wires).to_toml())
    rig, endpoint = start_rig(scenario, truth, "--controller", "two-stage")
    records = {"nominal": tmp_path / "nominal.mcap", "calibrated": tmp_path / "calibrated.mcap"}
    shadows = {"nominal": start_shadow(endpoint, "rig0", records["nominal"]),
               "calibrated": start_shadow(endpoint, "rig0", records["calibrated"], "--shadow-id", "shadow1",
                                          "--scenario", str(calibrated))}  # fmt: skip
    controller = start_controller("two-stage", endpoint, "rig0")
    try:
        summaries = {k: _summary(p) for k, p in shadows.items()}
        rig.communicate(timeout=60)
    finally:
        stop_all(rig, controller, *shadows.values())
    assert {e["detail"]["wire"] for e in _drift_events(records["nominal"])} == {0, 1, 2}, summaries["nominal"]
    assert summaries["calibrated"]["drift_alarms"] == 0, summaries["calibrated"]
    error = {}
    for name, shadow_id in (("nominal", "shadow0"), ("calibrated", "shadow1")):
        res = [m for _, m in read_recording(records[name]).messages[f"nanowire/{shadow_id}/shadow/residual"]
               if m["horizon"] == 10 and m["model"] == "nominal"]  # fmt: skip
        error[name] = np.median(np.hypot([m["dx_m"] for m in res], [m["dy_m"] for m in res]), axis=0)
    assert np.all(error["calibrated"] < error["nominal"]), error


def test_the_live_view_shows_the_predicted_wires_beside_the_measured_ones(tmp_path):
    from test_foxglove import FoxgloveClient

    port = free_port()
    twin, endpoint = start_twin(str(_scenario(tmp_path, 150)), "--publish-applied", "--controller", "two-stage")
    shadow = start_shadow(endpoint, "twin0", tmp_path / "shadow.mcap", "--foxglove", str(port))
    controller = start_controller("two-stage", endpoint, "twin0")
    scene, prediction = "nanowire/twin0/scene", "nanowire/shadow0/shadow/prediction"

    def ghosts_and_wires(got) -> bool:
        ids = {e["id"] for t, _, m in got if t == scene for e in m.get("entities", [])}
        return {"predicted_wires", "wires"} <= ids

    try:
        with FoxgloveClient(port) as viewer:
            viewer.advertised({scene, prediction})
            viewer.subscribe({scene, prediction, "nanowire/shadow0/shadow/residual"})
            got = viewer.messages(ghosts_and_wires)
        _summary(shadow)
    finally:
        stop_all(twin, shadow, controller)
    ghosts = next(e for t, _, m in got if t == scene for e in m["entities"] if e["id"] == "predicted_wires")
    assert len(ghosts["cubes"]) == 3 and all(c["color"]["a"] < 0.5 for c in ghosts["cubes"])
