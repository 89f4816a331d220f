"""What a twin is built from, as one typed value: `twin serve` makes it from its flags, `twin run`
hands it to the twin it starts (as a JSON file, not as flags turned back into strings), and tests
build a twin from it the same way."""

from __future__ import annotations

from pathlib import Path

import msgspec

from nanowire_core.bus import DEFAULT_TWIN_ID


class UsageError(Exception):
    """Bad input from the user: printed without a traceback, exit code 2."""


class TwinConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    scenario: str | None = None  # a bundled name or a TOML file; None: the default scenario
    controllers: tuple[str, ...] = ()  # expected, in order of preference (default: the scenario's)
    failover: bool = False
    mode: str | None = None  # overrides the scenario's [run] mode
    max_steps: int | None = None  # overrides the scenario's [run] max_steps
    record: str | None = None  # the recording's path (default recordings/<scenario>-<UTC>.mcap)
    force: bool = False  # replace an existing record file
    no_record: bool = False
    foxglove: int | None = None  # the live view's port (0: a free one)
    foxglove_host: str = "127.0.0.1"
    no_scene: bool = False
    secure: str | None = None  # the credentials' folder ('twin secure init')
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    zenoh_config: str | None = None
    twin_id: str = DEFAULT_TWIN_ID
    command_timeout_s: float | None = None  # the watchdog (default: the mode's)
    start_timeout_s: float = 60.0
    max_command_bytes: int | None = None
    fmu: str | None = None  # this plant FMU instead of the cached build
    json: bool = False  # the summary as one JSON object
    verbose: bool = False
    publish_applied: bool = False  # put the applied command on <p>/command, for a shadow that follows
    wait_viewer_s: float | None = None  # with foxglove: start stepping once a viewer subscribes, or after this

    @classmethod
    def from_args(cls, args) -> TwinConfig:
        """From `twin serve`'s parsed flags (names as argparse makes them)."""
        return cls(scenario=args.scenario, controllers=tuple(args.controller or ()), failover=args.failover,
                   mode=args.mode, max_steps=args.max_steps, record=args.record, force=args.force,
                   no_record=args.no_record, foxglove=args.foxglove, foxglove_host=args.foxglove_host,
                   no_scene=args.no_scene, secure=args.secure, listen=tuple(args.listen or ()),
                   connect=tuple(args.connect or ()), zenoh_config=args.zenoh_config, twin_id=args.twin_id,
                   command_timeout_s=args.command_timeout, start_timeout_s=args.start_timeout,
                   max_command_bytes=args.max_command_bytes, fmu=args.fmu, json=args.json,
                   verbose=args.verbose, publish_applied=args.publish_applied,
                   wait_viewer_s=args.wait_viewer)  # fmt: skip

    def write(self, path: Path) -> Path:
        path.write_bytes(msgspec.json.encode(self))
        return path

    @classmethod
    def read(cls, path: Path | str) -> TwinConfig:
        try:
            return msgspec.json.decode(Path(path).read_bytes(), type=cls)
        except OSError as exc:
            raise UsageError(f"{path}: cannot read the twin's configuration: {exc.strerror}") from None
        except msgspec.DecodeError as exc:
            raise UsageError(f"{path}: not a twin configuration: {exc}") from None
