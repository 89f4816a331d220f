"""The ``twin`` command line."""

from __future__ import annotations

import argparse
import atexit
import json
import os
import sys
import threading
import time
import traceback
from pathlib import Path

from nanowire_core.bus import ConfigError, add_bus_arguments

EXIT_ERROR = 1
EXIT_USAGE = 2  # bad scenario or arguments


from twin.config import UsageError  # noqa: E402  (bad input: printed without a traceback, exit code 2)


def _scenario(name_or_path: str | None):
    from nanowire_core.scenario import DEFAULT_SCENARIO, ScenarioError, load_scenario

    try:
        return load_scenario(name_or_path or DEFAULT_SCENARIO)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None


# ---- commands ----


def cmd_scenarios(args) -> int:
    from nanowire_core.scenario import bundled_scenarios

    for s in bundled_scenarios():
        print(s.summary_line())
    return 0


def cmd_build_fmu(args) -> int:
    import shutil

    from plant_fmu.build import BuildError, build_fmu, cached_fmu, model_identifier

    scenario = _scenario(args.scenario)
    out = Path(args.output) if args.output else Path(f"{model_identifier(scenario.structure)}-fmi{args.fmi}.fmu")
    try:
        if args.verbose:  # a fresh build, to show the compiler's output
            build_fmu(scenario.structure, out, fmi=args.fmi, quiet=False)
            how = "built"
        else:
            cached = cached_fmu(scenario.structure, fmi=args.fmi)
            out.parent.mkdir(parents=True, exist_ok=True)
            if not (out.exists() and out.samefile(cached)):
                shutil.copyfile(cached, out)
            how = f"from the cache, {cached.parent}"
    except BuildError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    print(f"wrote {out} (FMI {args.fmi}.0 Co-Simulation, {scenario.device.rows} x {scenario.device.cols} "
          f"electrodes, {scenario.n_wires} wires; {how})")  # fmt: skip
    return 0


def _check_record_path(args) -> None:
    from twin.serve import check_record_path

    check_record_path(getattr(args, "record", None), args.no_record, getattr(args, "force", False))


def _check_names(names: list[str]) -> None:
    from twin.serve import check_names

    check_names(names)


def _check_controllers(names: list[str], scenario=None) -> None:
    """Known controllers, and the scenario's [controller] settings valid for the one it names."""
    from controller_service.registry import available, controller_class

    _check_names(names)
    for name in names:
        if name not in available():
            raise UsageError(f"unknown controller {name!r}; available: {', '.join(available())}")
    own = scenario.controller.get("name") if scenario is not None else None
    if own in names:
        try:
            controller_class(own).check_settings(scenario)
        except ValueError as exc:
            raise UsageError(f"{scenario.source}: {exc}") from None


def cmd_run(args) -> int:
    from twin.inprocess import run_in_process
    from twin.launcher import run_over_bus, scenario_argument

    scenario = _scenario(args.scenario)
    names = args.controller or [scenario.controller["name"]]
    _check_controllers(names, scenario)
    _check_record_path(args)
    if args.max_steps is not None and args.max_steps < 0:
        raise UsageError("--max-steps must be >= 0")
    progress = not args.json and sys.stderr.isatty()
    from twin.serve import check_wait_viewer, waiting_message

    check_wait_viewer(args.wait_viewer, args.foxglove)
    if args.foxglove is not None:
        if args.in_process:
            raise UsageError("--foxglove shows a run over the bus; leave out --in-process")
        if args.foxglove == 0:  # the twin runs in a child process: choose the free port here, to tell it
            import socket

            with socket.socket() as sock:
                sock.bind((args.foxglove_host, 0))
                args.foxglove = sock.getsockname()[1]
        url = f"ws://{args.foxglove_host}:{args.foxglove}"
        print(f"twin: Foxglove live view on {url}", file=sys.stderr)
        if args.wait_viewer is not None:  # the twin's own word on it stays in its log
            print(waiting_message(url, args.wait_viewer), file=sys.stderr, flush=True)
    if args.in_process and args.mode == "realtime":
        raise UsageError("--mode realtime paces a run over the bus; leave out --in-process")
    if args.in_process:
        if len(names) > 1:
            raise UsageError("an in-process run takes one controller; give several only for a run over the bus")
        summary = run_in_process(scenario, names[0], progress=progress, max_steps=args.max_steps).summary
    else:
        summary, code, err = run_over_bus(
            scenario, scenario_argument(args.scenario), names, record=args.record, no_record=args.no_record,
            failover=args.failover, max_steps=args.max_steps, progress=progress, foxglove=args.foxglove,
            foxglove_host=args.foxglove_host, mode=args.mode, wait_viewer_s=args.wait_viewer,
        )  # fmt: skip
        if summary is None:
            sys.stderr.write(err)
            print(f"error: the twin ended without a summary (exit code {code})", file=sys.stderr)
            return EXIT_USAGE if code == EXIT_USAGE else EXIT_ERROR
    print(summary.to_json() if args.json else summary.table())
    return 0


def _install_stop_handlers(stop) -> None:
    from twin.serve import stop_on_signals

    stop_on_signals(stop)


def _start_foxglove(args, topics: list[str]):
    from twin.serve import start_foxglove

    return start_foxglove(args.foxglove, args.foxglove_host, topics)


def add_foxglove_arguments(s, wait_viewer: bool = False) -> None:
    from twin.live import DEFAULT_PORT

    s.add_argument("--foxglove", type=int, nargs="?", const=DEFAULT_PORT, metavar="PORT",
                   help=f"serve the run live to Foxglove on a WebSocket (default port {DEFAULT_PORT}; 0: a free one)")
    s.add_argument("--foxglove-host", default="127.0.0.1", metavar="HOST",
                   help="address the Foxglove server listens on (default loopback; 0.0.0.0 exposes it to the network)")
    if wait_viewer:
        from twin.serve import DEFAULT_WAIT_VIEWER_S

        s.add_argument("--wait-viewer", type=float, nargs="?", const=DEFAULT_WAIT_VIEWER_S, metavar="S",
                       help="with --foxglove: start stepping once a viewer subscribes, or after S seconds without "
                            f"one (default {DEFAULT_WAIT_VIEWER_S:g})")  # fmt: skip


def cmd_serve(args) -> int:
    from twin.config import TwinConfig
    from twin.serve import serve

    config = TwinConfig.read(args.config) if args.config else TwinConfig.from_args(args)
    summary = serve(config)
    if summary is None:
        return EXIT_ERROR
    print(summary.to_json() if config.json else summary.table())
    return 0


def cmd_rig(args) -> int:
    from twin.rig import RigConfig, serve_rig

    config = RigConfig(scenario=args.scenario, truth=args.truth, device_id=args.device_id,
                       controllers=tuple(args.controller or ()), listen=tuple(args.listen or ()),
                       connect=tuple(args.connect or ()), zenoh_config=args.zenoh_config, secure=args.secure,
                       record=args.record, force=args.force, max_steps=args.max_steps,
                       start_timeout_s=args.start_timeout, command_timeout_s=args.command_timeout, fmu=args.fmu,
                       verbose=args.verbose)  # fmt: skip
    summary = serve_rig(config)
    if summary is None:
        return EXIT_ERROR
    print(summary.to_json() if args.json else summary.table())
    return 0


def cmd_shadow(args) -> int:
    import logging

    from nanowire_core.bus import DEFAULT_PORT, loopback_endpoint, open_session
    from nanowire_core.messages import check_name
    from twin.shadow_service import ShadowError, ShadowService

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="shadow: %(message)s")
    for name in (args.follow, args.shadow_id):
        if (why := check_name(name)) is not None:
            raise UsageError(why.replace("controller name", "id"))
    if args.horizon_steps < 1:
        raise UsageError("--horizon-steps must be at least 1")
    record = Path(args.record) if args.record else None
    if record is not None and record.exists() and not args.force:
        raise UsageError(f"{record} exists; pass --force to replace it")
    if args.secure:
        try:
            _use_secure(args, "shadow", args.shadow_id)
        except UsageError:
            _use_secure(args, "reader")
    model = _scenario(args.scenario) if args.scenario else None
    connect = args.connect or ([] if args.zenoh_config else [loopback_endpoint(DEFAULT_PORT)])
    live = _start_foxglove(args, []) if args.foxglove is not None else None
    try:
        with open_session(listen=_client_listen(args), connect=connect, config_file=args.zenoh_config) as session:
            service = ShadowService(session, args.follow, args.shadow_id, args.horizon_steps, record, args.fmu,
                                    once=args.once, device_timeout_s=args.device_timeout,
                                    estimator=None if args.no_estimator else "rls", model=model, live=live)  # fmt: skip
            _install_stop_handlers(service.stop)
            try:
                summary = service.run()
            except ShadowError as exc:
                print(f"error: {exc}", file=sys.stderr)
                return EXIT_ERROR
    finally:
        if live is not None:
            live.close()
    print(summary.to_json() if args.json else summary.table())
    return 0


def cmd_controller(args) -> int:
    import logging

    from controller_service.service import ControllerService, ServiceError
    from nanowire_core.bus import DEFAULT_PORT, Keys, loopback_endpoint, open_session

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="controller: %(message)s")
    _check_controllers([args.controller])
    _use_secure(args, "controller", args.controller)
    if args.step_budget is not None and not args.step_budget > 0:
        raise UsageError("--step-budget must be > 0")
    connect = args.connect or ([] if args.zenoh_config else [loopback_endpoint(DEFAULT_PORT)])
    twin_timeout = args.twin_timeout if args.twin_timeout is not None else (30.0 if args.once else None)
    with open_session(listen=_client_listen(args), connect=connect, config_file=args.zenoh_config) as session:
        service = ControllerService(args.controller, session, Keys(args.twin_id), twin_timeout_s=twin_timeout,
                                    once=args.once, step_budget_s=args.step_budget, limits=_limits(args),
                                    announce=lambda line: print(f"controller {args.controller}: {line}",
                                                                file=sys.stderr, flush=True))  # fmt: skip
        _install_stop_handlers(service.stop)
        try:
            return service.run()
        except ServiceError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return EXIT_ERROR


def _use_secure(args, kind: str, name: str | None = None) -> bool:
    """With --secure DIR, take the role's Zenoh configuration from DIR (as --zenoh-config)."""
    from twin.secure import SecureError, config_file

    if not getattr(args, "secure", None):
        return False
    if args.zenoh_config:
        raise UsageError("give --secure DIR or --zenoh-config FILE, not both")
    try:
        if kind == "reader":  # status: an observer, an operator or a controller may ask
            for k in ("observer", "operator", "controller"):
                try:
                    args.zenoh_config = str(config_file(args.secure, k, name))
                    return True
                except SecureError:
                    continue
            raise SecureError(f"{args.secure}: no observer, operator or controller configuration"
                              + (f" named {name!r}" if name else "; name one with --as NAME"))  # fmt: skip
        args.zenoh_config = str(config_file(args.secure, kind, name))
    except SecureError as exc:
        raise UsageError(str(exc)) from None
    return True


def _open_listen(endpoints: list[str]) -> list[str]:
    from twin.serve import open_listen

    return open_listen(endpoints)


def _limits(args):
    from twin.serve import limits

    return limits(getattr(args, "max_command_bytes", None))


def _client_listen(args) -> list[str]:
    """Processes other than the twin listen on a free loopback port only (open mode)."""
    return [] if args.zenoh_config else ["tcp/127.0.0.1:0"]


def _twin_session(args):
    from nanowire_core.bus import DEFAULT_PORT, loopback_endpoint, open_session

    args.connect = args.connect or ([] if args.zenoh_config else [loopback_endpoint(DEFAULT_PORT)])
    return open_session(listen=_client_listen(args), connect=args.connect, config_file=args.zenoh_config)


def _no_answer(args, key: str, selecting: bool = False) -> SystemExit:
    from twin.client import no_answer_message

    print("error: " + no_answer_message(args.twin_id, key, args.timeout, connect=args.connect,
                                        config_file=args.zenoh_config, secure_dir=getattr(args, "secure", None),
                                        selecting=selecting), file=sys.stderr)  # fmt: skip
    return SystemExit(EXIT_ERROR)


def _query_twin(args, key: str, payload: str | None):
    from twin.client import NoAnswer, ask

    try:
        with _twin_session(args) as session:
            return ask(session, key, payload, args.timeout)
    except NoAnswer:
        raise _no_answer(args, key) from None


def cmd_switch(args) -> int:
    from nanowire_core.bus import Keys
    from twin.client import NoAnswer, select_when_alive

    _check_names([args.name])
    if not args.wait >= 0:
        raise UsageError("--wait must be >= 0 seconds")
    _use_secure(args, "operator", args.as_name)
    try:
        with _twin_session(args) as session:
            reply = select_when_alive(session, Keys(args.twin_id), args.name, wait_s=args.wait, timeout_s=args.timeout,
                                      say=lambda text: print(f"twin: {text}", file=sys.stderr, flush=True))  # fmt: skip
    except NoAnswer as exc:
        raise _no_answer(args, exc.key, selecting=True) from None
    if args.json:
        print(json.dumps(reply))
    if not reply.get("ok"):
        if not args.json:
            print(f"error: {reply.get('error')}", file=sys.stderr)
        return EXIT_ERROR
    if not args.json:
        print(f"active controller: {reply['active']} (was {reply.get('previous')}), from step {reply['step']} on")
    return 0


def cmd_status(args) -> int:
    from nanowire_core.bus import Keys

    _use_secure(args, "reader", args.as_name)
    st = _query_twin(args, Keys(args.twin_id).control, None)
    if args.json:
        print(json.dumps(st))
        return 0
    try:
        print(f"twin {st['twin']}: {st['phase']}, scenario {st['scenario']}, {st['mode']}, step {st['step']}")
        print(f"active controller: {st['active'] or 'none'}; failover {'on' if st['failover'] else 'off'}")
        print(f"live controllers: {', '.join(st['alive']) or 'none'}")
        print(f"rejected messages: {st['rejected']}; dropped in overload: {st['dropped']}")
        if st.get("mutes"):
            now = ", ".join("names without a token" if n == "*" else n for n in st.get("muted", [])) or "none"
            print(f"diagnostics muted for flooding: {st['mutes']} times; now: {now} (what a muted peer sends is not counted)")
        if st.get("command_mutes"):
            now = ", ".join("every other controller" if n == "*" else n for n in st.get("commands_muted", [])) or "none"
            print(f"command keys muted for flooding: {st['command_mutes']} times; now: {now} "
                  f"(only the active controller's commands are heard meanwhile)")
    except (KeyError, TypeError):
        print(f"error: the status reply is not a twin's status: {json.dumps(st)[:200]}", file=sys.stderr)
        return EXIT_ERROR
    return 0


def _recording_path(arg: str) -> Path:
    path = Path(arg)
    if not path.exists():
        raise UsageError(f"{arg}: no such recording")
    return path


def cmd_info(args) -> int:
    from twin.recording import format_info, info

    try:
        d = info(_recording_path(args.recording))
    except (ValueError, OSError) as exc:
        raise UsageError(f"{args.recording}: cannot read the recording: {exc}") from None
    print(json.dumps(d) if args.json else format_info(d))
    return 0


def cmd_recover(args) -> int:
    from twin.recording import recover

    try:
        out = recover(_recording_path(args.recording), args.output, overwrite=args.force)
    except FileExistsError as exc:
        raise UsageError(f"{exc}; pass --force to replace it") from None
    except (ValueError, OSError) as exc:
        raise UsageError(f"{args.recording}: cannot recover: {exc}") from None
    from twin.recording import read_recording

    rec = read_recording(out)
    print(f"wrote {out}: {sum(rec.topics().values())} messages, {len(rec.states())} states, "
          f"{rec.duration_s:.2f} s")  # fmt: skip
    return 0


def cmd_plot(args) -> int:
    from twin.plot import RecordingError, animate_recording, check_film_path, plot_recording

    path = _recording_path(args.recording)
    try:
        if args.animate:
            check_film_path(args.animate)  # before the figure is drawn
        from twin.plot_shadow import is_shadow_recording, plot_shadow_recording

        if is_shadow_recording(path):
            out = plot_shadow_recording(path, args.output)
        else:
            out = plot_recording(path, args.output, snapshot_step=args.step)
        print(f"wrote {out}" + ("" if args.output else " (the figure, beside the recording; -o FILE.png to choose)"))
        if args.animate:
            film = animate_recording(path, args.animate, fps=args.fps, progress=sys.stderr.isatty())
            print(f"wrote {film}")
    except RecordingError as exc:
        raise UsageError(str(exc)) from None
    return 0


def cmd_replay(args) -> int:
    from nanowire_core.bus import DEFAULT_PORT, loopback_endpoint, open_session
    from twin.replay import replay, resimulate

    path = _recording_path(args.recording)
    if args.resimulate:
        try:
            result = resimulate(path)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        d = result.to_dict()
        if args.json:
            print(json.dumps(d))
        else:
            print(f"re-simulated {d['steps']} steps with the recording's FMU and commands")
            print(f"largest deviation from the recorded states: position {d['max_position_deviation_um']:.3g} um, "
                  f"heading {d['max_heading_deviation_rad']:.3g} rad, field {d['max_field_deviation_V_per_m']:.3g} V/m"
                  f" ({'identical' if d['identical'] else 'different'})")  # fmt: skip
        return 0
    if not args.rate > 0:
        raise UsageError("--rate must be > 0")
    if args.foxglove is not None:
        return _replay_to_foxglove(args, path)
    # In secure mode a replay speaks with the twin's identity, on the twin's endpoint (so not while
    # the twin runs): observers accept it; a controller serves no run without the twin's token.
    _use_secure(args, "twin")
    listen = args.listen or ([] if (args.zenoh_config or args.connect) else [loopback_endpoint(DEFAULT_PORT)])
    if not args.zenoh_config:
        _open_listen(listen)
    stopping = []
    _install_stop_handlers(lambda: stopping.append(True))
    with open_session(listen=listen, connect=args.connect, config_file=args.zenoh_config) as session:
        time.sleep(args.wait)  # give subscribers time to connect
        try:
            sent = replay(path, session, rate=args.rate, loop=args.loop, topics=args.topics, start_s=args.start,
                          stop=lambda: bool(stopping))  # fmt: skip
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    print(f"replayed {sent} messages")
    return 0


def _replay_to_foxglove(args, path) -> int:
    from twin.replay import replay_to_foxglove

    stopping = []
    _install_stop_handlers(lambda: stopping.append(True))
    live = _start_foxglove(args, [])
    try:
        sent = replay_to_foxglove(
            path, live, rate=args.rate, loop=args.loop, topics=args.topics, start_s=args.start,
            viewer_timeout_s=args.viewer_timeout, stop=lambda: bool(stopping),
            on_ready=lambda: print(f"twin: waiting up to {args.viewer_timeout:g} s for a Foxglove viewer",
                                   file=sys.stderr, flush=True),
        )  # fmt: skip
    except TimeoutError as exc:
        print(f"error: {exc}; connect Foxglove to {live.url} while the replay waits", file=sys.stderr)
        return EXIT_ERROR
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    finally:
        live.close()
    print(f"replayed {sent} messages to Foxglove")
    return 0


def cmd_layout(args) -> int:
    from twin.layout import foxglove_layout

    text = json.dumps(json.loads(foxglove_layout(_scenario(args.scenario), args.twin_id)), indent=2) + "\n"
    if args.output in (None, "-"):
        sys.stdout.write(text)
        return 0
    out = Path(args.output)
    if out.exists() and not args.force:
        raise UsageError(f"{out} exists; give --force to replace it")
    out.write_text(text)
    print(f"wrote {out}: in Foxglove, Layouts, Import from file", file=sys.stderr)
    return 0


def cmd_secure_init(args) -> int:
    from twin.secure import SecureError, credentials_in, init

    older = {p.resolve() for p in credentials_in(args.directory)}
    try:
        files = init(args.directory, args.controller, args.operator or [], args.observer or ["observer"],
                     twin_id=args.twin_id, listen=args.listen, connect=args.connect, tls=args.tls,
                     hosts=args.host or ["127.0.0.1", "localhost"], force=args.force, device=args.device,
                     shadows=args.shadow or [])  # fmt: skip
    except SecureError as exc:
        raise UsageError(str(exc)) from None
    print(f"wrote {len(files)} files to {args.directory} (readable by you only):")
    for f in files:
        print(f"  {f.name}")
    removed = sorted(older - {f.resolve() for f in files})
    if older:
        print("replaced the older credentials (restart every process that used them)"
              + (f"; removed {', '.join(str(p.relative_to(Path(args.directory).resolve())) for p in removed)}"
                 if removed else ""))  # fmt: skip
    serve, twin_id = ("twin serve SCENARIO", "")
    if args.device:
        serve, twin_id = "twin rig SCENARIO --truth TRUTH.toml", f" --twin-id {args.device}"
    print(f"start the {'device' if args.device else 'twin'} with '{serve} --secure {args.directory}' and each controller "
          f"with 'twin controller --controller NAME{twin_id} --secure {args.directory}'")  # fmt: skip
    return 0


def cmd_sweep(args) -> int:
    from twin.sweep import SpecError, format_summary, plot_report, run_sweep, summarise

    if args.target == "report":
        if not args.dir or not args.output:
            raise UsageError("usage: twin sweep report DIR -o FILE.png")
        try:
            out = plot_report(args.dir, args.output)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        print(f"wrote {out}")
        return 0
    if args.dir:
        raise UsageError(f"unexpected argument {args.dir!r}; the output directory is -o DIR")
    if args.workers is not None and args.workers < 1:
        raise UsageError("--workers must be >= 1")
    spec = Path(args.target)
    out = Path(args.output) if args.output else Path("sweeps") / spec.stem
    try:
        rows = run_sweep(spec, out, scheduler=args.scheduler, workers=args.workers, record=args.record,
                         progress=sys.stderr.isatty(), time_limit_s=args.time_limit)  # fmt: skip
    except SpecError as exc:
        raise UsageError(str(exc)) from None
    print(format_summary(summarise(rows)))
    errors = sum(1 for r in rows if r.get("error"))
    print(f"{len(rows)} cases in {out / 'results.csv'}" + (f"; {errors} with an error (see its column)" if errors else ""))
    return 0


# ---- parser ----


def cmd_calibrate(args) -> int:
    from twin.calibration.command import calibrate_command

    return calibrate_command(args, _scenario)


def build_parser() -> argparse.ArgumentParser:
    from twin.client import DEFAULT_SWITCH_WAIT_S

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
    s.add_argument("-v", "--verbose", action="store_true",
                   help="build afresh and show the CMake and compiler output (default: copy the cached build)")
    s.set_defaults(func=cmd_build_fmu)

    s = sub.add_parser("run", help="run a scenario: twin and controller processes over Zenoh, then a summary")
    s.add_argument("scenario", nargs="?", help="scenario file or bundled name (default: paper-mpc-4)")
    s.add_argument("--controller", action="append", metavar="NAME",
                   help="controller to run (default: the scenario's); repeat for standbys, the first is active")
    s.add_argument("--in-process", action="store_true", help="step plant and controller in one process, no bus")
    s.add_argument("--failover", action="store_true", help="fail over to a standby when the active controller dies")
    s.add_argument("--record", metavar="PATH", help="recording file (default recordings/<scenario>-<UTC>.mcap)")
    s.add_argument("--no-record", action="store_true", help="do not record")
    s.add_argument("--force", action="store_true", help="replace an existing --record file")
    s.add_argument("--max-steps", type=int, help="override the scenario's max_steps")
    s.add_argument("--mode", choices=("lockstep", "realtime"),
                   help="override the scenario's mode (realtime: the run takes its simulated time, so that a "
                        "viewer or a switch can follow it)")
    add_foxglove_arguments(s, wait_viewer=True)
    s.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    s.set_defaults(func=cmd_run)

    s = sub.add_parser("serve", help="run the twin service: the plant FMU on the bus")
    s.add_argument("scenario", nargs="?", help="scenario file or bundled name (default: paper-mpc-4)")
    add_bus_arguments(s, listen_default=True)
    s.add_argument("--controller", action="append", metavar="NAME",
                   help="controllers to expect, in order of preference (default: the scenario's)")
    s.add_argument("--failover", action="store_true", help="fail over to another live controller on loss")
    s.add_argument("--mode", choices=("lockstep", "realtime"), help="override the scenario's mode")
    s.add_argument("--command-timeout", type=float, metavar="S", help="watchdog (default: scenario's command_timeout_s)")
    s.add_argument("--start-timeout", type=float, default=60.0, metavar="S",
                   help="how long to wait for the first controller (default 60)")
    s.add_argument("--max-steps", type=int, help="override the scenario's max_steps")
    s.add_argument("--fmu", metavar="PATH", help="use this plant FMU instead of building one")
    s.add_argument("--record", metavar="PATH", help="recording file (default recordings/<scenario>-<UTC>.mcap)")
    s.add_argument("--no-record", action="store_true", help="do not record")
    s.add_argument("--force", action="store_true", help="replace an existing --record file")
    s.add_argument("--max-command-bytes", type=int, metavar="N",
                   help="largest command payload accepted (default 65536); larger ones are rejected")
    add_foxglove_arguments(s, wait_viewer=True)
    s.add_argument("--no-scene", action="store_true",
                   help="leave the Foxglove scene, log and errors channels out of the recording and live view")
    s.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    s.add_argument("--publish-applied", action="store_true",
                   help="put the command applied at each step on <prefix>/command, for 'twin shadow' to follow")
    s.add_argument("-v", "--verbose", action="store_true", help="log events")
    s.add_argument("--config", metavar="FILE",
                   help="the whole configuration as one JSON file (as 'twin run' writes it for its twin); "
                        "the other options are then ignored")
    s.set_defaults(func=cmd_serve)

    s = sub.add_parser("rig", help="a stand-in device: a hidden truth behind the device protocol, on its own clock",
                       description="Speak the device protocol (docs/device.md) as a real rig would: step the plant "
                       "FMU with the truth's wire parameters on a wall clock at the scenario's dt, measure through "
                       "the scenario's [sensing] camera, apply each command [amplifier] latency_steps late, change "
                       "the wires at each [[drift]] step, publish the applied command, and answer the scenario "
                       "query with the NOMINAL scenario. Controllers connect with --twin-id DEVICE.")  # fmt: skip
    s.add_argument("scenario", help="the nominal scenario: file or bundled name")
    s.add_argument("--truth", required=True, metavar="TRUTH.toml",
                   help="[[wires]] zeta_par_V, zeta_perp_V, epsilon, kappa (one table per wire; missing keys "
                        "the scenario's), [amplifier] latency_steps, [[drift]] step, wire (from 0), *_factor")
    s.add_argument("--device-id", default="rig0", metavar="NAME", help="the device's id in the key space (default rig0)")
    s.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on (default: loopback, the bus's default port)")
    s.add_argument("--connect", action="append", metavar="ENDPOINT", help="endpoint to connect to")
    s.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration (router, TLS, auth)")
    s.add_argument("--secure", metavar="DIR", help="secure mode: the device's credentials from DIR "
                   "('twin secure init DIR --device NAME ...')")
    s.add_argument("--controller", action="append", metavar="NAME",
                   help="controllers to expect, in order of preference (default: the scenario's)")
    s.add_argument("--max-steps", type=int, help="override the scenario's max_steps")
    s.add_argument("--start-timeout", type=float, default=60.0, metavar="S",
                   help="how long to wait for the first controller (default 60)")
    s.add_argument("--command-timeout", type=float, metavar="S",
                   help="a command older than this gives way to zero volts (default: scenario's command_timeout_s)")
    s.add_argument("--fmu", metavar="PATH", help="use this plant FMU instead of building one")
    s.add_argument("--record", metavar="PATH", help="record the run (States, truth, applied commands, events)")
    s.add_argument("--force", action="store_true", help="replace an existing --record file")
    s.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    s.add_argument("-v", "--verbose", action="store_true", help="log events")
    s.set_defaults(func=cmd_rig)

    s = sub.add_parser("shadow", help="follow a device (or a twin): predict it, learn it, say when it drifts",
                       description="Take the device's scenario, its States and the commands it applied; keep a plant "
                       "FMU on each measured pose and publish one-step and K-step predictions, their residuals, "
                       "online estimates of the wires' parameters (rls) and a drift event naming a wire whose "
                       "residuals the noise model does not explain, under nanowire/<shadow-id>/shadow/... and "
                       "nanowire/<shadow-id>/events. Follow a twin with 'twin serve --mode realtime "
                       "--publish-applied'.")  # fmt: skip
    s.add_argument("--follow", required=True, metavar="DEVICE", help="the device's (or twin's) id in the key space")
    s.add_argument("--shadow-id", default="shadow0", metavar="ID", help="the shadow's own id (default shadow0)")
    s.add_argument("--horizon-steps", type=int, default=10, metavar="K",
                   help="the longer prediction's steps (default 10: one second at 10 steps/s)")
    s.add_argument("--record", metavar="PATH", help="record the device's States, commands and events and "
                   "everything the shadow publishes")
    s.add_argument("--force", action="store_true", help="replace an existing --record file")
    s.add_argument("--no-estimator", action="store_true", help="predict with the scenario's parameters only")
    s.add_argument("--scenario", metavar="FILE", help="predict with this scenario (a calibrated one, from "
                   "'twin calibrate') instead of the one the device tells; the same device and wires")
    s.add_argument("--once", action="store_true", help="stop when the device's run finishes")
    s.add_argument("--device-timeout", type=float, default=30.0, metavar="S",
                   help="how long to wait for the device's scenario (default 30)")
    s.add_argument("--fmu", metavar="PATH", help="use this plant FMU instead of building one")
    add_foxglove_arguments(s)
    s.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="endpoint to connect to (default tcp/127.0.0.1:7447)")
    s.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration (router, TLS, auth)")
    s.add_argument("--secure", metavar="DIR", help="secure mode: the shadow's credentials from DIR "
                   "('twin secure init DIR --shadow NAME ...'; else an observer's)")
    s.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    s.add_argument("-v", "--verbose", action="store_true", help="log what the shadow does")
    s.set_defaults(func=cmd_shadow)

    s = sub.add_parser("controller", help="run a controller service on the bus")
    s.add_argument("--controller", required=True, metavar="NAME", help="registered controller name")
    add_bus_arguments(s)
    s.add_argument("--once", action="store_true", help="serve one run, then exit (default: serve runs until stopped)")
    s.add_argument("--twin-timeout", type=float, metavar="S",
                   help="how long to wait for a twin (default: forever; 30 s with --once)")
    s.add_argument("--step-budget", type=float, metavar="S",
                   help="time budget of one step; an overrun is answered with the last plan or zero volts "
                        "(default: 2 s in lockstep, half of dt in realtime)")
    s.add_argument("-v", "--verbose", action="store_true", help="log progress")
    s.set_defaults(func=cmd_controller)

    s = sub.add_parser("switch", help="make another live controller active from the next step on")
    s.add_argument("name", help="controller name")
    add_bus_arguments(s)
    s.add_argument("--as", dest="as_name", metavar="NAME", help="with --secure: the operator to act as")
    s.add_argument("--timeout", type=float, default=5.0, metavar="S", help="how long to wait for the twin's answer")
    s.add_argument("--wait", type=float, default=DEFAULT_SWITCH_WAIT_S, metavar="S",
                   help="how long to wait for a controller that is still starting, e.g. compiling "
                        f"(default {DEFAULT_SWITCH_WAIT_S:g}; 0: refuse at once)")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_switch)

    s = sub.add_parser("status", help="the twin's state, the live controllers and which is active")
    add_bus_arguments(s)
    s.add_argument("--as", dest="as_name", metavar="NAME", help="with --secure: the user to ask as")
    s.add_argument("--timeout", type=float, default=5.0, metavar="S")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_status)
    s = sub.add_parser("secure", help="secure mode: credentials and access rules for the bus")
    ssub = s.add_subparsers(dest="secure_command", metavar="ACTION", required=True)
    s = ssub.add_parser("init", help="write a users file and one Zenoh configuration per role into DIR",
                        description="Write random passwords and one Zenoh configuration per role (the twin, "
                        "each controller, operators, observers) into DIR, readable by their owner only. "
                        "Give each process its own files.")  # fmt: skip
    s.add_argument("directory", metavar="DIR")
    s.add_argument("--controller", action="append", required=True, metavar="NAME",
                   help="a controller that may command the twin (repeat for several)")
    s.add_argument("--operator", action="append", metavar="NAME", help="a user who may switch controllers")
    s.add_argument("--observer", action="append", metavar="NAME", help="a read-only user (default: observer)")
    s.add_argument("--tls", action="store_true", help="mutual TLS on every link (a CA and a certificate per role)")
    s.add_argument("--listen", metavar="ENDPOINT", help="where the twin listens (default tcp/127.0.0.1:7447, "
                   "tls/127.0.0.1:7447 with --tls; tls/0.0.0.0:7447 for other machines)")
    s.add_argument("--connect", metavar="ENDPOINT", help="where the others connect (default: the listen endpoint)")
    s.add_argument("--host", action="append", metavar="NAME",
                   help="with --tls: a host name or IP the certificates are valid for (repeat; default 127.0.0.1, localhost)")
    s.add_argument("--twin-id", default="twin0", help="twin id in the key space (default twin0)")
    s.add_argument("--device", metavar="NAME", help="the listening process is this device ('twin rig', a lab's "
                   "rig; its id in the key space) instead of the twin")
    s.add_argument("--shadow", action="append", metavar="NAME",
                   help="a shadow that reads the device's keys and says things only under nanowire/NAME")
    s.add_argument("--force", action="store_true",
                   help="replace the credentials DIR holds (new passwords; the older role files are removed)")
    s.set_defaults(func=cmd_secure_init)

    s = sub.add_parser("sweep", help="run a campaign of cases on Dask and summarise it; 'sweep report' plots one",
                       description="twin sweep SPEC.toml [-o DIR]: expand the spec into cases (scenario x controller), "
                       "run each in process on a Dask cluster, append one row per case to DIR/results.csv (a rerun "
                       "resumes) and print success rates with 95 % Wilson intervals. twin sweep report DIR -o FILE.png "
                       "plots success and steps against wire count.")  # fmt: skip
    s.add_argument("target", metavar="SPEC.toml | report", help="the sweep spec, or 'report'")
    s.add_argument("dir", nargs="?", metavar="DIR", help="with report: the sweep's output directory")
    s.add_argument("-o", "--output", metavar="DIR | FILE.png",
                   help="the output directory (default sweeps/<spec name>); with report: the plot")
    s.add_argument("--scheduler", metavar="ADDRESS", help="join a running Dask scheduler, e.g. tcp://host:8786 "
                   "(default: a local cluster of worker processes)")
    s.add_argument("--workers", type=int, metavar="N", help="worker processes of the local cluster (default: one per core)")
    s.add_argument("--record", action="store_true", help="keep each case's MCAP recording in DIR/recordings")
    s.add_argument("--time-limit", type=float, metavar="S", help="per case, overriding the spec's time_limit_s")
    s.set_defaults(func=cmd_sweep)

    s = sub.add_parser("info", help="what a recording holds: duration, topics, scenario, events, result")
    s.add_argument("recording")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_info)

    s = sub.add_parser("recover", help="write a complete recording from the .part of a crashed run")
    s.add_argument("recording", help="the .part file")
    s.add_argument("-o", "--output", help="output file (default: the name without .part)")
    s.add_argument("--force", action="store_true", help="replace an existing output")
    s.set_defaults(func=cmd_recover)

    s = sub.add_parser("plot", help="plot a recording: layout and trajectories, errors, voltages, field")
    s.add_argument("recording")
    s.add_argument("-o", "--output", metavar="FILE.png",
                   help="the figure: layout, errors, voltages, field (default: the recording's name with .png, beside it)")
    s.add_argument("--step", type=int, help="step of the field snapshot (default: mid-run)")
    s.add_argument("--animate", metavar="FILE.gif|FILE.mp4", help="also a film of the run (MP4 needs imageio-ffmpeg)")
    s.add_argument("--fps", type=int, default=20, help="frames per second of the film (default 20)")
    s.set_defaults(func=cmd_plot)

    s = sub.add_parser("layout", help="write a Foxglove layout for a twin's channels: scene, errors, voltages, log")
    s.add_argument("scenario", nargs="?", help="scenario whose chip the camera frames (default: paper-mpc-4)")
    s.add_argument("-o", "--output", metavar="FILE", help="layout file to write (default: stdout)")
    s.add_argument("--twin-id", default="twin0", help="twin id in the key space (default twin0)")
    s.add_argument("--force", action="store_true", help="replace an existing FILE")
    s.set_defaults(func=cmd_layout)

    s = sub.add_parser("replay", help="publish a recording on the bus (or to Foxglove) with its timing, or re-simulate it")
    s.add_argument("recording")
    s.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1: real time)")
    s.add_argument("--loop", action="store_true", help="start over at the end")
    s.add_argument("--topics", nargs="+", metavar="T", help="only these topics (full key or suffix, e.g. state)")
    s.add_argument("--start", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    s.add_argument("--wait", type=float, default=0.5, metavar="S", help="wait for subscribers before sending")
    s.add_argument("--resimulate", action="store_true",
                   help="re-drive the attached FMU with the recorded commands and report the deviation")
    s.add_argument("--json", action="store_true", help="with --resimulate: print the result as JSON")
    add_foxglove_arguments(s)
    s.add_argument("--viewer-timeout", type=float, default=300.0, metavar="S",
                   help="with --foxglove: how long to wait for a viewer before giving up (default 300)")
    add_bus_arguments(s, listen_default=True)
    s.set_defaults(func=cmd_replay)

    s = sub.add_parser("calibrate", help="estimate the wires' parameters from a recording, or --plan an excitation run")
    s.add_argument("recording", nargs="?", help="the recording (a twin's, a device's or a shadow's)")
    s.add_argument("--plan", metavar="SCENARIO", help="write the scenario of a run that excites every parameter")
    s.add_argument("-o", "--output", metavar="FILE.toml",
                   help="scenario to write (default: <recording>-calibrated.toml, or <scenario>-excitation.toml)")
    s.add_argument("--steps", type=int, default=300, help="with --plan: the run's steps (default 300)")
    s.add_argument("--twin-id", help="the twin or device whose States to use, when the recording holds several")
    s.add_argument("--horizon", type=int, default=1, metavar="K", help="fit the model's predictions K steps ahead (default 1)")
    s.add_argument("--force", action="store_true", help="replace an existing FILE")
    s.set_defaults(func=cmd_calibrate)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    try:
        return args.func(args)
    except (UsageError, ConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into e.g. head
        sys.stdout = open(os.devnull, "w")
        return 0


def entry() -> None:
    """The ``twin`` command (and ``python -m twin.cli``): main, then an exit that skips the
    interpreter's finalisation. Zenoh's threads may still reach into Python while it finalises (a
    handler dropped as their runtime stops); Python 3.11 ends such a thread with pthread_exit, which
    Rust's unwinding cannot pass, and the process aborts ("FATAL: exception not rethrown") after its
    work is done: a controller whose run had ended was once reported as crashed that way. What the
    finalisation would do first still happens: other threads joined, exit handlers run, output
    flushed."""
    try:
        code = main()
    except SystemExit as exc:  # argparse's --help and usage errors
        code = exc.code
    except BaseException:  # noqa: BLE001 - as the interpreter would: the traceback and exit code 1
        traceback.print_exc()
        code = 1
    if not isinstance(code, int):
        if code is not None:
            print(code, file=sys.stderr)
        code = 0 if code is None else 1
    for t in threading.enumerate():
        if t is not threading.main_thread() and not t.daemon:
            t.join()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # closed, or a pipe whose reader has gone
            pass
    os._exit(code)


if __name__ == "__main__":
    entry()
