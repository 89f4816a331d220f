"""The run core: one scenario with one seed gives the same run in process, as a sweep case and over
the bus; a plant that fails ends the run at once; the arbiter decides without a bus."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from controller_service.base import Command, Controller, Observation
from busutil import finish, start_controller, start_twin, stop_all, summary_of
from nanowire_core.bus import Keys
from nanowire_core.scenario import dict_to_toml, load_scenario
from nanowire_core.messages import Switched
from twin.arbitration import Arbiter
from twin.camera import camera_for
from twin.inprocess import run_in_process
from twin.outputs import RunOutputs
from twin.recording import Recorder, read_recording
from twin.sweep import Case, ControllerSpec, run_case

STEPS = 60


def _scenario_dict() -> dict:
    """A noisy run seen through a camera (truth and measured poses differ), cut short."""
    d = load_scenario("paper-two-stage-3-k800").to_dict()
    d["name"] = "three-ways"
    d["run"] = {**d["run"], "noise": True, "seed": 7, "max_steps": STEPS}
    d["sensing"] = {"position_noise_um": 0.5, "heading_noise_deg": 3.0, "latency_steps": 1, "dropout": 0.05}
    return d


def _channels(path) -> tuple[dict, list, list, list, list]:
    r = read_recording(path)
    kinds = [e["kind"] for e in r.events()]
    return r.topics(), r.states(), r.truths(), r.commands(), kinds


def test_in_process_sweep_case_and_bus_give_the_same_run(tmp_path):
    d = _scenario_dict()
    path = tmp_path / "three-ways.toml"
    path.write_text(dict_to_toml(d))
    scenario = load_scenario(path)
    assert camera_for(scenario) is not None

    in_process = tmp_path / "in-process.mcap"
    with Recorder(in_process, scenario.to_dict(), metadata={"command": "test"}) as rec:
        result = run_in_process(scenario, "two-stage", record=RunOutputs(scenario, Keys(), [rec], truth=True))
    assert result.summary.steps == STEPS

    row = run_case(Case("case", "test", ControllerSpec("two-stage"), d), None, "", 300.0, str(tmp_path))
    assert row["error"] == "" and row["steps"] == STEPS, row

    bus = tmp_path / "bus.mcap"
    twin, endpoint = start_twin(str(path), record=bus)
    ctrl = start_controller("two-stage", endpoint)
    try:
        out, err = finish(twin, timeout_s=120)
        assert twin.returncode == 0, err
        assert summary_of(out)["steps"] == STEPS
    finally:
        stop_all(twin, ctrl)

    a, b, c = (_channels(p) for p in (in_process, tmp_path / "case.mcap", bus))
    for name, other in (("sweep case", b), ("bus", c)):
        assert set(other[0]) == set(a[0]), f"{name}: recorded channels differ"
        assert other[1] == a[1], f"{name}: states differ"
        assert other[2] == a[2], f"{name}: the plant's truth differs"
        assert other[3] == a[3], f"{name}: applied commands differ"
        assert other[4] == a[4], f"{name}: events differ"
    assert len(a[1]) == STEPS + 1 and len(a[3]) == STEPS
    # the camera's poses are not the plant's: the comparison above is of two different channels
    assert a[1][5]["x_m"] != a[2][5]["x_m"]
    # every channel counts the same messages; the scene alone is drawn at a frame rate of wall time,
    # and over the bus the last step's diagnostics may leave the controller after the run ended
    diagnostics = Keys().diagnostics("two-stage")
    counts = [{t: n for t, n in x[0].items() if t not in (Keys().scene, diagnostics)} for x in (a, b, c)]
    assert counts[0] == counts[1] == counts[2]
    assert a[0][diagnostics] == b[0][diagnostics] == STEPS and c[0][diagnostics] in (STEPS - 1, STEPS)


class _Constant(Controller):
    """10 V on every electrode: a field, so a wire in a fluid of no viscosity would be infinitely fast."""

    name = "constant"

    def reset(self, scenario) -> None:
        self._m = scenario.n_electrodes

    def step(self, observation: Observation) -> Command:
        return Command(np.full(self._m, 10.0))


def test_a_plant_that_fails_ends_the_run_at_once_with_an_error_summary(tmp_path):
    scenario = load_scenario("paper-mpc-4")
    # a viscosity no scenario file may hold (the scenario check refuses it): the FMU's step fails
    broken = dataclasses.replace(scenario, fluid=dataclasses.replace(scenario.fluid, viscosity_Pa_s=1e-300))
    rec_path = tmp_path / "failed.mcap"
    t0 = time.monotonic()
    with Recorder(rec_path, scenario.to_dict(), metadata={"command": "test"}) as rec:
        result = run_in_process(broken, _Constant(), record=rec)
    assert time.monotonic() - t0 < 60, "the run must end, not retry"
    s = result.summary
    assert s.error is not None and "plant failed at step 0" in s.error, s
    assert s.steps == 0 and not s.success
    assert "error" in s.to_dict()
    r = read_recording(rec_path)
    kinds = [e["kind"] for e in r.events()]
    assert kinds.count("error") == 1 and kinds[-1] == "finish", kinds
    (_, recorded), = r.messages[Keys().summary]
    assert recorded["error"] == s.error


def test_collisions_are_counted_once_per_pair_that_came_close():
    scenario = load_scenario("paper-mpc-4")
    result = run_in_process(scenario, "zero", max_steps=3)
    assert result.collisions == 0  # the starts are 10 um apart or more


# ---- the arbiter, pure logic ----


def test_the_start_takes_a_selection_then_the_first_preferred_then_with_failover_another():
    a = Arbiter(["a", "b"], failover=True)
    assert a.initial(timed_out=False).active is None
    a.seen("b", True)
    assert a.initial(timed_out=False).active is None, "b is not first: wait for a until the timeout"
    d = a.initial(timed_out=True)
    assert (d.active, d.kind, d.reason) == ("b", "switch", "start")
    a2 = Arbiter(["a", "b"])
    a2.seen("a", True), a2.seen("b", True)
    reply, _ = a2.select("b", "starting", 0)
    assert reply.ok and a2.selected == "b"
    assert a2.initial(timed_out=False).reason == "selected" and a2.active == "b"


def test_losing_the_active_one_fails_over_preferred_first_then_by_name():
    a = Arbiter(["x", "c"], failover=True)
    for n in ("x", "b", "c", "a"):
        a.seen(n, True)
    a.initial(timed_out=False)
    a.seen("x", False)
    lost, d = a.lose()
    assert lost == "x" and (d.active, d.previous, d.kind) == ("c", "x", "failover")
    a.seen("c", False)
    lost, d = a.lose()
    assert lost == "c" and d.active == "a"
    without = Arbiter(["x"], failover=False)
    without.seen("x", True), without.seen("y", True)
    without.initial(timed_out=False)
    lost, d = without.lose()
    assert lost == "x" and d.active is None and without.active is None, "no failover: nobody takes over"


def test_the_watchdog_keeps_a_silent_live_controller_unless_failover_has_another():
    a = Arbiter(["x"], failover=False)
    a.seen("x", True), a.seen("y", True)
    a.initial(timed_out=False)
    assert a.on_timeout() is False, "alive and alone in charge: a safe step, and it stays active"
    a.seen("x", False)
    assert a.on_timeout() is True, "gone: lost"
    f = Arbiter(["x"], failover=True)
    f.seen("x", True), f.seen("y", True)
    f.initial(timed_out=False)
    assert f.on_timeout() is True, "failover has another live controller"


def test_a_selection_of_a_dead_or_finished_controller_is_refused_with_the_reason():
    a = Arbiter(["x"])
    a.seen("x", True)
    reply, d = a.select("ghost", "running", 3)
    assert not reply.ok and "not alive (alive: x)" in reply.error and d.active is None
    reply, d = a.select("x", "finished", 3)
    assert not reply.ok and "finished" in reply.error
    a.seen("y", True)
    a.initial(timed_out=False)
    reply, d = a.select("y", "running", 9)
    assert reply == Switched(True, "y", "x", 9)
    assert (d.active, d.kind, d.reason) == ("y", "switch", "request")
