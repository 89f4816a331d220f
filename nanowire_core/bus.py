"""Zenoh sessions and the key space.

Sessions are peers with multicast scouting off and explicit endpoints: by default the twin
listens on a free loopback port and controllers and tools connect to it. ``--zenoh-config FILE``
(JSON5) takes a full Zenoh configuration instead, for a router, TLS or authentication.
"""

from __future__ import annotations

import json
import secrets
import socket
from dataclasses import dataclass
from pathlib import Path

import zenoh

DEFAULT_TWIN_ID = "twin0"
# Every payload on the bus is UTF-8 JSON and says so, so that generic Zenoh tools decode it.
JSON = zenoh.Encoding.APPLICATION_JSON


class ConfigError(ValueError):
    """A Zenoh configuration file that cannot be used; the message says why."""
DEFAULT_PORT = 7447
# The Zenoh attachment of every message `twin replay` puts: a live twin and its recording can tell
# a replayed message from a live one on the same key (is_replayed).
REPLAY_ATTACHMENT = b'{"replay": true}'
MAX_MESSAGE_BYTES = 4 * 1024 * 1024  # above every payload limit of nanowire_core.messages


@dataclass(frozen=True)
class Keys:
    """The key space of one twin (the README's table, "The bus")."""

    twin: str = DEFAULT_TWIN_ID

    @property
    def prefix(self) -> str:
        return f"nanowire/{self.twin}"

    @property
    def state(self) -> str:
        return f"{self.prefix}/state"

    @property
    def command(self) -> str:
        """Recording-only channel of the commands the twin applied, one per step."""
        return f"{self.prefix}/command"

    def command_for(self, controller: str) -> str:
        """Where controller puts its commands: the key names the sender, so access control can
        bind it to an identity."""
        return f"{self.prefix}/command/{controller}"

    @property
    def commands(self) -> str:
        return f"{self.prefix}/command/*"

    @property
    def rejected(self) -> str:
        """Recording-only channel of the commands that were not applied, with their reasons."""
        return f"{self.prefix}/command/rejected"

    @property
    def events(self) -> str:
        return f"{self.prefix}/events"

    # Derived from the messages above for recordings and the Foxglove view; never on the bus.
    @property
    def truth(self) -> str:
        """The plant's true poses, recorded beside States measured by a camera."""
        return f"{self.prefix}/truth"

    @property
    def scene(self) -> str:
        """foxglove.SceneUpdate: electrodes, wires, trails, targets and field arrows."""
        return f"{self.prefix}/scene"

    @property
    def log(self) -> str:
        """foxglove.Log: the events as log lines."""
        return f"{self.prefix}/log"

    @property
    def errors(self) -> str:
        """Each wire's distance to its target per step."""
        return f"{self.prefix}/errors"

    # A shadow's own channels (twin shadow), under the shadow's id.
    @property
    def shadow_prediction(self) -> str:
        return f"{self.prefix}/shadow/prediction"

    @property
    def shadow_residual(self) -> str:
        return f"{self.prefix}/shadow/residual"

    @property
    def shadow_estimate(self) -> str:
        return f"{self.prefix}/shadow/estimate"

    def diagnostics(self, controller: str) -> str:
        return f"{self.prefix}/diagnostics/{controller}"

    @property
    def all_diagnostics(self) -> str:
        return f"{self.prefix}/diagnostics/*"

    @property
    def summary(self) -> str:
        return f"{self.prefix}/summary"

    @property
    def scenario(self) -> str:
        return f"{self.prefix}/scenario"

    @property
    def select(self) -> str:
        """Queryable for ``{"select": NAME}``: its own key, so access control can keep it to operators."""
        return f"{self.prefix}/control/select"

    @property
    def control(self) -> str:
        return f"{self.prefix}/control"

    @property
    def alive_twin(self) -> str:
        return f"{self.prefix}/alive/twin"

    def alive_controller(self, name: str) -> str:
        return f"{self.prefix}/alive/controller/{name}"

    @property
    def alive_controllers(self) -> str:
        return f"{self.prefix}/alive/controller/*"

    def controller_from_alive_key(self, key: str) -> str:
        return str(key).rsplit("/", 1)[-1]


def is_replayed(sample) -> bool:
    """Whether a received sample was put by `twin replay` (by its attachment)."""
    attachment = sample.attachment
    return attachment is not None and attachment.to_bytes() == REPLAY_ATTACHMENT


def new_zid() -> str:
    """A random Zenoh id: 128 bits in hex, without the leading zero Zenoh refuses."""
    return f"{secrets.randbelow(2**128 - 2**124) + 2**124:032x}"


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free now on host."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def loopback_endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


# Zenoh's own default listens on every interface; where nothing else is said, a session here
# listens on loopback only.
_ZENOH_DEFAULT_LISTEN = zenoh.Config().get_json("listen/endpoints")
LOOPBACK_LISTEN = {"router": [loopback_endpoint(DEFAULT_PORT)], "peer": ["tcp/127.0.0.1:0"]}


def make_config(
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """A peer configuration with explicit endpoints and no multicast scouting.

    With config_file, that file (JSON5, Zenoh's own format) is the base; listen/connect given
    here are added on top of it. Without listen endpoints (here or in the file) a session
    listens on a free loopback port, never on every interface as Zenoh would.
    """
    if config_file:
        try:
            conf = zenoh.Config.from_file(str(config_file))
        except Exception as exc:  # zenoh raises its own error types
            raise ConfigError(f"{config_file}: not a valid Zenoh JSON5 configuration: {exc}") from None
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if not config_file:
        # Controllers often start before the twin listens: retry soon rather than back off to seconds.
        conf.insert_json5("connect/retry", '{"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}')
    # The transport refuses any message above this before it reaches the application. Zenoh checks
    # it only when it reassembles fragments: shared memory, which Zenoh turns on for every large
    # message between two processes of one machine, would hand over any size; it stays off.
    conf.insert_json5("transport/link/rx/max_message_size", str(MAX_MESSAGE_BYTES))
    conf.insert_json5("transport/shared_memory/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif conf.get_json("listen/endpoints") == _ZENOH_DEFAULT_LISTEN:
        conf.insert_json5("listen/endpoints", json.dumps(LOOPBACK_LISTEN))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


def open_session(
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    config_file: str | Path | None = None,
) -> zenoh.Session:
    """Open a session; use it with ``with`` so it is closed on exit."""
    return zenoh.open(make_config(listen, connect, config_file))


def add_bus_arguments(parser, listen_default: bool = False) -> None:
    """The --twin-id, --listen, --connect and --zenoh-config options every bus command takes."""
    parser.add_argument("--twin-id", default=DEFAULT_TWIN_ID, help=f"twin id in the key space (default {DEFAULT_TWIN_ID})")
    if listen_default:
        parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                            help=f"endpoint to listen on (default tcp/127.0.0.1:{DEFAULT_PORT})")  # fmt: skip
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help=f"endpoint to connect to (default tcp/127.0.0.1:{DEFAULT_PORT})"
                        if not listen_default else "endpoint to connect to")  # fmt: skip
    parser.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration (router, TLS, auth)")
    parser.add_argument("--secure", metavar="DIR",
                        help="secure mode: this role's credentials and access rules from DIR ('twin secure init')")
