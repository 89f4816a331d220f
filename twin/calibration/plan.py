"""The excitation plan: a scenario that runs the ``excitation`` controller for a short while, so
that a calibration on its recording finds every parameter (``controller_service.excitation``)."""

from __future__ import annotations

from controller_service.excitation import ExcitationController, Settings
from nanowire_core.scenario import Scenario

NAME_MAX = 100  # a scenario's name, at most


def excitation_plan(scenario: Scenario, steps: int = 300, seed: int | None = None, hold_steps: int = Settings.hold_steps,
                    amplitude: float = Settings.amplitude) -> dict:  # fmt: skip
    """The scenario (as a dict) with ``[controller] name = "excitation"`` and its settings, run for
    ``steps`` steps; the AC scale steps through its values about three times over the run. The
    seed defaults to the run's. Raises ValueError (naming the key) for a setting out of range."""
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps: must be a positive integer, got {steps!r}")
    d = scenario.to_dict()
    scales = list(Settings.ac_scales)
    d["controller"] = {"name": ExcitationController.name, "seed": scenario.run.seed if seed is None else seed,
                       "hold_steps": hold_steps, "amplitude": amplitude, "ac_scales": scales,
                       "ac_hold_steps": max(1, steps // (3 * len(scales)))}  # fmt: skip
    d["run"] = {**d["run"], "max_steps": steps}
    d["name"] = f"{scenario.name}"[: NAME_MAX - len("-excitation")] + "-excitation"
    d["description"] = (f"excitation plan of {scenario.name}: pseudo-random voltages held {hold_steps} steps and "
                        f"AC scales {scales}, {steps} steps, to calibrate from (twin calibrate)")  # fmt: skip
    ExcitationController.check_settings(Scenario.from_dict(d, source="the excitation plan"))
    return d
