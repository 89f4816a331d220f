"""The one interface every controller implements, and the records it exchanges.

A controller is reset with a scenario and then answers observations with commands. It sees the
scenario (targets, nominal parameters, its own settings) and the observed poses, never the
plant's truth. The same object runs in process and behind the bus.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np


@dataclass(frozen=True)
class Observation:
    """What the controller sees at step k: poses in m and rad, one entry per wire."""

    step: int
    t_s: float
    x_m: np.ndarray
    y_m: np.ndarray
    theta_rad: np.ndarray
    # Which wires the camera found in this frame (None: all). An undetected wire's pose is the
    # last one measured; a controller that filters should predict it instead.
    detected: np.ndarray | None = None

    @property
    def positions(self) -> np.ndarray:
        """(n, 2) array of positions in m."""
        return np.column_stack([self.x_m, self.y_m])


@dataclass
class Diagnostics:
    solve_time_s: float = 0.0
    cost: float | None = None
    status: str = "ok"
    extra: dict = field(default_factory=dict)
    fallback: bool = False  # the voltages are a fallback (last plan, zero), not this step's answer


@dataclass
class Command:
    """Electrode voltages (row-major, V) and AC amplitude scale for one step."""

    u_V: np.ndarray
    ac_scale: float = 1.0
    diagnostics: Diagnostics = field(default_factory=Diagnostics)
    # What the controller expects to apply next (row i for step k + 1 + i), if it plans ahead:
    # the service falls back on it when a later step overruns its time budget.
    plan_u_V: np.ndarray | None = None


class Controller(ABC):
    """Base class: subclasses set ``name`` and implement reset and step."""

    name: ClassVar[str] = ""
    # A controller runs in a supervised worker process, so that a solver stuck in native code can
    # be ended; only one whose step cannot block (no solver, no I/O) may run inline.
    isolate: ClassVar[bool] = True

    @classmethod
    def check_settings(cls, scenario) -> None:
        """Raise ValueError naming the ``controller.<key>`` at fault if the scenario's [controller]
        table is not valid for this controller; checked before a run starts (default: any)."""

    @abstractmethod
    def reset(self, scenario) -> None:
        """Prepare for a run of scenario; may be called again to start over or after a swap."""

    @abstractmethod
    def step(self, observation: Observation) -> Command:
        """The command for the observation's step."""


class ZeroController(Controller):
    """All electrodes at 0 V: the safe command, and a trivial controller for benchmarks."""

    name = "zero"
    isolate = False

    def reset(self, scenario) -> None:
        self._m = scenario.device.rows * scenario.device.cols

    def step(self, observation: Observation) -> Command:
        return Command(np.zeros(self._m), 1.0, Diagnostics(status="ok"))
