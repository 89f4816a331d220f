"""`twin rig`: a stand-in device driven by unchanged controllers, with real processes on loopback."""

from __future__ import annotations

import json
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from busutil import ENV, cli, client_session, wait_listening

from nanowire_core.bus import free_port, loopback_endpoint
from nanowire_core.scenario import load_scenario
from twin.recording.reader import read_recording

NOMINAL = "one-wire"
TRUTH = """
[[wires]]
zeta_par_V = 0.26
epsilon = 1.3

[amplifier]
latency_steps = {latency}
{drift}
"""


def _truth(tmp_path: Path, name: str, latency: int = 0, drift: str = "") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(TRUTH.format(latency=latency, drift=drift))
    return path


def start_rig(truth: Path, *args: str, record: Path | None = None) -> tuple[subprocess.Popen, str]:
    port = free_port()
    endpoint = loopback_endpoint(port)
    cmd = cli("rig", NOMINAL, "--truth", str(truth), "--listen", endpoint, "--json", *args)
    cmd += ["--record", str(record)] if record else []
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    wait_listening(port, proc)
    return proc, endpoint


def start_controller(name: str, endpoint: str) -> subprocess.Popen:
    return subprocess.Popen(cli("controller", "--controller", name, "--connect", endpoint, "--twin-id", "rig0",
                                "--once"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip


def finish(proc: subprocess.Popen, timeout_s: float = 180.0) -> dict:
    out, err = proc.communicate(timeout=timeout_s)
    assert proc.returncode == 0, err
    return json.loads(out)


class Commands:
    """The commands on the rig's bus: what controllers sent, and what the rig applied."""

    def __init__(self, session: zenoh.Session) -> None:
        self.sent: list[dict] = []
        self.applied: list[dict] = []
        self._lock = threading.Lock()
        self._subs = [session.declare_subscriber("nanowire/rig0/command", self._on(self.applied)),
                      session.declare_subscriber("nanowire/rig0/command/*", self._on(self.sent))]  # fmt: skip

    def _on(self, into: list):
        def callback(sample) -> None:
            with self._lock:
                into.append(json.loads(sample.payload.to_bytes()))

        return callback


def test_an_unchanged_mpc_drives_the_rig_and_each_command_is_applied_a_step_late(tmp_path):
    record = tmp_path / "rig.mcap"
    rig, endpoint = start_rig(_truth(tmp_path, "truth", latency=1), "--max-steps", "60", record=record)
    with client_session(endpoint) as session:
        bus = Commands(session)
        controller = start_controller("mpc", endpoint)
        summary = finish(rig)
        controller.wait(timeout=30)
    assert summary["steps"] > 10
    applied = read_recording(record).commands()
    assert [(c["step"], c["u_V"]) for c in applied] == [(c["step"], c["u_V"]) for c in bus.applied]
    # the amplifier held zero volts for its one step of latency
    assert applied[0]["controller"] == "safe" and not any(applied[0]["u_V"])
    sent = {}
    for c in bus.sent:
        sent.setdefault(tuple(c["u_V"]), []).append(c["step"])
    driven = [c for c in applied if c["controller"] == "mpc"]
    assert len(driven) >= 0.8 * len(applied)
    # the command applied at step k was taken at step k - 1: answered for k - 1 (or for k - 2 when
    # the controller was late); a rig without latency would apply the answer for k itself
    taken = [[c["step"] - s for s in sent.get(tuple(c["u_V"]), ())] for c in driven]
    assert np.mean([any(lag in (1, 2) for lag in lags) for lags in taken]) >= 0.9
    assert np.mean([1 in lags for lags in taken]) >= 0.8


def _ask(session: zenoh.Session, key: str, timeout_s: float = 30.0) -> dict:
    """The first answer to key, asked again until the rig has declared it (after its FMU loads)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for reply in session.get(key, timeout=2.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
    raise AssertionError(f"no answer on {key} within {timeout_s:g} s")


def test_the_scenario_query_answers_the_nominal_not_the_truth(tmp_path):
    rig, endpoint = start_rig(_truth(tmp_path, "truth"), "--start-timeout", "30")
    try:
        with client_session(endpoint) as session:
            told = _ask(session, "nanowire/rig0/scenario")
    finally:
        rig.terminate()
        rig.communicate(timeout=30)
    nominal = load_scenario(NOMINAL)
    assert told["wires"] == nominal.to_dict()["wires"]
    assert told["wires"][0]["zeta_par_V"] == 0.2 and told["wires"][0]["epsilon"] == 1.0
    assert told["run"]["mode"] == "realtime"  # the device keeps its own clock


def test_a_drift_changes_the_motion_from_its_step_on(tmp_path):
    """The zero controller's commands are zero volts whatever the timing, so the two rigs' motion
    (the AC rotation, epsilon's) is the same step by step until the drift."""
    drift = "[[drift]]\nstep = 10\nwire = 0\nepsilon_factor = 1.5\n"
    runs = {}
    for name, text in (("matched", ""), ("drifted", drift)):
        record = tmp_path / f"{name}.mcap"
        rig, endpoint = start_rig(_truth(tmp_path, name, drift=text), "--max-steps", "20", "--controller", "zero",
                                  record=record)
        runs[name] = (rig, start_controller("zero", endpoint), record)
    theta = {}
    for name, (rig, controller, record) in runs.items():
        assert finish(rig)["steps"] == 20
        controller.wait(timeout=30)
        theta[name] = np.array([s["theta_rad"][0] for s in read_recording(record).states()])
    matched, drifted = theta["matched"], theta["drifted"]
    np.testing.assert_array_equal(drifted[:11], matched[:11])
    assert np.all(np.abs(drifted[11:] - matched[11:]) > 1e-6)
    # 1.5 times the AC rotation from step 10 on
    np.testing.assert_allclose(np.diff(drifted[10:]), 1.5 * np.diff(matched[10:]), rtol=1e-9)


def test_the_rig_measures_through_the_scenarios_camera(tmp_path):
    """States are the camera's (one step late, noisy); the recording keeps the plant's poses beside them."""
    nominal = load_scenario(NOMINAL).with_changes(sensing={"position_noise_um": 0.5, "heading_noise_deg": 3.0,
                                                           "latency_steps": 1, "dropout": 0.0})  # fmt: skip
    scenario = tmp_path / "camera.toml"
    scenario.write_text(nominal.to_toml())
    record = tmp_path / "camera.mcap"
    truth = _truth(tmp_path, "truth")
    port = free_port()
    rig = subprocess.Popen(cli("rig", str(scenario), "--truth", str(truth), "--listen", loopback_endpoint(port),
                               "--controller", "zero", "--max-steps", "15", "--record", str(record), "--json"),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
    wait_listening(port, rig)
    controller = start_controller("zero", loopback_endpoint(port))
    finish(rig)
    controller.wait(timeout=30)
    rec = read_recording(record)
    states, truths = rec.states(), rec.truths()
    assert len(states) == len(truths) == 16 and all(s["detected"] == [True] for s in states)
    seen = np.array([[s["x_m"][0], s["y_m"][0], s["theta_rad"][0]] for s in states])
    true = np.array([[t["x_m"][0], t["y_m"][0], t["theta_rad"][0]] for t in truths])
    assert 0 < np.abs(seen[:, :2] - true[:, :2]).max() < 5e-6  # 0.5 um noise
    # the heading turns 0.12 rad a step (the AC rotation): the pose of step k is the plant's at k - 1
    late, now = np.abs(seen[2:, 2] - true[1:-1, 2]).mean(), np.abs(seen[2:, 2] - true[2:, 2]).mean()
    assert late < 0.08 < now


@pytest.mark.parametrize("text,message", [
    ("[[wires]]\nzeta_par_V = 3.0\n", "wires[0].zeta_par_V: must be <= 1"),
    ("[[wires]]\nzeta = 0.2\n", "wires[0].zeta: unknown key"),
    ("[[wires]]\n[[wires]]\n", "has 1 wire(s), the truth 2 [[wires]] tables"),
    ("[[wires]]\n[amplifier]\nlatency_steps = -1\n", "amplifier.latency_steps: -1 is outside"),
    ("[[wires]]\n[[drift]]\nstep = 3\nwire = 1\nzeta_par_factor = 2.0\n", "drift[0].wire: 1 is outside 0..0"),
    ("[[wires]]\n[[drift]]\nstep = 3\nwire = 0\n", "drift[0]: names no parameter"),
    ("[[wires]\n", "not a TOML file"),
])  # fmt: skip
def test_a_bad_truth_file_is_refused_with_its_file_key_and_reason(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    proc = subprocess.run(cli("rig", NOMINAL, "--truth", str(path)), check=False, capture_output=True, text=True, env=ENV,
                          timeout=60)
    assert proc.returncode == 2
    assert f"error: {path}: " in proc.stderr and message in proc.stderr
