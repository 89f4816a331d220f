"""What the service and a controller's worker process say to each other over their pipe: one
typed message per kind, so that neither side unpacks positional tuples.

Service to worker: ``Reset`` (a run's scenario), ``Step`` (an observation). Worker to service:
``Ready`` or ``ResetFailed`` (answering the reset of the same ``reset_id``), ``Answer`` (the
controller's whole command, diagnostics and their ``extra`` included) or ``StepFailed``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller_service.base import Command, Diagnostics, Observation

__all__ = ["Answer", "FromWorker", "Ready", "Reset", "ResetFailed", "Step", "StepFailed", "ToWorker"]


@dataclass(frozen=True)
class Reset:
    scenario: dict  # Scenario.to_dict()
    reset_id: int  # answered in Ready / ResetFailed: a late answer to an older reset is told apart


@dataclass(frozen=True)
class Step:
    observation: Observation

    @classmethod
    def of(cls, obs: Observation) -> "Step":
        """The observation with plain arrays (what a controller sees in process too)."""
        detected = None if obs.detected is None else np.asarray(obs.detected, dtype=bool)
        return cls(Observation(obs.step, obs.t_s, np.asarray(obs.x_m), np.asarray(obs.y_m),
                               np.asarray(obs.theta_rad), detected))  # fmt: skip


@dataclass(frozen=True)
class Ready:
    reset_id: int


@dataclass(frozen=True)
class ResetFailed:
    reset_id: int
    error: str


@dataclass(frozen=True)
class Answer:
    step: int
    command: Command

    @classmethod
    def of(cls, step: int, cmd: Command) -> "Answer":
        """The controller's command with plain types: voltages as floats, its diagnostics whole."""
        d = cmd.diagnostics
        diag = Diagnostics(d.solve_time_s, d.cost, str(d.status), dict(d.extra), bool(d.fallback))
        return cls(step, Command(np.asarray(cmd.u_V, dtype=float), float(cmd.ac_scale), diag, cmd.plan_u_V))

    def without_extra(self, why: str) -> "Answer":
        """The same answer with an empty ``extra`` (one that cannot cross the pipe), saying why."""
        d = self.command.diagnostics
        diag = Diagnostics(d.solve_time_s, d.cost, d.status, {"extra_lost": why}, d.fallback)
        return Answer(self.step, Command(self.command.u_V, self.command.ac_scale, diag, self.command.plan_u_V))


@dataclass(frozen=True)
class StepFailed:
    step: int
    error: str


ToWorker = Reset | Step
FromWorker = Ready | ResetFailed | Answer | StepFailed
