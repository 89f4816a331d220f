"""Calibration: the hidden parameters recovered from a recorded excitation run; a run that never
puts a field across the wires is reported as leaving zeta_perp unexcited; a recording that cannot
be calibrated from says why."""

from __future__ import annotations

import pytest

from controller_service.excitation import ExcitationController
from nanowire_core.scenario import Scenario, load_scenario
from twin.calibration.data import CalibrationError
from twin.calibration.plan import excitation_plan
from twin.calibration.report import calibrate, calibrated_scenario, format_table
from twin.cli import main
from twin.inprocess import run_in_process
from twin.recording import Recorder
from twin.sweep import Family, family_scenario

CAMERA = {"position_noise_um": 0.5, "heading_noise_deg": 3.0, "latency_steps": 1, "dropout": 0.02}


def _recorded(tmp_path, scenario: Scenario, name: str = "run.mcap"):
    path = tmp_path / name
    with Recorder(path, scenario.to_dict(), metadata={"command": "test"}) as rec:
        run_in_process(scenario, record=rec, stop_on_success=False)
    return path


def test_calibration_recovers_the_hidden_parameters_of_an_excitation_run(tmp_path):
    truth = family_scenario(Family("calibrate", mismatch=0.3, noise=True, sensing=CAMERA), 2, 0)
    plan = Scenario.from_dict(excitation_plan(Scenario.from_dict(truth), 300))
    assert plan.controller["name"] == "excitation"
    cal = calibrate(_recorded(tmp_path, plan))
    for w, wire in enumerate(truth["wires"]):
        for name, key in (("zeta_par", "zeta_par_V"), ("epsilon", "epsilon")):
            r = cal.row(name, w)
            assert r.identifiable, format_table(cal)
            assert abs(r.estimate - wire[key]) <= 0.03 * wire[key], (name, w, r, wire[key])
            assert abs(r.estimate - r.nominal) > 0.03 * wire[key] or abs(wire[key] - r.nominal) < 0.03 * wire[key]
            assert abs(r.estimate - wire[key]) <= 3 * r.std, (name, w, r, wire[key])
        assert cal.row("zeta_perp", w).identifiable and cal.row("kappa", w).identifiable
        # kappa out of the heading noise's bias: without it wire 0 was 2.7 % low, beyond two std errors
        kappa = cal.row("kappa", w)
        assert abs(kappa.estimate - wire["kappa"]) <= 2 * kappa.std, (w, kappa, wire["kappa"])
    assert cal.row("ac_power").identifiable
    written = Scenario.from_dict(calibrated_scenario(cal))
    assert written.nominal["zeta_par_V"] == tuple(round(cal.row("zeta_par", w).estimate, 6) for w in range(plan.n_wires))
    # the twin's plant (and a shadow's FMU) steps with [[wires]]: they carry the estimates too
    assert [w.epsilon for w in written.wires] == [round(cal.row("epsilon", w).estimate, 6) for w in range(plan.n_wires)]
    assert [(w.x_um, w.target_x_um) for w in written.wires] == [(w.x_um, w.target_x_um) for w in plan.wires]


def test_a_run_with_the_field_along_the_headings_leaves_zeta_perp_unexcited(tmp_path):
    d = load_scenario("paper-two-stage-3-k800").to_dict()
    d["run"] = {**d["run"], "noise": True, "seed": 3, "max_steps": 200}
    d["sensing"] = CAMERA
    cal = calibrate(_recorded(tmp_path, Scenario.from_dict(d)))
    n = len(d["wires"])
    for w in range(n):
        assert not cal.row("zeta_perp", w).identifiable
        assert "along the wire" in cal.row("zeta_perp", w).why
        assert cal.row("zeta_par", w).identifiable and cal.row("epsilon", w).identifiable
    assert not cal.row("ac_power").identifiable and "one value" in cal.row("ac_power").why
    text = format_table(cal)
    assert "zeta_perp of wire 0: the field was along the wire" in text
    written = calibrated_scenario(cal)
    kept = [w["zeta_perp_V"] for w in d["wires"]]  # not identified: the nominal value stays
    assert written["nominal"]["zeta_perp_V"] == kept and [w["zeta_perp_V"] for w in written["wires"]] == kept


def test_a_broken_recording_gives_a_clear_error(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a recording")
    with pytest.raises(CalibrationError, match="not an MCAP file"):
        calibrate(junk)
    # a run that never stepped: no applied command to learn from
    scenario = load_scenario("paper-mpc-4")
    empty = tmp_path / "empty.mcap"
    with Recorder(empty, scenario.to_dict(), metadata={"command": "test"}) as rec:
        rec.write("nanowire/twin0/events", {"kind": "start"})
    assert main(["calibrate", str(empty), "-o", str(tmp_path / "out.toml")]) == 2
    err = capsys.readouterr().err
    assert "cannot calibrate" in err and "0 State(s) and 0 applied command(s)" in err
    assert not (tmp_path / "out.toml").exists()
    assert main(["calibrate"]) == 2 and "give a recording" in capsys.readouterr().err


def test_the_plan_is_a_scenario_that_runs_the_excitation_controller(tmp_path, capsys):
    out = tmp_path / "plan.toml"
    assert main(["calibrate", "--plan", "paper-mpc-4", "-o", str(out), "--steps", "50"]) == 0
    plan = load_scenario(out)
    assert plan.controller["name"] == "excitation" and plan.run.max_steps == 50
    ctrl = ExcitationController()
    ctrl.reset(plan)
    u0, ac0 = ctrl.voltages(0)
    assert (abs(u0) == plan.device.u_bound_V).all() and ac0 == plan.controller["ac_scales"][0]
    assert (ctrl.voltages(1)[0] == u0).all()  # held
    assert len({ctrl.voltages(k)[1] for k in range(50)}) == len(plan.controller["ac_scales"])
    bad = Scenario.from_dict({**plan.to_dict(), "controller": {"name": "excitation", "hold_steps": 0}})
    with pytest.raises(ValueError, match="controller.hold_steps"):
        ExcitationController.check_settings(bad)
