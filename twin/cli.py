"""The ``twin`` command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

EXIT_ERROR = 1
EXIT_USAGE = 2  # bad scenario or arguments


class UsageError(Exception):
    """Bad input from the user: printed without a traceback, exit code 2."""


def _scenario(name_or_path: str | None):
    from twin.scenario import DEFAULT_SCENARIO, ScenarioError, load_scenario

    try:
        return load_scenario(name_or_path or DEFAULT_SCENARIO)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None


# ---- commands ----


def cmd_scenarios(args) -> int:
    from twin.scenario import bundled_scenarios

    for s in bundled_scenarios():
        print(s.summary_line())
    return 0


def cmd_build_fmu(args) -> int:
    from plant_fmu.build import BuildError, build_fmu, model_identifier

    scenario = _scenario(args.scenario)
    out = Path(args.output) if args.output else Path(f"{model_identifier(scenario.structure)}-fmi{args.fmi}.fmu")
    try:
        build_fmu(scenario.structure, out, fmi=args.fmi, quiet=not args.verbose)
    except BuildError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    print(f"wrote {out} (FMI {args.fmi}.0 Co-Simulation, {scenario.device.rows} x {scenario.device.cols} "
          f"electrodes, {scenario.n_wires} wires)")  # fmt: skip
    return 0


def cmd_run(args) -> int:
    from controller_service.registry import UnknownControllerError, available
    from twin.inprocess import run_in_process

    scenario = _scenario(args.scenario)
    names = args.controller or [scenario.controller["name"]]
    for name in names:
        if name not in available():
            raise UsageError(f"unknown controller {name!r}; available: {', '.join(available())}")
    if args.max_steps is not None and args.max_steps < 0:
        raise UsageError("--max-steps must be >= 0")
    if len(names) > 1:
        raise UsageError("an in-process run takes one controller; give several only for a run over the bus")
    try:
        result = run_in_process(scenario, names[0], progress=not args.json and sys.stderr.isatty(),
                                max_steps=args.max_steps)  # fmt: skip
    except UnknownControllerError as exc:
        raise UsageError(str(exc)) from None
    summary = result.summary
    print(summary.to_json() if args.json else summary.table())
    return 0


# ---- parser ----


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="twin",
        description="Digital twin of a microfluidic chip that steers many nanowires with one shared field.",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("scenarios", help="list the bundled scenarios")
    s.set_defaults(func=cmd_scenarios)

    s = sub.add_parser("build-fmu", help="build the plant FMU of a scenario's device configuration")
    s.add_argument("scenario", nargs="?", help="scenario file or bundled name (default: paper-mpc-4)")
    s.add_argument("-o", "--output", help="FMU file to write (default: NanowirePlant_<config>-fmi<N>.fmu)")
    s.add_argument("--fmi", type=int, choices=(3, 2), default=3, help="FMI version (default 3)")
    s.add_argument("-v", "--verbose", action="store_true", help="show the CMake and compiler output")
    s.set_defaults(func=cmd_build_fmu)

    s = sub.add_parser("run", help="run a scenario: plant and controller(s) to the end, then a summary")
    s.add_argument("scenario", nargs="?", help="scenario file or bundled name (default: paper-mpc-4)")
    s.add_argument("--controller", action="append", metavar="NAME",
                   help="controller to run (default: the scenario's); repeat for standby controllers")  # fmt: skip
    s.add_argument("--in-process", action="store_true", help="step plant and controller in one process, no bus")
    s.add_argument("--max-steps", type=int, help="override the scenario's max_steps")
    s.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    s.set_defaults(func=cmd_run)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    try:
        return args.func(args)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
