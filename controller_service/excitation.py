"""Excitation: seeded pseudo-random voltages that make every wire parameter show in the data.

A calibration (``twin calibrate``) can only learn what a run excites. A controller steering the
wires keeps its field along each heading (zeta_perp never shows) and the AC scale at one value
(how the rotation depends on it never shows). This controller does neither: every electrode gets
plus or minus ``amplitude`` times the bound (a random sign: the strongest fields the bound allows,
every way), held for ``hold_steps`` steps, so
the field at each wire points every way, across the wire as often as along it, and at every angle
to it (the DC alignment, kappa); the AC scale cycles through ``ac_scales``, ``ac_hold_steps``
steps each (up to twice the usual amplitude: four times the rotation, which turns the wires
across their field more often and tells epsilon from the DC alignment). It does not try to
reach the targets.

The voltages are a function of the step alone (the seed and the step's block), so a run is the
same wherever it is replayed, restarted or swapped in.

Settings ([controller], name = "excitation"): ``seed`` (integer, default 0), ``hold_steps``
(1..1000, default 3), ``amplitude`` (fraction of u_bound, 0..1, default 1), ``ac_scales`` (a
non-empty list of numbers in 0..AC_SCALE_MAX, default [1.0, 2.0, 0.5]), ``ac_hold_steps``
(1..100000, default 20).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller_service.base import Command, Controller, Diagnostics, Observation
from nanowire_core.messages import AC_SCALE_MAX

EXCITATION_STREAM = 0x657863  # the excitation's random stream, apart from the plant's and the camera's
KNOWN = ("seed", "hold_steps", "amplitude", "ac_scales", "ac_hold_steps")


@dataclass(frozen=True)
class Settings:
    seed: int = 0
    hold_steps: int = 3
    amplitude: float = 1.0
    ac_scales: tuple[float, ...] = (1.0, 2.0, 0.5)
    ac_hold_steps: int = 20

    @classmethod
    def from_scenario(cls, scenario) -> "Settings":
        """The settings of scenario.controller; a bad value raises ValueError naming its key (a
        scenario written for another controller gives the defaults)."""
        c = dict(scenario.controller)
        if c.get("name") != ExcitationController.name:
            return cls()
        for key in c:
            if key != "name" and key not in KNOWN:
                raise ValueError(f"controller.{key}: not a setting of the excitation controller; known: {', '.join(KNOWN)}")

        def integer(key: str, lo: int, hi: int) -> int:
            v = c.get(key, getattr(cls, key))
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ValueError(f"controller.{key}: must be an integer in {lo}..{hi}, got {v!r}")
            return v

        amplitude = c.get("amplitude", cls.amplitude)
        if isinstance(amplitude, bool) or not isinstance(amplitude, (int, float)) or not 0 < amplitude <= 1:
            raise ValueError(f"controller.amplitude: must be a fraction of the voltage bound in (0, 1], got {amplitude!r}")
        scales = c.get("ac_scales", list(cls.ac_scales))
        if not isinstance(scales, (list, tuple)) or not scales or not all(
                isinstance(s, (int, float)) and not isinstance(s, bool) and 0 <= s <= AC_SCALE_MAX for s in scales):
            raise ValueError(f"controller.ac_scales: must be a non-empty list of numbers in 0..{AC_SCALE_MAX:g}, "
                             f"got {scales!r}")  # fmt: skip
        return cls(integer("seed", 0, 2**63 - 1), integer("hold_steps", 1, 1000), float(amplitude),
                   tuple(float(s) for s in scales), integer("ac_hold_steps", 1, 100_000))  # fmt: skip


class ExcitationController(Controller):
    """Pseudo-random held voltages and stepped AC scales (module docstring)."""

    name = "excitation"
    isolate = False  # a few random numbers per step: it cannot block

    @classmethod
    def check_settings(cls, scenario) -> None:
        Settings.from_scenario(scenario)

    def reset(self, scenario) -> None:
        self.settings = Settings.from_scenario(scenario)
        self._m = scenario.device.rows * scenario.device.cols
        self._bound = float(scenario.device.u_bound_V)

    def voltages(self, step: int) -> tuple[np.ndarray, float]:
        """The voltages and AC scale of a step: a function of the step alone."""
        s = self.settings
        rng = np.random.default_rng([s.seed, EXCITATION_STREAM, max(step, 0) // s.hold_steps])
        u = rng.choice([-1.0, 1.0], self._m) * s.amplitude * self._bound
        ac = s.ac_scales[(max(step, 0) // s.ac_hold_steps) % len(s.ac_scales)]
        return np.clip(u, -self._bound, self._bound), ac

    def step(self, observation: Observation) -> Command:
        u, ac = self.voltages(int(observation.step))
        return Command(u, ac, Diagnostics(status="ok"))
