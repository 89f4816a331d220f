"""A twin assembled from its configuration: scenario, recorder, live view, session and service.

`twin serve` calls ``serve`` with the configuration it parsed from its flags, and so does the twin
that `twin run` starts (with the configuration it wrote for it); tests build a twin the same way.
"""

from __future__ import annotations

import logging
import re
import signal
import sys
import time
from contextlib import ExitStack
from pathlib import Path

from twin.config import TwinConfig, UsageError
from twin.summary import RunSummary


def load(config: TwinConfig):
    """The scenario, with the configuration's overrides."""
    from nanowire_core.scenario import DEFAULT_SCENARIO, ScenarioError, load_scenario

    try:
        scenario = load_scenario(config.scenario or DEFAULT_SCENARIO)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    run = {k: v for k, v in (("mode", config.mode), ("max_steps", config.max_steps)) if v is not None}
    try:
        return scenario.with_changes(run=run) if run else scenario
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None


def check_names(names) -> None:
    from nanowire_core.messages import check_name

    for name in names:
        reason = check_name(name)
        if reason:
            raise UsageError(reason)


def check_record_path(record: str | None, no_record: bool, force: bool) -> None:
    """An existing recording is never overwritten by accident."""
    if record and not no_record and Path(record).exists() and not force:
        raise UsageError(f"{record} exists: pass --force to replace it, or choose another --record path")


def limits(max_command_bytes: int | None):
    from nanowire_core.messages import Limits

    try:
        return Limits(command_bytes=max_command_bytes) if max_command_bytes else Limits()
    except ValueError as exc:
        raise UsageError(f"--max-command-bytes: {exc}") from None


def open_listen(endpoints) -> list[str]:
    """Open mode listens on loopback only: anything else needs credentials (--secure) or a
    configuration of one's own (--zenoh-config)."""
    for ep in endpoints:
        if not re.fullmatch(r"(tcp|udp|tls|quic)/(127\.\d+\.\d+\.\d+|localhost|\[::1\]):\d+", ep):
            raise UsageError(f"--listen {ep}: open mode listens on loopback only (e.g. tcp/127.0.0.1:7447); "
                             "for other machines use --secure DIR (see docs/security.md)")  # fmt: skip
    return list(endpoints)


def live_topics(keys, controllers) -> list[str]:
    """The channels a live view advertises from the start, so a viewer can subscribe at once."""
    return [keys.state, keys.command, keys.events, keys.summary, keys.scene, keys.log, keys.errors,
            *(keys.diagnostics(name) for name in controllers)]  # fmt: skip


def start_foxglove(port: int, host: str, topics: list[str]):
    from twin.live import FoxgloveError, FoxgloveLive

    if not 0 <= port <= 65535:
        raise UsageError(f"--foxglove {port}: a port is 0-65535 (0 picks a free one)")
    try:
        live = FoxgloveLive(port, host=host, topics=topics)
    except FoxgloveError as exc:
        raise UsageError(str(exc)) from None
    print(f"twin: Foxglove live view on ws://{host}:{live.port} "
          "(Foxglove: Open connection, Foxglove WebSocket)", file=sys.stderr, flush=True)  # fmt: skip
    return live


DEFAULT_WAIT_VIEWER_S = 300.0  # --wait-viewer without a number


def check_wait_viewer(wait_viewer_s: float | None, foxglove: int | None) -> None:
    if wait_viewer_s is None:
        return
    if foxglove is None:
        raise UsageError("--wait-viewer waits for a Foxglove viewer: give --foxglove [PORT] too")
    if not wait_viewer_s > 0:
        raise UsageError("--wait-viewer S: the longest wait in seconds, > 0")


def waiting_message(url: str, wait_s: float) -> str:
    return (f"twin: waiting up to {wait_s:g} s for a Foxglove viewer: open {url} in Foxglove (Open connection, "
            "Foxglove WebSocket); the run starts when it subscribes")  # fmt: skip


def viewer_gate(live, url: str, wait_s: float):
    """A start gate for the twin: open once a viewer has subscribed to a channel, or after wait_s
    (the run then goes on without one); each outcome said once on stderr."""
    print(waiting_message(url, wait_s), file=sys.stderr, flush=True)
    deadline = time.monotonic() + wait_s

    def is_open() -> bool:
        if live.wait_for_viewer(0):
            print("twin: a viewer subscribed; the run starts", file=sys.stderr, flush=True)
            return True
        if time.monotonic() >= deadline:
            print(f"twin: no viewer subscribed within {wait_s:g} s; the run starts without one", file=sys.stderr,
                  flush=True)  # fmt: skip
            return True
        return False

    return is_open


def _zenoh_config(config: TwinConfig) -> str | None:
    """The role's Zenoh configuration: from the credentials' folder in secure mode."""
    if not config.secure:
        return config.zenoh_config
    if config.zenoh_config:
        raise UsageError("give --secure DIR or --zenoh-config FILE, not both")
    from twin.secure import SecureError, config_file

    try:
        return str(config_file(config.secure, "twin"))
    except SecureError as exc:
        raise UsageError(str(exc)) from None


def stop_on_signals(stop) -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop())


def serve(config: TwinConfig) -> RunSummary | None:
    """Run the twin of the configuration to its end; the summary (its ``recording`` set), or None
    when the run could not start (the reason on stderr)."""
    from nanowire_core.bus import DEFAULT_PORT, Keys, loopback_endpoint, make_config, open_session
    from plant_fmu.build import cached_fmu
    from twin.camera import camera_for
    from twin.service import TwinService, TwinStartError

    logging.basicConfig(level=logging.INFO if config.verbose else logging.WARNING, format="twin: %(message)s")
    scenario = load(config)
    # expected controllers run elsewhere: they need not be registered in this process
    names = list(config.controllers) or [scenario.controller["name"]]
    check_names(names)
    check_record_path(config.record, config.no_record, config.force)
    check_wait_viewer(config.wait_viewer_s, config.foxglove)
    lim = limits(config.max_command_bytes)
    zenoh_config = _zenoh_config(config)
    fmu = Path(config.fmu) if config.fmu else cached_fmu(scenario.structure)
    listen = list(config.listen) or ([] if zenoh_config else [loopback_endpoint(DEFAULT_PORT)])
    if not zenoh_config:
        open_listen(listen)
    make_config(listen, list(config.connect), zenoh_config)  # a bad configuration fails before any file is made
    keys = Keys(config.twin_id)
    truth = camera_for(scenario) is not None
    with ExitStack() as stack:
        live = recorder = gate = None
        if config.foxglove is not None:
            live = start_foxglove(config.foxglove, config.foxglove_host,
                                  live_topics(keys, names) + ([keys.truth] if truth else []))  # fmt: skip
            stack.callback(live.close)
            if config.wait_viewer_s is not None:
                gate = viewer_gate(live, f"ws://{config.foxglove_host}:{live.port}", config.wait_viewer_s)
        if not config.no_record:
            from twin.recording import Recorder, default_path

            path = Path(config.record) if config.record else default_path(scenario.name)
            recorder = Recorder(path, scenario.to_dict(), metadata={"command": "serve", "controllers": ",".join(names),
                                "twin_id": config.twin_id}, fmu_path=fmu, flush_interval_s=0.5)  # fmt: skip
            stack.callback(recorder.close)
        outputs = None
        if recorder is not None or live is not None:
            from twin.outputs import RunOutputs

            outputs = RunOutputs(scenario, keys, [recorder, live], scene=not config.no_scene, truth=truth)
        if config.secure:
            print(f"twin: secure mode: users, passwords and access rules from {config.secure}", file=sys.stderr)
        elif not zenoh_config:
            print(f"twin: open mode on {', '.join(listen)}: any process that reaches it may command this twin; "
                  "use --secure DIR for credentials and access control", file=sys.stderr)  # fmt: skip
        with open_session(listen=listen, connect=list(config.connect), config_file=zenoh_config) as session:
            service = TwinService(scenario, session, keys, controllers=names, failover=config.failover,
                                  recorder=outputs, fmu_path=fmu, command_timeout_s=config.command_timeout_s,
                                  start_timeout_s=config.start_timeout_s, limits=lim,
                                  publish_applied=config.publish_applied, start_gate=gate)  # fmt: skip
            stop_on_signals(service.stop)
            try:
                summary = service.run()
            except TwinStartError as exc:
                print(f"error: {exc}", file=sys.stderr)
                return None
            time.sleep(0.2)  # let the summary and finish event leave before the session closes
    if recorder is not None:
        summary.recording = str(recorder.path)
    return summary
