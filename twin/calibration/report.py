"""What a calibration found: each parameter's estimate and standard error, whether the run
identified it (and in plain words why not), the table ``twin calibrate`` prints and the
calibrated scenario it writes."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controller_service.estimation import ESTIMATED, camera_noise, sensing_of
from controller_service.nominal import NominalModel
from nanowire_core.scenario import Scenario
from twin.calibration.data import CalibrationError, Steps, measured_steps, recorded_scenario
from twin.calibration.fit import AC_POWER, HORIZON, Fit, fit

REL_LIMIT = 0.1  # a parameter whose standard error is above this fraction of its value is not identified
DIFFUSION_REL_LIMIT = 0.25
SCENARIO_KEYS = {"zeta_par": "zeta_par_V", "zeta_perp": "zeta_perp_V", "epsilon": "epsilon", "kappa": "kappa"}
NAME_MAX = 100


@dataclass
class Row:
    parameter: str
    wire: int | None
    nominal: float
    estimate: float
    std: float
    identifiable: bool
    why: str = ""  # why not, in plain words


@dataclass
class Calibration:
    path: Path
    scenario: Scenario
    fit: Fit
    rows: list[Row] = field(default_factory=list)

    def row(self, parameter: str, wire: int | None = None) -> Row:
        return next(r for r in self.rows if r.parameter == parameter and r.wire == wire)

    def unexcited(self) -> list[Row]:
        return [r for r in self.rows if not r.identifiable]


def calibrate(path: Path | str, twin: str | None = None, horizon: int = HORIZON) -> Calibration:
    """Calibrate from a recording (raises CalibrationError saying what is wrong with it), on the
    model's predictions ``horizon`` steps ahead."""
    from twin.recording import read_recording

    path = Path(path)
    try:
        rec = read_recording(path)
    except (OSError, ValueError) as exc:
        raise CalibrationError(f"{path}: cannot read the recording: {exc}") from None
    scenario = recorded_scenario(rec)
    steps = measured_steps(rec, scenario, twin)
    model = NominalModel(scenario)
    result = fit(model, scenario, steps, horizon)
    return Calibration(path, scenario, result, _rows(model, scenario, steps, result))


def _rows(model: NominalModel, scenario, steps: Steps, f: Fit) -> list[Row]:
    why = _excitation(model, steps)
    rows = []
    for k, name in enumerate(ESTIMATED):
        for w in range(model.n_wires):
            est, std = float(f.values[k, w]), float(f.std[k, w])
            ok = _known(est, std, REL_LIMIT)
            rows.append(Row(name, w, float(f.nominal[k, w]), est, std, ok, "" if ok else why(name, w, est, std)))
    ok = f.ac_free and _known(f.ac_power, f.ac_power_std, REL_LIMIT)
    rows.append(Row("ac_power", None, AC_POWER, f.ac_power, f.ac_power_std, ok, "" if ok else (
        f"the run held the AC scale at one value ({_scales(steps)}): only the rotation rate at that scale shows, "
        "and each wire's epsilon carries it" if not f.ac_free else _generic(f.ac_power, f.ac_power_std))))  # fmt: skip
    ok = np.isfinite(f.diffusion) and f.diffusion > 0 and _known(f.diffusion, f.diffusion_std, DIFFUSION_REL_LIMIT)
    rows.append(Row("diffusion", None, 1.0, f.diffusion, f.diffusion_std, bool(ok), "" if ok else
                    _diffusion_why(model, scenario, f)))  # fmt: skip
    return rows


def _known(value: float, std: float, limit: float) -> bool:
    return bool(np.isfinite(std) and std <= limit * abs(value) and value != 0)


def _generic(value: float, std: float) -> str:
    if not np.isfinite(std):
        return "the data do not tell it apart from the other parameters (a direction of the fit with no information)"
    return f"its standard error is {100 * std / max(abs(value), 1e-300):.0f} % of its value"


def _scales(steps: Steps) -> str:
    return ", ".join(f"{s:g}" for s in np.unique(steps.ac))


def _excitation(model: NominalModel, steps: Steps):
    """A function (parameter, wire, estimate, std) -> why the run left it unexcited, from what
    each wire's field did: along it, across it, at an angle to it."""
    fields = np.einsum("jnkm,jm->jnk", model.gains(steps.before[:, :, :2]), steps.u)  # (N, n, 2)
    th = steps.before[:, :, 2]
    along = fields[..., 0] * np.cos(th) + fields[..., 1] * np.sin(th)
    across = -fields[..., 0] * np.sin(th) + fields[..., 1] * np.cos(th)

    def rms(a: np.ndarray, w: int) -> float:
        a = a[steps.use[:, w], w]
        return float(np.sqrt(np.mean(a**2))) if a.size else 0.0

    def why(name: str, w: int, est: float, std: float) -> str:
        strength = math.hypot(rms(along, w), rms(across, w))
        if steps.use[:, w].sum() == 0:
            return "the camera never measured this wire on both sides of a step"
        if strength == 0:
            return "no field reached the wire (every applied voltage was zero)"
        if name == "zeta_par" and rms(along, w) < 0.2 * strength:
            return f"the field was across the wire: its part along the wire was {100 * rms(along, w) / strength:.0f} % of it"
        if name == "zeta_perp" and rms(across, w) < 0.2 * strength:
            return (f"the field was along the wire throughout: its part across the wire was only "
                    f"{100 * rms(across, w) / strength:.0f} % of it (rms), so the motion across never showed")  # fmt: skip
        if name == "kappa" and rms(across, w) < 0.2 * strength:
            return (f"the field was along the wire throughout (its part across it {100 * rms(across, w) / strength:.0f} % "
                    "of it), and the aligning torque goes with that part, so it hardly showed")  # fmt: skip
        if name == "kappa" and rms(along * across, w) < 0.05 * strength**2:
            return "the field was never at an angle to the wire (along it or across it), so no aligning torque showed"
        if name == "epsilon" and not np.any(steps.ac[steps.use[:, w]] > 0):
            return "the AC rotation was off (AC scale 0) throughout"
        return _generic(est, std)

    return why


def _diffusion_why(model: NominalModel, scenario, f: Fit) -> str:
    cam = math.sqrt(camera_noise(sensing_of(scenario))[0])
    if cam > 0:
        return (f"the camera's noise ({cam * 1e6:.2g} um at each end of a step) drowns the Brownian motion of a step; "
                + _generic(f.diffusion, f.diffusion_std))  # fmt: skip
    return _generic(f.diffusion, f.diffusion_std)


# ---- what the command prints and writes ----


def format_table(cal: Calibration) -> str:
    """The table: parameter, wire, nominal, estimate, std error, identifiable; then, for each
    parameter the run did not identify, why."""
    lines = [f"calibrated from {cal.path.name}: {int(cal.fit.used.sum())} measured wire steps of {cal.scenario.n_wires} wires",
             f"{'parameter':<12} {'wire':>4} {'nominal':>11} {'estimate':>11} {'std error':>11}  identifiable"]  # fmt: skip
    for r in cal.rows:
        wire = "-" if r.wire is None else str(r.wire)
        lines.append(f"{r.parameter:<12} {wire:>4} {r.nominal:>11.5g} {r.estimate:>11.5g} {r.std:>11.3g}  "
                     f"{'yes' if r.identifiable else 'no'}")  # fmt: skip
    missing = cal.unexcited()
    if missing:
        lines.append("not identified (the calibrated scenario keeps the nominal value):")
        for r in missing:
            lines.append(f"  {r.parameter}" + ("" if r.wire is None else f" of wire {r.wire}") + f": {r.why}")
    lines.append("ac_power (the power of the AC scale in the rotation rate, the model's 2) and diffusion (a factor on "
                 "the physics' Brownian motion) are reported only: no scenario key carries them")  # fmt: skip
    return "\n".join(lines)


def calibrated_scenario(cal: Calibration) -> dict:
    """The recorded scenario with the identified estimates (the rest nominal) as its [nominal],
    what the controllers predict with, and in its [[wires]], what a twin's plant and a shadow's
    FMU step with: the calibrated scenario is the device as learnt."""
    d = cal.scenario.to_dict()
    nominal = dict(d.get("nominal", {}))
    wires = [dict(w) for w in d["wires"]]
    for name, key in SCENARIO_KEYS.items():
        values = [round(r.estimate if r.identifiable else r.nominal, 6)
                  for r in sorted((r for r in cal.rows if r.parameter == name), key=lambda r: r.wire)]  # fmt: skip
        nominal[key] = values
        for w, v in zip(wires, values):
            w[key] = v
    d["nominal"], d["wires"] = nominal, wires
    d["name"] = cal.scenario.name[: NAME_MAX - len("-calibrated")] + "-calibrated"
    d["description"] = f"{cal.scenario.name} calibrated from {cal.path.name} (twin calibrate)"
    return d
