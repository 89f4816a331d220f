"""The bus messages (UTF-8 JSON, SI units): one typed struct each, strict decoders, encoders, and
the checks a command must pass before it is applied.

Each message (State, Command, Event, Diagnostics, a shadow's Prediction, Residual and
ShadowEstimate, Selection, Summary, Status, the selection's replies and the Rejected record) is one struct below, for encoding as well as decoding; the
recording's JSON Schemas are made from them, and docs/design.md's table lists their fields.

Every payload that arrives over the bus is hostile until decoded here. The decoders are typed
(msgspec), so a payload is refused before anything is built from it when it is over its size
limit, is not UTF-8 JSON, does not match its schema (unknown keys, except inside an event's free
detail; wrong types; nesting that the schema does not allow), holds an integer beyond 2^53 or a number that does not fit a finite
float64. No decoder raises anything but ``MessageRejected``; its text is the reason recorded.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass
from typing import Annotated, Any, Generic, Literal, TypedDict, TypeVar

import msgspec
import numpy as np
from msgspec import UNSET, UnsetType

AC_SCALE_MAX = 10.0
MAX_INT = 2**53  # integers beyond this lose precision in a float64, as JavaScript readers hold them
RECORDED_HEAD_BYTES = 1024  # a rejected payload is recorded as its first KiB, its length and SHA-256

# A controller name is the last chunk of its command key: no Zenoh wildcards or separators, and
# not one of the twin's own names.
NAME_PATTERN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}")
RESERVED_NAMES = frozenset({"safe", "rejected", "twin"})


@dataclass(frozen=True)
class Limits:
    """Size limits of incoming payloads, bytes. The schemas bound everything else."""

    command_bytes: int = 64 * 1024
    state_bytes: int = 1024 * 1024  # a State grows with the wires: 1 MiB holds thousands
    event_bytes: int = 64 * 1024
    diagnostics_bytes: int = 32 * 1024  # with an estimate: 8 numbers per wire
    query_bytes: int = 4 * 1024
    scenario_bytes: int = 1024 * 1024

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 64:
                raise ValueError(f"limit {name} must be an integer of at least 64 bytes")


DEFAULT_LIMITS = Limits()


class MessageRejected(ValueError):
    """A payload that is not used; str() is the reason, as recorded."""


Int53 = Annotated[int, msgspec.Meta(ge=0, le=MAX_INT)]
SignedInt53 = Annotated[int, msgspec.Meta(ge=-MAX_INT, le=MAX_INT)]
Name = Annotated[str, msgspec.Meta(min_length=1, max_length=64)]
PerWire = Annotated[list[float], msgspec.Meta(max_length=4096)]
Detail = TypeVar("Detail")


# ---- the messages: each one struct, for encoding, decoding and the recording's JSON Schema ----
# The recorded schemas are generated from these (twin.recording.schemas): a docstring is the
# schema's description. A field added here is a field of the message everywhere.


class State(msgspec.Struct, forbid_unknown_fields=True, omit_defaults=True):
    """State of step k: wire poses and the field at each wire, SI units."""

    step: Int53
    t_s: float
    x_m: list[float]
    y_m: list[float]
    theta_rad: list[float]
    field_V_per_m: list[tuple[float, float]]
    detected: list[bool] | None = None  # with a camera: which wires this frame found


class Command(msgspec.Struct, forbid_unknown_fields=True):
    """Electrode voltages (row-major, rows*cols values) for step k."""

    controller: Name
    step: Int53
    u_V: Annotated[list[float], msgspec.Meta(max_length=4096)]
    ac_scale: float = 1.0


class Event(msgspec.Struct, Generic[Detail], forbid_unknown_fields=True):
    """Switch, timeout, rejection, collision, finish, ...: what happened at a step, and its detail."""

    kind: Annotated[str, msgspec.Meta(max_length=64)]
    step: SignedInt53
    t_s: float
    detail: Detail


class EventDetail(msgspec.Struct):
    """What a controller reads of an event's detail; the rest of a detail is skipped unread."""

    active: str | None = None
    controller: str | None = None


FreeDetail = dict[str, Any]  # the detail as sent and recorded: its content depends on the kind


class Estimate(msgspec.Struct, forbid_unknown_fields=True):
    """An estimator's per-wire zeta_par, zeta_perp (V), epsilon, kappa and their standard
    deviations (name_std); updates: measured steps learnt from."""

    updates: Int53
    zeta_par: PerWire
    zeta_par_std: PerWire
    zeta_perp: PerWire
    zeta_perp_std: PerWire
    epsilon: PerWire
    epsilon_std: PerWire
    kappa: PerWire
    kappa_std: PerWire


class Diagnostics(msgspec.Struct, forbid_unknown_fields=True):
    """One controller solve: time, cost, solver status, whether the command is the fallback, the
    solver worker's restarts, and an estimator's estimate."""

    controller: Name
    step: SignedInt53
    solve_time_s: float
    cost: float | None = None
    status: Annotated[str, msgspec.Meta(max_length=1024)] = "ok"
    fallback: bool = False
    worker_restarts: Int53 = 0
    estimate: Estimate | None | UnsetType = UNSET  # unset: not sent at all


class Prediction(msgspec.Struct, forbid_unknown_fields=True):
    """A shadow's prediction of the device's measured poses at ``step``, from the poses
    ``horizon`` steps before through the commands the device applied since, with the parameters
    of ``model`` ("nominal": the scenario's; "estimated": the shadow's online estimates): for one
    step the measured poses, for more the shadow's estimate of them; horizon 0 is that estimate."""

    shadow: Name
    step: Int53
    horizon: Int53
    model: Literal["nominal", "estimated"]
    x_m: PerWire
    y_m: PerWire
    theta_rad: PerWire


class Residual(msgspec.Struct, forbid_unknown_fields=True):
    """Measured minus predicted poses at ``step`` (heading wrapped to -pi..pi), per wire; ``valid``:
    the wire was detected at both ends, so the residual says something of the model."""

    shadow: Name
    step: Int53
    horizon: Int53
    model: Literal["nominal", "estimated"]
    dx_m: PerWire
    dy_m: PerWire
    dtheta_rad: PerWire
    valid: Annotated[list[bool], msgspec.Meta(max_length=4096)]


class ShadowEstimate(msgspec.Struct, forbid_unknown_fields=True):
    """A shadow's online estimate of the device's wire parameters after the State of ``step``."""

    shadow: Name
    step: Int53
    estimate: Estimate


class Selection(msgspec.Struct, forbid_unknown_fields=True):
    """The query that selects the active controller."""

    select: Name


class Received(msgspec.Struct):
    """A refused payload, bounded: its first KiB as text, its length and SHA-256."""

    head: str
    bytes: Int53
    sha256: str

    @classmethod
    def of(cls, raw: bytes) -> Received:
        return cls(raw[:RECORDED_HEAD_BYTES].decode("utf-8", "backslashreplace"), len(raw),
                   hashlib.sha256(raw).hexdigest())  # fmt: skip


class Rejected(msgspec.Struct):
    """A message the twin refused: the reason, the key it came on, and the payload recorded
    bounded (its first KiB as text, its length and SHA-256)."""

    reason: str
    key: str
    controller: str | None  # the key's last chunk, cut to 64 characters and "..."
    step: SignedInt53 | None
    received: Received


class SolveMs(TypedDict):
    median: float | None
    p95: float | None
    max: float | None


class Summary(msgspec.Struct, omit_defaults=True):
    """Final result of the run."""

    scenario: str
    controller: str
    steps: Int53
    success: bool
    final_error_um: list[float]
    max_final_error_um: float
    sim_time_s: float
    wall_s: float
    solve_ms: SolveMs
    recording: str | None = None  # where the run was recorded, in the summary `twin serve` prints
    error: str | None = None  # why the run ended early (the plant failed), when it did


class Status(msgspec.Struct):
    """The twin's answer to a status query on ``control``."""

    twin: str
    scenario: str
    mode: str
    phase: Literal["starting", "running", "finished"]
    step: Int53
    running: bool
    finished: bool
    active: str | None
    alive: list[str]
    failover: bool
    rejected: Int53
    dropped: Int53
    replayed: Int53 = 0  # commands and diagnostics put by `twin replay`, neither applied nor recorded
    # diagnostics subscribers muted so far, and those muted now ("*": names without a liveliness
    # token): what a muted peer sends never reaches the twin, so `rejected` and `dropped` leave it out
    mutes: Int53 = 0
    muted: list[str] = []
    # command keys muted so far, and those muted now (a controller's name, "*": every key but the
    # active controller's): while any is, only the active controller's commands reach the twin
    command_mutes: Int53 = 0
    commands_muted: list[str] = []


class Switched(msgspec.Struct):
    """The twin's answer to a selection it took: the controller active from ``step`` on."""

    ok: Literal[True]
    active: str
    previous: str | None
    step: Int53


class Refused(msgspec.Struct):
    """The twin's answer to a query it cannot take."""

    ok: Literal[False]
    error: str


_DECODERS = {t: msgspec.json.Decoder(t) for t in (Command, State, Event[EventDetail], Diagnostics, Selection)}
_encoder = msgspec.json.Encoder()


def _decode(payload: bytes, kind: type, limit: int, what: str):
    if len(payload) > limit:
        raise MessageRejected(f"{what} of {len(payload)} bytes is over the limit of {limit} bytes")
    try:
        return _DECODERS[kind].decode(payload)
    except msgspec.ValidationError as exc:
        text = str(exc).replace("Number out of range", "number beyond float64 or the allowed range")
        raise MessageRejected(f"{what} does not match its schema: {text}") from None
    except msgspec.DecodeError as exc:
        raise MessageRejected(f"{what} is not valid UTF-8 JSON: {exc}") from None
    except RecursionError:
        raise MessageRejected(f"{what} is nested too deeply") from None
    except Exception as exc:  # a decoder must never take the process with it
        raise MessageRejected(f"{what} cannot be decoded: {type(exc).__name__}") from None


# ---- commands ----


@dataclass(frozen=True)
class CommandMessage:
    controller: str
    step: int
    u_V: list[float]  # as decoded: finite floats, one per electrode once checked
    ac_scale: float


def check_voltages(u, n_electrodes: int, u_bound: float) -> str | None:
    """The reason voltages cannot be applied, or None when they can."""
    try:
        a = np.asarray(u, dtype=float)
    except (TypeError, ValueError, OverflowError):
        return "u_V must be a list of numbers"
    if a.ndim != 1 or a.size != n_electrodes:
        return f"u_V must hold {n_electrodes} values (one per electrode), got shape {list(a.shape)}"
    if not np.all(np.isfinite(a)):
        return "u_V holds NaN or infinite values"
    over = np.flatnonzero(np.abs(a) > u_bound)
    if over.size:
        j = int(over[0])
        return f"u_V[{j}] = {a[j]:g} V is beyond the bound of {u_bound:g} V"
    return None


def voltages_ok(u, n_electrodes: int, u_bound: float) -> bool:
    """check_voltages' verdict, fast for the few values of a command (NaN fails every comparison)."""
    values = u.tolist() if isinstance(u, np.ndarray) else u
    return len(values) == n_electrodes and all(-u_bound <= v <= u_bound for v in values)


def decode_command(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> CommandMessage:
    """A Command that matches the schema (not yet checked against a device)."""
    c = _decode(payload, Command, limits.command_bytes, "command")
    if not c.u_V:
        raise MessageRejected("command does not match its schema: u_V is empty")
    return CommandMessage(c.controller, c.step, c.u_V, c.ac_scale)


def check_command(cmd: CommandMessage, n_electrodes: int, u_bound: float) -> None:
    """Raises MessageRejected when the command cannot be applied to this device."""
    if not voltages_ok(cmd.u_V, n_electrodes, u_bound):
        raise MessageRejected(check_voltages(cmd.u_V, n_electrodes, u_bound))
    if not (math.isfinite(cmd.ac_scale) and 0.0 <= cmd.ac_scale <= AC_SCALE_MAX):
        raise MessageRejected(f"ac_scale must be a number in 0..{AC_SCALE_MAX:g}")


def parse_command(payload: bytes, n_electrodes: int, u_bound: float,
                  limits: Limits = DEFAULT_LIMITS) -> CommandMessage:  # fmt: skip
    """Decode and check a Command; raises MessageRejected with the reason."""
    cmd = decode_command(payload, limits)
    check_command(cmd, n_electrodes, u_bound)
    return cmd


def encode_command(controller: str, step: int, u_V: np.ndarray, ac_scale: float = 1.0) -> bytes:
    return _encoder.encode(Command(controller, int(step), np.asarray(u_V, dtype=float).tolist(), float(ac_scale)))


# ---- states ----


@dataclass(frozen=True)
class StateMessage:
    step: int
    t_s: float
    x_m: np.ndarray
    y_m: np.ndarray
    theta_rad: np.ndarray
    detected: np.ndarray | None = None


def decode_state(payload: bytes, n_wires: int | None = None, limits: Limits = DEFAULT_LIMITS) -> StateMessage:
    """A State with finite numbers and, given n_wires, one pose per wire."""
    s = _decode(payload, State, limits.state_bytes, "state")
    n = len(s.x_m)
    if not (len(s.y_m) == len(s.theta_rad) == len(s.field_V_per_m) == n):
        raise MessageRejected("state: x_m, y_m, theta_rad and field_V_per_m must have one entry per wire")
    if n_wires is not None and n != n_wires:
        raise MessageRejected(f"state holds {n} wires, the scenario {n_wires}")
    if s.detected is not None and len(s.detected) != n:
        raise MessageRejected("state: detected must have one entry per wire")
    # Every decoded number is finite already: JSON has no NaN or infinity, and a number beyond
    # float64 is refused by the decoder.
    detected = None if s.detected is None else np.asarray(s.detected, dtype=bool)
    return StateMessage(s.step, s.t_s, np.asarray(s.x_m), np.asarray(s.y_m), np.asarray(s.theta_rad), detected)


def encode_state(step: int, t_s: float, outputs: np.ndarray, detected: np.ndarray | None = None) -> bytes:
    """State message from the plant outputs (5, n): x, y, theta, Ex, Ey (and, measured by a
    camera, which wires it detected)."""
    return _encoder.encode(
        State(int(step), float(t_s), outputs[0].tolist(), outputs[1].tolist(), outputs[2].tolist(),
               list(zip(outputs[3].tolist(), outputs[4].tolist())),
               None if detected is None else [bool(v) for v in detected])  # fmt: skip
    )


# ---- events, diagnostics, queries ----


@dataclass(frozen=True)
class EventMessage:
    kind: str
    step: int
    active: str | None
    controller: str | None


def decode_event(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> EventMessage:
    e = _decode(payload, Event[EventDetail], limits.event_bytes, "event")
    return EventMessage(e.kind, e.step, e.detail.active, e.detail.controller)


def encode_json(message: Any) -> bytes:
    """Any message the twin or a controller sends (a message struct, or dicts, lists, numbers);
    non-finite floats are refused, so nothing on the bus is JSON that strict readers cannot read
    (msgspec itself would write them as null)."""
    return _encoder.encode(_check_finite(message))


def _check_finite(message: Any) -> Any:
    if isinstance(message, float) and not math.isfinite(message):
        raise ValueError(f"non-finite number {message!r} in an outgoing message")
    if isinstance(message, dict):
        for v in message.values():
            _check_finite(v)
    elif isinstance(message, (list, tuple)):
        for v in message:
            _check_finite(v)
    elif isinstance(message, msgspec.Struct):
        for name in message.__struct_fields__:
            _check_finite(getattr(message, name))
    return message


@dataclass(frozen=True)
class DiagnosticsMessage:
    controller: str
    step: int
    solve_time_s: float


def decode_diagnostics(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> DiagnosticsMessage:
    d = _decode(payload, Diagnostics, limits.diagnostics_bytes, "diagnostics")
    if not (math.isfinite(d.solve_time_s) and d.solve_time_s >= 0):
        raise MessageRejected("diagnostics: solve_time_s must be a finite number >= 0")
    return DiagnosticsMessage(d.controller, d.step, d.solve_time_s)


def decode_select(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> str:
    """The controller name of a ``{"select": NAME}`` query."""
    return _decode(payload, Selection, limits.query_bytes, "selection").select


def decode_json(payload: bytes, limit: int, what: str) -> Any:
    """Free-form JSON within a size limit (the scenario): the caller validates the content."""
    if len(payload) > limit:
        raise MessageRejected(f"{what} of {len(payload)} bytes is over the limit of {limit} bytes")
    try:
        return msgspec.json.decode(payload)
    except RecursionError:
        raise MessageRejected(f"{what} is nested too deeply") from None
    except Exception as exc:
        raise MessageRejected(f"{what} is not valid JSON: {exc}") from None


# ---- names and bounded records of what was refused ----


def check_name(name: str) -> str | None:
    """Why name cannot be a controller's name on the bus, or None when it can."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        return (f"controller name {name!r} must be 1-64 letters, digits, '_', '-' or '.', "
                "starting with a letter, digit or '_'")  # fmt: skip
    if name in RESERVED_NAMES:
        return f"controller name {name!r} is reserved by the twin"
    return None


def bounded_payload(raw: bytes) -> dict:
    """What is recorded of a refused payload (``Received``) as a dict."""
    return msgspec.structs.asdict(Received.of(raw))
