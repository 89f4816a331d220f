"""``twin calibrate``: calibrate from a recording, or write the excitation plan of a scenario."""

from __future__ import annotations

from pathlib import Path

from nanowire_core.scenario import dict_to_toml
from twin.calibration.data import CalibrationError
from twin.config import UsageError


def calibrate_command(args, load_scenario) -> int:
    """``args``: recording (or None), plan (a scenario or None), output, steps, twin_id, horizon, force;
    ``load_scenario``: the command line's scenario loader (a name or a path)."""
    if (args.recording is None) == (args.plan is None):
        raise UsageError("twin calibrate: give a recording to calibrate from, or --plan SCENARIO (not both)")
    if args.plan is not None:
        return _plan(args, load_scenario(args.plan))
    from twin.calibration.report import calibrate, calibrated_scenario, format_table

    if not Path(args.recording).exists():
        raise UsageError(f"{args.recording}: no such recording")
    try:
        cal = calibrate(args.recording, args.twin_id, args.horizon)
    except CalibrationError as exc:
        raise UsageError(f"cannot calibrate: {exc}") from None
    print(format_table(cal))
    out = Path(args.output or Path(args.recording).with_suffix("").name + "-calibrated.toml")
    _write(out, dict_to_toml(calibrated_scenario(cal)), args.force)
    print(f"wrote {out}: the scenario with the estimates as its [nominal] and in its [[wires]] "
          "(a twin or a shadow --scenario predicts with them)")  # fmt: skip
    return 0


def _plan(args, scenario) -> int:
    from twin.calibration.plan import excitation_plan

    try:
        d = excitation_plan(scenario, args.steps)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    out = Path(args.output or f"{scenario.name}-excitation.toml")
    _write(out, dict_to_toml(d), args.force)
    print(f"wrote {out}: {args.steps} steps of the excitation controller; run it with `twin run {out} --record`"
          " (or against the device), then `twin calibrate` the recording")  # fmt: skip
    return 0


def _write(path: Path, text: str, force: bool) -> None:
    if path.exists() and not force:
        raise UsageError(f"{path} exists; pass --force to replace it")
    path.write_text(text)
