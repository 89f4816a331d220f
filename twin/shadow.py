"""A shadow of a device: its own plant FMU kept on the device's measured poses, predicting them.

The shadow is fed the device's States (measured poses, which wires were detected) and the commands
the device applied, in any order, and answers with the messages it publishes under its own id:

- each measured step j + 1 updates its estimate of the wires' poses (``twin.pose_filter``: the
  camera's measurement fused with the FMU's prediction from the estimate at j), published as a
  prediction of horizon 0; with an estimator, a second estimate over its online estimates.
- before each measured step j + 1 it predicts it twice with the scenario's parameters: from the
  poses measured at j through the command applied then (one step), and from its estimate of the
  poses K steps before through the K commands applied since (K steps: the camera's noise at the
  start is most of what a good model gets wrong in a second); with an estimator, once more each
  with its online estimates. A camera's latency L is taken into account: the poses measured at j
  are the device's at j - L, so the step from j to j + 1 is the command of j - L.
- once j + 1 is measured, the residuals (measured minus predicted) of each prediction; the
  one-step residuals of the scenario's model, from the measured pose, go into the drift test
  (``twin.drift``: its noise model is the camera's at both ends), whose alarm is a ``drift``
  event naming the wire, and into the estimator (``rls``, the controllers' own,
  ``controller_service.estimation``), whose estimate goes out after every measured step.

Every prediction starts the FMU afresh from a pose the FMI way (``SyncedPlant``): reset,
the start pose set as the parameters x0, y0, theta0 in initialisation mode (with the estimated
wire parameters, when predicting with them), initialisation left again. The FMU's Brownian noise
is off: a prediction is the model's expected motion; the noise is the drift test's noise model.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controller_service.base import Observation
from nanowire_core.bus import Keys
from nanowire_core.messages import (
    Estimate,
    Event,
    Prediction,
    Residual,
    ShadowEstimate,
    StateMessage,
    encode_json,
)
from twin.drift import ALPHA, WINDOW, DriftTest
from twin.plant import PlantRunner, fmu_parameters
from twin.pose_filter import PoseFilter, wrap

DEFAULT_HORIZON = 10  # one second at 10 steps/s
STALL_STEPS = 3  # a step still unpredicted this many measured steps later is skipped (a State or command lost)
ESTIMATED_FMU = ("zeta_par", "zeta_perp", "epsilon", "kappa")  # controller_service.estimation.ESTIMATED's FMU names


class SyncedPlant:
    """The scenario's plant FMU, without Brownian noise, started from any poses and stepped."""

    def __init__(self, scenario, fmu_path: str | Path | None = None) -> None:
        from plant_fmu.build import cached_fmu

        self.parameters = dict(fmu_parameters(scenario), noise=False)
        self.runner = PlantRunner(fmu_path or cached_fmu(scenario.structure), instance_name=f"{scenario.name}-shadow")
        self.n_wires = scenario.n_wires
        self.dt = scenario.run.dt_s

    def sync(self, poses: np.ndarray, wires: dict | None = None) -> None:
        """Start from poses (n, 3) [x, y, theta]: FMI reset, the start pose (and any wire
        parameters, FMU names to (n,) values) set in initialisation mode, initialised again."""
        p = dict(self.parameters, x0=poses[:, 0], y0=poses[:, 1], theta0=poses[:, 2], **(wires or {}))
        if self.runner.initialized:
            self.runner.reset()
        self.runner.initialize(p)

    def predict(self, poses: np.ndarray, commands: list[tuple[np.ndarray, float]],
                wires: dict | None = None) -> np.ndarray:  # fmt: skip
        """The poses (n, 3) after applying commands [(u, ac_scale), ...] from poses."""
        self.sync(poses, wires)
        for u, ac in commands:
            self.runner.step(u, self.dt, ac)
        return self.runner.state().reshape(3, self.n_wires).T.copy()

    def close(self) -> None:
        self.runner.close()



@dataclass
class Measured:
    step: int
    t_s: float
    poses: np.ndarray  # (n, 3)
    detected: np.ndarray  # (n,)


@dataclass
class ShadowStats:
    """What the shadow has done: steps predicted, skipped (a State or command never came), drift
    alarms, and the wall time of each State's and command's handling."""

    predicted: int = 0
    skipped: int = 0
    alarms: int = 0
    restarts: int = 0
    cost_s: list[float] = field(default_factory=list)  # wall time: what a loaded machine leaves of it
    cpu_s: list[float] = field(default_factory=list)  # the handling thread's own CPU time

    def cost_ms(self, cpu: bool = False) -> dict:
        c = np.asarray(self.cpu_s if cpu else self.cost_s) * 1e3
        if not c.size:
            return {"median": None, "p95": None, "max": None}
        return {"median": float(np.median(c)), "p95": float(np.percentile(c, 95)), "max": float(c.max())}


class Shadow:
    """The shadow's logic without the bus (module docstring); ``state`` and ``command`` return the
    (key, payload) pairs to publish."""

    def __init__(self, scenario, shadow_id: str, device_id: str, horizon: int = DEFAULT_HORIZON,
                 fmu_path: str | Path | None = None, estimator: str | None = "rls",
                 window: int = WINDOW, alpha: float = ALPHA) -> None:  # fmt: skip
        from controller_service.estimation import camera_noise, sensing_of, step_noise
        from controller_service.nominal import NominalModel

        if horizon < 1:
            raise ValueError("the horizon must be at least one step")
        self.scenario, self.shadow_id, self.device_id, self.horizon = scenario, shadow_id, device_id, horizon
        self.keys = Keys(shadow_id)
        self.n = scenario.n_wires
        self.plant = SyncedPlant(scenario, fmu_path)
        sensing = sensing_of(scenario)
        self.latency = sensing.latency_steps
        self.model = NominalModel(scenario)
        self.camera_var = camera_noise(sensing)
        self.heading_sd = math.sqrt(self.camera_var[2])
        self.step_var = step_noise(self.model, scenario)
        self.drift = DriftTest(self.camera_var, self.step_var, window, alpha)
        self.estimator_name = estimator
        self.stats = ShadowStats()
        self._start()

    def _start(self) -> None:
        from controller_service.estimation import Observer
        from controller_service.registry import create_estimator

        self.poses: dict[int, Measured] = {}
        self.commands: dict[int, tuple[np.ndarray, float]] = {}
        self.next: int | None = None  # the step j whose prediction of j + 1 is next
        self.filters: dict[str, PoseFilter] = {}  # model -> its estimate of the poses
        self.estimates: dict[str, dict[int, np.ndarray]] = {"nominal": {}, "estimated": {}}  # model -> step -> (n, 3)
        self.observer = (Observer(self.model, self.scenario, create_estimator(self.estimator_name))
                         if self.estimator_name else None)  # fmt: skip
        for test in self.drift.wires:
            test.reset()

    def close(self) -> None:
        self.plant.close()

    # ---- what comes in ----

    def state(self, st: StateMessage) -> list[tuple[str, bytes]]:
        t0, c0 = time.perf_counter(), time.thread_time()
        if self.poses and st.step < max(self.poses):  # the device started a new run
            self.stats.restarts += 1
            self._start()
        poses = np.column_stack([st.x_m, st.y_m, st.theta_rad]).astype(float)
        detected = np.ones(self.n, dtype=bool) if st.detected is None else np.asarray(st.detected, dtype=bool)
        self.poses[st.step] = Measured(st.step, st.t_s, poses, detected)
        if self.next is None:
            self.next = max(st.step, self.latency)
        out = self._advance()
        self.stats.cost_s.append(time.perf_counter() - t0)
        self.stats.cpu_s.append(time.thread_time() - c0)
        return out

    def command(self, step: int, u_V, ac_scale: float) -> list[tuple[str, bytes]]:
        """The command the device applied at step (from step to step + 1 of its own poses)."""
        self.commands[int(step)] = (np.asarray(u_V, dtype=float), float(ac_scale))
        return self._advance()

    # ---- predictions ----

    def _advance(self) -> list[tuple[str, bytes]]:
        out: list[tuple[str, bytes]] = []
        while self.next is not None and self.poses:
            j, newest = self.next, max(self.poses)
            if j in self.poses and j + 1 in self.poses and (j - self.latency) in self.commands:
                out += self._transition(j)
                self.stats.predicted += 1
            elif newest - j > STALL_STEPS + self.latency:
                self.stats.skipped += 1
            else:
                break
            self.next = j + 1
        self._prune()
        return out

    def _prune(self) -> None:
        if self.next is None:
            return
        keep = self.next - self.horizon - self.latency - 2
        for table in (self.poses, self.commands, *self.estimates.values()):
            for k in [k for k in table if k < keep]:
                del table[k]

    def _commands(self, first: int, last: int) -> list[tuple[np.ndarray, float]] | None:
        """The commands applied between the poses measured at first and at last, or None."""
        steps = range(first - self.latency, last - self.latency)
        if any(k not in self.commands for k in steps):
            return None
        return [self.commands[k] for k in steps]

    def _transition(self, j: int) -> list[tuple[str, bytes]]:
        """Predict the poses measured at j + 1, compare them with the measurement, test and learn."""
        after = self.poses[j + 1]
        out: list[tuple[str, bytes]] = []
        models = [("nominal", None)]
        if self.observer is not None and self.observer.learning:
            values = self.observer.parameters()
            models.append(("estimated", {name: values[k] for k, name in enumerate(ESTIMATED_FMU)}))
        for model, wires in models:
            out += self._estimate(j, model, wires)
            for h in sorted({1, self.horizon}):
                start = self.poses.get(j + 1 - h)
                commands = self._commands(j + 1 - h, j + 1)
                if start is None or commands is None:
                    continue
                # one step from the measured pose (the drift test's noise model); K from the estimate
                pose = start.poses if h == 1 else self.estimates[model].get(j + 1 - h)
                if pose is None:
                    continue
                pred = self.plant.predict(pose, commands, wires)
                r = after.poses - pred
                r[:, 2] = wrap(r[:, 2])
                valid = start.detected & after.detected
                out.append(self._put(self.keys.shadow_prediction, Prediction(
                    self.shadow_id, j + 1, h, model, pred[:, 0].tolist(), pred[:, 1].tolist(), pred[:, 2].tolist())))
                out.append(self._put(self.keys.shadow_residual, Residual(
                    self.shadow_id, j + 1, h, model, r[:, 0].tolist(), r[:, 1].tolist(), r[:, 2].tolist(),
                    valid.tolist())))  # fmt: skip
                if model == "nominal" and h == 1:
                    out += self._test(j, r, valid, pred[:, :2] - start.poses[:, :2], after)
        out += self._learn(j, after)
        return out

    def _estimate(self, j: int, model: str, wires: dict | None) -> list[tuple[str, bytes]]:
        """The model's estimates of the poses measured at j and j + 1 that it does not have yet,
        each from the estimate before through the commands applied since (a State lost before j
        bridged by a longer prediction); started afresh on a measurement when there is none to
        go on from (the first step, or a gap longer than the commands kept)."""
        f = self.filters.get(model)
        if f is None:
            f = self.filters[model] = PoseFilter(self.camera_var, self.step_var)
        out = []
        for k in (j, j + 1):
            if f.step is not None and f.step >= k:
                continue
            measured = self.poses[k]
            commands = self._commands(f.step, k) if f.step is not None else None
            if commands is None:
                f.start(k, measured.poses)
            else:
                f.update(k, self.plant.predict(f.pose, commands, wires), measured.poses, measured.detected)
            pose = self.estimates[model][k] = f.pose.copy()
            out.append(self._put(self.keys.shadow_prediction, Prediction(
                self.shadow_id, k, 0, model, pose[:, 0].tolist(), pose[:, 1].tolist(), pose[:, 2].tolist())))
        return out

    def _test(self, j: int, r: np.ndarray, valid: np.ndarray, motion: np.ndarray, after: Measured):
        """The drift test of the one-step residuals, given the displacements (n, 2) predicted: a
        ``drift`` event for each wire that alarms."""
        out = []
        extra = (np.linalg.norm(motion, axis=1) * self.heading_sd) ** 2
        for v in self.drift.add(j, r, valid, motion, extra):
            if v.alarm:
                self.stats.alarms += 1
                detail = {"wire": v.wire, "device": self.device_id, "statistics": v.over,
                          "gain_estimate": round(v.gain, 4), "window": self.drift.wires[v.wire].window,
                          **{k: round(x, 3) for k, x in v.values.items()},
                          **{f"{k}_threshold": round(x, 3) for k, x in v.thresholds.items()}}  # fmt: skip
                out.append(self._put(self.keys.events, Event("drift", after.step, after.t_s, detail)))
        return out

    def _learn(self, j: int, after: Measured) -> list[tuple[str, bytes]]:
        """The estimator learns the step (the command applied, then the measured poses, as a
        controller's observer sees them), and its estimate goes out."""
        if self.observer is None or not self.observer.learning:
            return []
        u, ac = self.commands[j - self.latency]
        self.observer.commanded(j - self.latency, u, ac)
        p = after.poses
        self.observer.see(Observation(after.step, after.t_s, p[:, 0].copy(), p[:, 1].copy(), p[:, 2].copy(),
                                      after.detected))  # fmt: skip
        message = Estimate(**self.observer.estimate().to_message())
        return [self._put(self.keys.shadow_estimate, ShadowEstimate(self.shadow_id, after.step, message))]

    @staticmethod
    def _put(key: str, message) -> tuple[str, bytes]:
        return key, encode_json(message)
