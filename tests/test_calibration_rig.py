"""Calibrating a device: the excitation plan run by `twin rig` (a hidden truth, an amplifier a step
late) and the `excitation` controller over the bus, real processes on loopback; the rig's
recording holds only its nominal scenario, and the calibration finds the truth."""

from __future__ import annotations

import subprocess

from busutil import ENV, cli, wait_listening

from nanowire_core.bus import free_port, loopback_endpoint
from nanowire_core.scenario import load_scenario
from twin.calibration.report import calibrate
from twin.cli import main

TRUTH = """
[[wires]]
zeta_par_V = 0.26
epsilon = 1.3

[amplifier]
latency_steps = 1
"""


def test_a_rig_calibrated_from_its_own_recording(tmp_path, capsys):
    plan = tmp_path / "plan.toml"
    assert main(["calibrate", "--plan", "one-wire", "-o", str(plan), "--steps", "120"]) == 0
    truth = tmp_path / "truth.toml"
    truth.write_text(TRUTH)
    record = tmp_path / "rig.mcap"
    port = free_port()
    endpoint = loopback_endpoint(port)
    rig = subprocess.Popen(cli("rig", str(plan), "--truth", str(truth), "--listen", endpoint, "--record", str(record),
                               "--json"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
    ctrl = None
    try:
        wait_listening(port, rig)
        ctrl = subprocess.Popen(cli("controller", "--controller", "excitation", "--connect", endpoint, "--twin-id",
                                    "rig0", "--once"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                env=ENV)  # fmt: skip
        _, err = rig.communicate(timeout=180)
        assert rig.returncode == 0, err
    finally:
        for p in (rig, ctrl):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    nominal = load_scenario("one-wire")
    cal = calibrate(record)
    assert cal.scenario.wires[0].zeta_par_V == nominal.wires[0].zeta_par_V  # the recording never held the truth
    for name, value in (("zeta_par", 0.26), ("epsilon", 1.3), ("zeta_perp", nominal.wires[0].zeta_perp_V),
                        ("kappa", nominal.wires[0].kappa)):  # fmt: skip
        r = cal.row(name, 0)
        assert r.identifiable and abs(r.estimate - value) <= 0.03 * value, (name, r)
    assert abs(cal.row("zeta_par", 0).nominal - 0.26) > 0.05  # the fit moved far from where it started
