"""The MPC's settings: the keys of a scenario's [controller] table, typed and checked.

Why each default is what it is: docs/controllers.md.
"""

from __future__ import annotations

import math
from dataclasses import Field, dataclass, fields
from typing import Any

from controller_service.registry import check_estimator

__all__ = ["MPCSettings"]

_CHOICES = {
    "heading_model": ("full", "ac"),
    "alignment": ("auto", "hard", "soft"),
    "weighting": ("mobility", "none"),
    "solver": ("auto", "fatrop", "ipopt"),
    "field_model": ("frozen", "linear", "exact"),
    "scheme": ("full", "rti"),
}


@dataclass(frozen=True)
class MPCSettings:
    """The MPC's keys of a scenario's [controller] table, every one optional."""

    scheme: str = "full"  # "full": the NLP solved each step; "rti": a few real-time iterations a step
    rti_step: float = 0.3  # "rti": the trust region each step begins with, in u_bound on every voltage
    rti_iterations: int = 15  # "rti": the most QPs (SQP iterations) in one control step
    rti_tol: float = 0.1  # "rti": the iterations stop once a QP predicts less decrease of the cost than this
    # "rti": no iteration begins that would end later than this after the controller's step began
    # (a fifth of a realtime budget at dt 0.1 s)
    rti_time_s: float = 0.01
    # "rti": the plan's voltages free in this many stages, the first ones each and the last held over
    # the rest of the horizon (move blocking); 0: free in every stage
    rti_moves: int = 0
    horizon: int = 5  # prediction horizon N_h, steps
    q_position: float = 1.0  # per um^2, on every predicted stage 1..N
    q_terminal: float = 0.0  # per um^2, added on stage N
    r_voltage: float = 1e-6  # per V^2
    w_detour: float = 0.0  # per um^2 of every wire's detour in a stage: its step's length less its approach
    w_alignment: float = 0.0  # per rad^2 of DC-torque heading change in one step
    weighting: str = "mobility"  # per-wire distance weights: "mobility" or "none"
    heading_model: str = "full"  # "full": AC + DC rotation; "ac": AC rotation only (paper)
    alignment: str = "auto"  # "auto" | "hard" | "soft" (hard needs heading_model "ac")
    substeps: int = 0  # RK4 substeps per step of the full model; 0: chosen for stability
    solver: str = "auto"  # "fatrop" | "ipopt" | "auto": fatrop up to FATROP_MAX_WIRES wires, else IPOPT
    field_model: str = "frozen"  # B(p) over the horizon: "frozen" | "linear" about the observed p, or "exact"
    lift_field: bool = True  # the field at every wire as decision variables
    expand: bool = False  # the interpreted solver's functions expanded to scalar expressions
    compile: bool = True  # the NLP's functions compiled to C (cached per structure)
    max_iter: int = 40  # solver iterations per step: a budget, the last iterate is used
    tol: float = 1e-4  # solver tolerance
    max_solve_time_s: float = 1.0  # wall time of one solve; the solver's process is killed beyond
    cost_scale: float = 1e-3  # the solver sees the cost times this (thousands of um^2)
    bound_push: float = 1e-5  # how far the solver moves the warm start off the voltage bounds
    min_separation: float = 1.5  # wire lengths (of the longer wire of a pair) kept between wires; 0: off
    estimator: str = "none"  # a registered estimator: predict with its parameters and poses

    @classmethod
    def from_controller(cls, settings: dict) -> "MPCSettings":
        """Validated settings from a scenario's controller dict (its "name" is ignored)."""
        known = {f.name: f for f in fields(cls)}
        kw = {}
        for key, value in settings.items():
            if key == "name":
                continue
            if key not in known:
                raise ValueError(f"controller.{key}: unknown MPC setting; known: {', '.join(known)}")
            kw[key] = _checked(known[key], value)
        s = cls(**kw)
        s._check_together()
        return s

    def _check_together(self) -> None:
        if self.q_position + self.q_terminal <= 0:
            raise ValueError("controller.q_position: q_position + q_terminal must be > 0")
        if self.tol <= 0:
            raise ValueError("controller.tol: must be > 0")
        if self.cost_scale <= 0 or self.bound_push <= 0:
            raise ValueError("controller.cost_scale and controller.bound_push: must be > 0")
        if self.rti_step <= 0:
            raise ValueError("controller.rti_step: must be > 0")
        if self.rti_tol <= 0:
            raise ValueError("controller.rti_tol: must be > 0")
        if self.rti_time_s <= 0:
            raise ValueError("controller.rti_time_s: must be > 0")
        if self.rti_moves > self.horizon:
            raise ValueError(f"controller.rti_moves: at most the horizon ({self.horizon}), got {self.rti_moves}")
        if self.max_solve_time_s <= 0:
            raise ValueError("controller.max_solve_time_s: must be > 0")

    def check_structure(self, n_wires: int, n_electrodes: int) -> None:
        """Settings that cannot hold together for this many wires and electrodes: ValueError."""
        if self.alignment == "hard" and self.heading_model == "full":
            raise ValueError('controller.alignment: "hard" needs heading_model = "ac"')
        if self.alignment == "hard" and n_wires >= n_electrodes:
            raise ValueError(
                f'controller.alignment: "hard" with {n_wires} wires on {n_electrodes} electrodes '
                'leaves only zero voltages; use "soft"'
            )
        if self.scheme == "rti" and self.heading_model == "ac" and self.alignment != "soft":
            raise ValueError('controller.scheme: "rti" keeps alignment soft; with heading_model = "ac" '
                             'set alignment = "soft"')


def _checked(f: Field, value: Any) -> Any:
    """One setting's value, checked against its field's type (and range or choices)."""
    key, where = f.name, f"controller.{f.name}"
    kind = type(f.default)
    if kind is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true or false, got {value!r}")
    elif kind is int:
        lowest = 0 if key in ("substeps", "rti_moves") else 1
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        if value < lowest:
            raise ValueError(f"{where}: must be >= {lowest}, got {value}")
    elif kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        value = float(value)
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{where}: must be a finite number >= 0, got {value!r}")
    elif key == "estimator":
        check_estimator(value, where)
    elif value not in _CHOICES[key]:
        choices = ", ".join(repr(c) for c in _CHOICES[key])
        raise ValueError(f"{where}: must be one of {choices}, got {value!r}")
    return value
