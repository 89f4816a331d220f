"""Run a scenario with the FMU and a controller in one process, no bus."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from controller_service import registry
from controller_service.base import Controller, Observation
from nanowire_core.messages import check_voltages
from twin.camera import camera_for
from twin.plant import open_plant
from twin.progress import RunProgress
from twin.summary import RunSummary, all_within, position_errors_um


@dataclass
class RunResult:
    summary: RunSummary
    states: np.ndarray  # (steps + 1, 3n): x, y, theta after each step, row 0 the start
    voltages: np.ndarray  # (steps, rows*cols) applied
    rejected: list[tuple[int, str]]  # (step, reason) of commands that were not applied
    timed_out: bool = False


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
) -> RunResult:
    """Step plant and controller until every wire is within tolerance at one step, or max_steps.

    A command the twin would refuse (wrong length, non-finite, beyond u_bound) is not applied: the
    step runs with safe voltages (all zero) and the reason is kept, as on the bus. With
    stop_on_success False the run goes on to max_steps (an open-loop plan's error at its end).
    With time_limit_s the run stops after that much wall time, the reset included
    (``RunResult.timed_out``). ``on_step(k, t_s, outputs, u)`` sees the plant's outputs before
    each step (and u None after the last); ``on_command(k, outputs, command)`` sees each command
    as the controller returned it, before it is checked. With a ``[sensing]`` camera the
    controller sees measured poses; the hooks and ``states`` see the plant's.
    """
    t_start = time.perf_counter()
    ctrl = registry.create(controller or scenario.controller["name"]) if not isinstance(controller, Controller) else controller
    ctrl.reset(scenario)
    timed_out = False
    m = scenario.n_electrodes
    limit = scenario.run.max_steps if max_steps is None else max_steps
    targets = scenario.targets_m()
    dt, tol = scenario.run.dt_s, scenario.run.tolerance_um
    states = [scenario.initial_state()]
    voltages, solve_times, rejected = [], [], []
    safe = np.zeros(m)
    camera = camera_for(scenario)  # controllers see its measurements; states keep the truth
    t0 = time.perf_counter()
    k = 0
    bar = RunProgress(scenario, limit, progress)
    try:
        with open_plant(scenario, fmu_path) as plant:
            out = plant.outputs
            while True:
                errors = position_errors_um(out[0], out[1], targets)
                success = all_within(errors, tol)
                if (success and stop_on_success) or k >= limit:
                    break
                if time_limit_s is not None and time.perf_counter() - t_start > time_limit_s:
                    timed_out = True
                    break
                if camera is None:
                    obs = Observation(k, plant.time, out[0].copy(), out[1].copy(), out[2].copy())
                else:
                    seen, detected = camera.measure(out)
                    obs = Observation(k, plant.time, seen[0], seen[1], seen[2], detected)
                cmd = ctrl.step(obs)
                if on_command is not None:
                    on_command(k, out, cmd)
                solve_times.append(cmd.diagnostics.solve_time_s)
                reason = check_voltages(cmd.u_V, m, scenario.device.u_bound_V)
                u = safe if reason else np.asarray(cmd.u_V, dtype=float)
                if reason:
                    rejected.append((k, reason))
                if on_step is not None:
                    on_step(k, plant.time, out, u)
                out = plant.step(u, dt, cmd.ac_scale)
                voltages.append(u.copy())
                states.append(plant.state())
                k += 1
                bar.update(k, out[0], out[1])
            sim_time = plant.time
            if on_step is not None:
                on_step(k, plant.time, out, None)
    finally:
        bar.close(k)

    summary = RunSummary.build(
        scenario.name, ctrl.name, k, success, errors, sim_time, time.perf_counter() - t0, solve_times
    )
    return RunResult(summary, np.array(states), np.array(voltages).reshape(-1, m), rejected, timed_out)
