"""A scenario's run with the FMU and a controller in one process, no bus: the run core
(``twin.run``) driven by a loop that asks the controller for each step's command."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from controller_service import registry
from controller_service.base import Controller, Observation
from controller_service.diagnostics import checked_command, diagnostics_payload
from nanowire_core.bus import Keys
from nanowire_core.messages import MessageRejected, encode_command
from twin.plant import open_plant
from twin.progress import RunProgress
from twin.run import Run, Sink, reject_key
from twin.summary import RunSummary


@dataclass
class RunResult:
    summary: RunSummary
    states: np.ndarray  # (steps + 1, 3n): x, y, theta after each step, row 0 the start
    voltages: np.ndarray  # (steps, rows*cols) applied
    rejected: list[tuple[int, str]]  # (step, reason) of commands that were not applied
    timed_out: bool = False
    collisions: int = 0  # pairs of wires that came closer than the collision distance


def run_in_process(
    scenario,
    controller: str | Controller | None = None,
    progress: bool = False,
    fmu_path=None,
    max_steps: int | None = None,
    stop_on_success: bool = True,
    time_limit_s: float | None = None,
    on_step=None,
    on_command=None,
    record: Sink | None = None,
    keys: Keys | None = None,
) -> RunResult:
    """Step plant and controller until every wire is within tolerance at one step, or max_steps.

    A command the twin would refuse (wrong length, non-finite, beyond u_bound, ac_scale out of
    range) is not applied: the step runs with safe voltages (all zero), and the rejection is
    recorded and announced as on the bus. With stop_on_success False the run goes on to max_steps
    (an open-loop plan's error at its end). With time_limit_s the run stops after that much wall
    time, the reset included (``RunResult.timed_out``). ``record`` receives every message a bus
    run records (``twin.outputs.RunOutputs`` or a ``Recorder``), the controller's diagnostics
    included. ``on_step(k, t_s, outputs, u)`` sees the plant's outputs before each step (and u
    None after the last); ``on_command(k, outputs, command)`` sees each command as the controller
    returned it, before it is checked. With a ``[sensing]`` camera the controller sees measured
    poses; the hooks and ``states`` see the plant's.
    """
    t_start = time.perf_counter()
    ctrl = controller if isinstance(controller, Controller) else registry.create(controller or scenario.controller["name"])
    ctrl.reset(scenario)
    keys = keys or Keys()
    timed_out = False
    voltages, rejected = [], []
    t0 = time.perf_counter()
    with open_plant(scenario, fmu_path) as plant:
        run = Run(scenario, plant, keys, record=record, max_steps=max_steps, stop_on_success=stop_on_success)
        bar = RunProgress(scenario, run.max_steps, progress)
        states = [plant.state()]
        try:
            run.event("switch", active=ctrl.name, previous=None, reason="start")
            run.start()
            while not run.done:
                if time_limit_s is not None and time.perf_counter() - t_start > time_limit_s:
                    timed_out = True
                    break
                k, out = run.step, run.outputs
                cmd = ctrl.step(_observation(run))
                if on_command is not None:
                    on_command(k, out, cmd)
                run.diagnostics(ctrl.name, diagnostics_payload(ctrl.name, k, cmd) if record is not None else b"",
                                cmd.diagnostics.solve_time_s, True)  # fmt: skip
                u = _checked(run, keys, ctrl.name, k, cmd, rejected)
                if on_step is not None:
                    on_step(k, plant.time, out, np.zeros(run.n_electrodes) if u is None else u)
                if u is None:
                    run.apply_safe()
                else:
                    run.apply(u, cmd.ac_scale, ctrl.name)
                if run.error is None:
                    voltages.append(np.zeros(run.n_electrodes) if u is None else u.copy())
                    states.append(plant.state())
                run.housekeeping()
                bar.update(run.step, run.outputs[0], run.outputs[1])
            if on_step is not None:
                on_step(run.step, plant.time, run.outputs, None)
            summary = run.finish(ctrl.name, time.perf_counter() - t0, stopped=timed_out)
        finally:
            bar.close(run.step)
    return RunResult(summary, np.array(states), np.array(voltages).reshape(-1, run.n_electrodes), rejected, timed_out,
                     len(run.collided))  # fmt: skip


def _observation(run: Run) -> Observation:
    """What a controller on the bus would decode from the State just published."""
    seen = run.seen
    return Observation(run.step, run.t_s, seen[0].copy(), seen[1].copy(), seen[2].copy(), run.detected)


def _checked(run: Run, keys: Keys, name: str, k: int, cmd, rejected: list) -> np.ndarray | None:
    """The command's voltages if the twin would apply them, else None (rejected and recorded,
    with the payload a controller service would have sent)."""
    try:
        return np.asarray(checked_command(name, k, cmd, run.n_electrodes, run.scenario.device.u_bound_V).u_V)
    except MessageRejected as exc:
        rejected.append((k, str(exc)))
        try:
            raw = encode_command(name, k, np.ravel(cmd.u_V), cmd.ac_scale)
        except Exception:  # not even encodable: nothing of it to keep
            raw = b""
        run.reject(str(exc), reject_key(keys, "command", name), name, k, raw)
        return None
