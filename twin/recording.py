"""Recording every run to MCAP, reading recordings back, recovering crashed ones.

One MCAP file holds one run: every message of the key space (``nanowire/<twin>/state``,
``.../command``, ``.../command/rejected``, ``.../events``, ``.../diagnostics/<controller>``,
``.../summary``) on a channel named by its full Zenoh key, UTF-8 JSON (message encoding ``json``)
with a JSON Schema per channel (schema encoding ``jsonschema``), so Foxglove and any MCAP tool can
open it. Beside the messages the file keeps what is needed to reproduce the run:

- metadata ``scenario``: ``{"json": <the scenario as JSON>}``, the same sections and keys as the TOML;
- metadata ``versions``: python, numpy, fmpy, casadi, eclipse-zenoh, mcap, nanowire-twin;
- metadata ``run``: free key/value strings from the caller (host, command line, twin id, ...);
- metadata ``error``: written only when the recorder's ``with`` block ends with an exception;
- the plant FMU as an attachment (media type ``application/x-fmu+zip``).

Crash safety. The recorder writes to ``<path>.part`` and renames it to ``<path>`` when closed, so a
file without ``.part`` is always complete. Messages are collected in small chunks, and at least once
per ``flush_interval_s`` (checked on every ``write()``, and by ``maybe_flush()`` for callers that are
idle) the open chunk is closed and written to the operating system. A process killed outright
therefore loses at most the last interval: ``read_recording`` reads a truncated ``.part`` up to its
last complete record, and ``recover`` turns it into a complete file.

Typical use::

    with Recorder(default_path(scenario.name), scenario.to_dict(), fmu_path=fmu) as rec:
        rec.write("nanowire/twin0/state", state)
    rec = read_recording(path)
    rec.states()[-1]["x_m"]
"""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import json
import os
import platform
import re
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from twin import scene as _scene

__all__ = [
    "ATTACHMENT_MEDIA_TYPE_FMU",
    "PART_SUFFIX",
    "Recorder",
    "Recording",
    "SCHEMAS",
    "SCHEMA_NAMES",
    "default_path",
    "format_info",
    "info",
    "read_recording",
    "recover",
    "schema_for",
    "schema_key",
]

PART_SUFFIX = ".part"
ATTACHMENT_MEDIA_TYPE_FMU = "application/x-fmu+zip"
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
KEY_PREFIX = "nanowire/"

_DRAFT = "https://json-schema.org/draft/2020-12/schema"
_NUMBER = {"type": "number"}
_NUMBERS = {"type": "array", "items": _NUMBER}

# JSON Schemas of the messages, keyed by the topic suffix after ``nanowire/<twin>/``.
# Extra properties are allowed so that a message may grow a field without breaking old readers.
SCHEMAS: dict[str, dict] = {
    "state": {
        "$schema": _DRAFT,
        "title": "nanowire.State",
        "description": "State of step k: wire poses and the field at each wire, SI units.",
        "type": "object",
        "properties": {
            "step": {"type": "integer", "minimum": 0},
            "t_s": _NUMBER,
            "x_m": _NUMBERS,
            "y_m": _NUMBERS,
            "theta_rad": _NUMBERS,
            "field_V_per_m": {
                "type": "array",
                "items": {"type": "array", "items": _NUMBER, "minItems": 2, "maxItems": 2},
            },
            "detected": {"type": "array", "items": {"type": "boolean"}},
        },
        "required": ["step", "t_s", "x_m", "y_m", "theta_rad", "field_V_per_m"],
    },
    "command": {
        "$schema": _DRAFT,
        "title": "nanowire.Command",
        "description": "Electrode voltages (row-major, rows*cols values) for step k.",
        "type": "object",
        "properties": {
            "controller": {"type": "string"},
            "step": {"type": "integer", "minimum": 0},
            "u_V": _NUMBERS,
            "ac_scale": _NUMBER,
        },
        "required": ["controller", "step", "u_V", "ac_scale"],
    },
    "command/rejected": {
        "$schema": _DRAFT,
        "title": "nanowire.RejectedCommand",
        "description": "A message the twin refused: the reason, the key it came on, and the payload "
                       "recorded bounded (its first KiB as text, its length and SHA-256).",
        "type": "object",
        "properties": {
            "reason": {"type": "string"},
            "key": {"type": "string"},
            "received": {
                "type": "object",
                "properties": {
                    "head": {"type": "string"},
                    "bytes": {"type": "integer", "minimum": 0},
                    "sha256": {"type": "string"},
                },
                "required": ["head", "bytes", "sha256"],
            },
            "controller": {"type": ["string", "null"]},
            "step": {"type": ["integer", "null"]},
        },
        "required": ["reason", "received", "controller", "step"],
    },
    "events": {
        "$schema": _DRAFT,
        "title": "nanowire.Event",
        "description": "Switch, timeout, rejection, collision, finish, ...",
        "type": "object",
        "properties": {
            "kind": {"type": "string"},
            "step": {"type": "integer"},
            "t_s": _NUMBER,
            "detail": {"type": "object"},
        },
        "required": ["kind", "step", "t_s", "detail"],
    },
    "diagnostics": {
        "$schema": _DRAFT,
        "title": "nanowire.Diagnostics",
        "description": "One controller solve: time, cost and solver status.",
        "type": "object",
        "properties": {
            "controller": {"type": "string"},
            "step": {"type": "integer"},
            "solve_time_s": _NUMBER,
            "cost": {"type": ["number", "null"]},
            "status": {"type": "string"},
            "estimate": {
                "type": "object",
                "description": "An estimator's per-wire zeta_par, zeta_perp (V), epsilon, kappa and "
                               "their standard deviations (name_std); updates: measured steps learnt from.",
                "properties": {k: _NUMBERS for k in ("zeta_par", "zeta_perp", "epsilon", "kappa")}
                | {f"{k}_std": _NUMBERS for k in ("zeta_par", "zeta_perp", "epsilon", "kappa")}
                | {"updates": {"type": "integer", "minimum": 0}},
            },
        },
        "required": ["controller", "step", "solve_time_s", "cost", "status"],
    },
    "summary": {
        "$schema": _DRAFT,
        "title": "nanowire.Summary",
        "description": "Final result of the run.",
        "type": "object",
        "properties": {
            "scenario": {"type": "string"},
            "controller": {"type": "string"},
            "steps": {"type": "integer", "minimum": 0},
            "success": {"type": "boolean"},
            "final_error_um": _NUMBERS,
            "max_final_error_um": _NUMBER,
            "sim_time_s": _NUMBER,
            "wall_s": _NUMBER,
            "solve_ms": {
                "type": "object",
                "properties": {
                    "median": {"type": ["number", "null"]},
                    "p95": {"type": ["number", "null"]},
                    "max": {"type": ["number", "null"]},
                },
                "required": ["median", "p95", "max"],
            },
        },
        "required": [
            "scenario", "controller", "steps", "success", "final_error_um",
            "max_final_error_um", "sim_time_s", "wall_s", "solve_ms",
        ],
    },
}

# With a camera ([sensing]) the State holds measured poses and the plant's own go here: recorded
# for analysis and resimulation, never on the bus.
SCHEMAS["truth"] = {**SCHEMAS["state"], "title": "nanowire.Truth",
                    "description": "The plant's true poses of step k, when the State holds a camera's."}

# The channels derived for Foxglove (twin.scene): its well-known scene and log types, and errors.
SCHEMAS.update({"scene": _scene.SCENE_SCHEMA, "log": _scene.LOG_SCHEMA, "errors": _scene.ERRORS_SCHEMA})

# MCAP schema record names (what Foxglove shows as the type of a topic).
SCHEMA_NAMES: dict[str, str] = {k: v["title"] for k, v in SCHEMAS.items()}
_ANY_SCHEMA_NAME = "any"

_VERSION_PACKAGES = ("numpy", "fmpy", "casadi", "eclipse-zenoh", "mcap", "nanowire-twin")


def schema_key(topic: str) -> str | None:
    """The ``SCHEMAS`` key of a full topic, or None for a topic outside the key space.

    ``nanowire/twin0/state`` -> ``"state"``; ``nanowire/twin0/diagnostics/mpc`` -> ``"diagnostics"``.
    """
    if not topic.startswith(KEY_PREFIX):
        return None
    parts = topic[len(KEY_PREFIX):].split("/", 1)
    if len(parts) != 2 or not parts[0]:
        return None
    suffix = parts[1]
    if suffix in SCHEMAS:
        return suffix
    if suffix.startswith("diagnostics/") and len(suffix) > len("diagnostics/"):
        return "diagnostics"
    return None


def schema_for(topic: str) -> tuple[str, dict]:
    """The schema name and JSON Schema of a topic ("any" and {} outside the key space)."""
    key = schema_key(topic)
    if key is None:
        return _ANY_SCHEMA_NAME, {}
    return SCHEMA_NAMES[key], SCHEMAS[key]


# ---- JSON ------------------------------------------------------------------------------------


def _json_default(o: Any) -> Any:
    # numpy arrays and scalars (duck-typed, so numpy need not be imported here), paths, times
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "item"):
        return o.item()
    if isinstance(o, (Path, _dt.date, _dt.time)):
        return o.isoformat() if not isinstance(o, Path) else str(o)
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    raise TypeError(f"object of type {type(o).__name__} is not JSON serialisable")


def _dumps(obj: Any) -> str:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False, ensure_ascii=False,
                      default=_json_default)


# ---- versions --------------------------------------------------------------------------------


def software_versions() -> dict[str, str]:
    """Versions of the software a run depends on; "unknown" for what is not installed."""
    out = {"python": platform.python_version()}
    for name in _VERSION_PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "unknown"
    if out["nanowire-twin"] == "unknown":
        try:  # running from a source tree that is not installed
            from twin import __version__

            out["nanowire-twin"] = __version__
        except ImportError:
            pass
    return out


def _compression() -> CompressionType:
    # the writer refuses a compression whose module is missing; lz4 is fast and Foxglove reads it
    try:
        import lz4.frame  # noqa: F401

        return CompressionType.LZ4
    except ImportError:
        pass
    try:
        import zstandard  # noqa: F401

        return CompressionType.ZSTD
    except ImportError:
        return CompressionType.NONE


def _library_id() -> str:
    v = software_versions()
    return f"nanowire-twin/{v['nanowire-twin']}; mcap-python/{v['mcap']}"


def _flush_writer(writer: Writer) -> None:
    """Close the open chunk (if it holds a message) and hand everything buffered to the stream.

    ``Writer.flush()`` does exactly that in current mcap releases. Older ones finalise a chunk only
    when it outgrows ``chunk_size`` or at ``finish()`` and have no public way to end it early; for
    them the two private steps of ``flush()`` are called directly, the smallest hook that works.
    """
    if hasattr(writer, "flush"):
        writer.flush()
        return
    writer._Writer__finalize_chunk()  # type: ignore[attr-defined]
    writer._Writer__flush()  # type: ignore[attr-defined]


def _part_path(path: Path) -> Path:
    return path.with_name(path.name + PART_SUFFIX)


# ---- writing ---------------------------------------------------------------------------------


class Recorder:
    """Writes one run to an MCAP file; a context manager, safe to use from several threads.

    :param path: the final file; while recording the data goes to ``<path>.part``.
    :param scenario: the scenario as a dict (``Scenario.to_dict()``; an object with ``to_dict`` is
        accepted too), stored as metadata ``scenario``.
    :param metadata: extra key/value strings, stored as metadata ``run``.
    :param fmu_path: the plant FMU, stored as an attachment under its file name.
    :param chunk_size: bytes of messages per MCAP chunk before it is written.
    :param flush_interval_s: the open chunk is written out at least this often while messages
        arrive (and on ``maybe_flush()``), bounding what a crash can lose.
    """

    def __init__(
        self,
        path: Path | str,
        scenario: Mapping[str, Any] | Any,
        metadata: Mapping[str, Any] | None = None,
        fmu_path: Path | str | None = None,
        chunk_size: int = 64 * 1024,
        flush_interval_s: float = 1.0,
    ):
        if hasattr(scenario, "to_dict") and not isinstance(scenario, Mapping):
            scenario = scenario.to_dict()
        if flush_interval_s < 0:
            raise ValueError(f"flush_interval_s must be >= 0, got {flush_interval_s}")
        self.path = Path(path)
        self.part_path = _part_path(self.path)
        self.flush_interval_s = float(flush_interval_s)
        scenario_json = _dumps(dict(scenario))
        fmu_data = Path(fmu_path).read_bytes() if fmu_path is not None else None

        self._lock = threading.RLock()
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._counts: dict[str, int] = {}
        self._closed = False
        self._dirty = False

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.part_path, "wb")
        try:
            self._writer = Writer(self._fh, chunk_size=int(chunk_size), compression=_compression())
            self._writer.start(profile="", library=_library_id())
            self._writer.add_metadata("scenario", {"json": scenario_json})
            self._writer.add_metadata("versions", software_versions())
            self._writer.add_metadata(
                "run", {str(k): str(v) for k, v in (metadata or {}).items()})
            if fmu_data is not None:
                fmu = Path(fmu_path)  # type: ignore[arg-type]
                self._writer.add_attachment(
                    create_time=fmu.stat().st_mtime_ns,
                    log_time=time.time_ns(),
                    name=fmu.name,
                    media_type=ATTACHMENT_MEDIA_TYPE_FMU,
                    data=fmu_data,
                )
            self._flush_locked()
        except BaseException:
            self._fh.close()
            self.part_path.unlink(missing_ok=True)
            raise

    # -- context manager

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None and not self._closed:
            try:
                self.add_metadata("error", {
                    "type": exc_type.__name__,
                    "message": str(exc),
                    "traceback": "".join(traceback.format_exception(exc_type, exc, tb))[-4000:],
                })
            except Exception:
                pass  # the file must still be closed; the original exception propagates
        self.close()

    # -- state

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        with self._lock:
            return dict(self._counts)

    # -- writing

    def write(
        self,
        topic: str,
        message: Mapping[str, Any],
        log_time_ns: int | None = None,
        publish_time_ns: int | None = None,
    ) -> None:
        """Record one message on ``topic`` (a full key such as ``nanowire/twin0/state``).

        ``log_time_ns`` defaults to now (ns since the Unix epoch), ``publish_time_ns`` to
        ``log_time_ns``. Raises ``ValueError`` for a message that is not valid JSON (NaN, infinity).
        """
        try:
            data = _dumps(message)
        except ValueError as e:
            raise ValueError(f"message on {topic} is not valid JSON: {e}") from None
        self.write_raw(topic, data.encode("utf-8"), log_time_ns, publish_time_ns)

    def write_raw(
        self,
        topic: str,
        payload: bytes,
        log_time_ns: int | None = None,
        publish_time_ns: int | None = None,
    ) -> None:
        """Record an already encoded JSON message as it is (the caller vouches that it is JSON):
        the twin records what it published or received without encoding it twice."""
        if log_time_ns is None:
            log_time_ns = time.time_ns()
        if publish_time_ns is None:
            publish_time_ns = log_time_ns
        with self._lock:
            self._check_open()
            channel_id = self._channels.get(topic)
            if channel_id is None:
                channel_id = self._register(topic)
            seq = self._sequence[channel_id]
            self._sequence[channel_id] = seq + 1
            self._writer.add_message(
                channel_id=channel_id,
                log_time=int(log_time_ns),
                data=payload,
                publish_time=int(publish_time_ns),
                sequence=seq & 0xFFFFFFFF,
            )
            self._counts[topic] = self._counts.get(topic, 0) + 1
            self._dirty = True
            self._maybe_flush_locked()

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Add a metadata record (values are stored as strings)."""
        with self._lock:
            self._check_open()
            self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})
            self._flush_locked()

    def add_attachment(self, name: str, data: bytes,
                       media_type: str = "application/octet-stream") -> None:
        """Add an attachment, e.g. a further input file of the run."""
        with self._lock:
            self._check_open()
            now = time.time_ns()
            self._writer.add_attachment(create_time=now, log_time=now, name=name,
                                        media_type=media_type, data=bytes(data))
            self._flush_locked()

    def maybe_flush(self) -> bool:
        """Write the open chunk out if the flush interval has passed; True if it flushed."""
        with self._lock:
            if self._closed:
                return False
            return self._maybe_flush_locked()

    def flush(self) -> None:
        """Write the open chunk and everything buffered to the operating system now."""
        with self._lock:
            self._check_open()
            self._flush_locked()

    def close(self) -> None:
        """Finish the file (summary, indexes, footer) and rename ``.part`` to the final name.
        Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
                self._fh.flush()
                os.fsync(self._fh.fileno())
            finally:
                self._fh.close()
            os.replace(self.part_path, self.path)

    # -- internals

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"recorder for {self.path} is closed")

    def _register(self, topic: str) -> int:
        name, schema = schema_for(topic)
        schema_id = self._schemas.get(name)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=name, encoding=SCHEMA_ENCODING, data=_dumps(schema).encode("utf-8"))
            self._schemas[name] = schema_id
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding=MESSAGE_ENCODING, schema_id=schema_id)
        self._channels[topic] = channel_id
        self._sequence[channel_id] = 0
        return channel_id

    def _maybe_flush_locked(self) -> bool:
        if self._dirty and time.monotonic() - self._last_flush >= self.flush_interval_s:
            self._flush_locked()
            return True
        return False

    def _flush_locked(self) -> None:
        _flush_writer(self._writer)
        self._fh.flush()
        self._last_flush = time.monotonic()
        self._dirty = False


def default_path(scenario_name: str, directory: Path | str = Path("recordings"), *,
                 now: _dt.datetime | None = None) -> Path:
    """``<directory>/<scenario>-<UTC YYYYmmddTHHMMSSZ>.mcap``; ``-1``, ``-2``, ... is appended
    when that file (or its ``.part``) already exists. ``now`` (default: the current time) is for
    tests and for naming a run after its start."""
    directory = Path(directory)
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", scenario_name).strip("_") or "run"
    if now is None:
        now = _dt.datetime.now(_dt.timezone.utc)
    elif now.tzinfo is not None:
        now = now.astimezone(_dt.timezone.utc)
    stamp = now.strftime("%Y%m%dT%H%M%SZ")
    base = f"{safe}-{stamp}"
    candidate = directory / f"{base}.mcap"
    n = 0
    while candidate.exists() or _part_path(candidate).exists():
        n += 1
        candidate = directory / f"{base}-{n}.mcap"
    return candidate


# ---- reading ---------------------------------------------------------------------------------


@dataclass
class _Raw:
    """Every record of a (possibly truncated) MCAP file, in file order."""

    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    complete: bool = False
    stopped_because: str | None = None


def _scan(path: Path) -> _Raw:
    """Read an MCAP file front to back without seeking, stopping cleanly at a truncated tail.

    A record cut off by a crash ends the scan: the stream reader fails on the short read, and a
    chunk whose bytes are incomplete fails its CRC (or decompression); everything before it is kept.
    """
    raw = _Raw()
    with open(path, "rb") as f:
        head = f.read(8)
        if head != b"\x89MCAP0\r\n":
            raise ValueError(f"{path} is not an MCAP file")
        f.seek(0)
        reader = StreamReader(f, emit_chunks=True, validate_crcs=True)
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except Exception as e:  # truncated or corrupt tail
                raw.stopped_because = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
                break
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as e:
                    raw.stopped_because = f"unreadable chunk ({type(e).__name__}: {e})"
                    break
                _take(raw, inner)
            elif isinstance(record, Attachment):
                raw.attachments.append(record)
            elif isinstance(record, Footer):
                raw.complete = True
            else:
                _take(raw, (record,))
    if raw.stopped_because is not None:
        raw.complete = False  # e.g. a footer without the closing magic
    return raw


def _take(raw: _Raw, records: Iterable[Any]) -> None:
    for r in records:
        if isinstance(r, Message):
            if r.channel_id in raw.channels:
                raw.messages.append(r)
        elif isinstance(r, Channel):
            raw.channels.setdefault(r.id, r)
        elif isinstance(r, Schema):
            raw.schemas.setdefault(r.id, r)
        elif isinstance(r, Metadata):
            raw.metadata.append(r)
        elif isinstance(r, Header):
            raw.header = r
    # summary records (repeated schemas and channels, statistics, indexes) add nothing new


def _decode(data: bytes) -> Any:
    try:
        return json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return {"_undecodable": data.decode("utf-8", errors="backslashreplace")}


@dataclass
class Recording:
    """A recording read back. ``messages`` maps each topic to ``(log_time_ns, message)`` in the
    order they were written."""

    path: Path
    complete: bool
    messages: dict[str, list[tuple[int, Any]]]
    scenario: dict
    versions: dict[str, str]
    run: dict[str, str]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    schemas: dict[str, dict]
    schema_names: dict[str, str]
    summary: dict | None
    start_ns: int | None
    end_ns: int | None
    stopped_because: str | None = None

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    def topics(self) -> dict[str, int]:
        """Message count per topic."""
        return {t: len(m) for t, m in self.messages.items()}

    def topics_of(self, key: str) -> list[str]:
        """Topics whose schema key (``SCHEMAS``) is ``key``, e.g. all ``diagnostics/<name>``."""
        return [t for t in self.messages if schema_key(t) == key]

    def _of(self, key: str, twin: str | None) -> list[dict]:
        topics = self.topics_of(key)
        if twin is not None:
            topics = [t for t in topics if t.startswith(f"{KEY_PREFIX}{twin}/")]
        if len(topics) > 1 and key != "diagnostics":
            twins = sorted({t.split("/")[1] for t in topics})
            if len(twins) > 1:
                raise ValueError(f"recording holds several twins {twins}; pass twin=")
        if len(topics) == 1:
            return [m for _, m in self.messages[topics[0]]]
        merged = sorted((tm for t in topics for tm in self.messages[t]), key=lambda tm: tm[0])
        return [m for _, m in merged]

    def states(self, twin: str | None = None) -> list[dict]:
        """The State messages, in order."""
        return self._of("state", twin)

    def truths(self, twin: str | None = None) -> list[dict]:
        """The plant's true poses, when a camera measured the States (else empty)."""
        return self._of("truth", twin)

    def commands(self, twin: str | None = None) -> list[dict]:
        return self._of("command", twin)

    def rejected(self, twin: str | None = None) -> list[dict]:
        return self._of("command/rejected", twin)

    def events(self, twin: str | None = None) -> list[dict]:
        return self._of("events", twin)

    def diagnostics(self, twin: str | None = None) -> list[dict]:
        """Diagnostics of every controller, in log-time order."""
        return self._of("diagnostics", twin)


def read_recording(path: Path | str) -> Recording:
    """Read a recording: a complete file, or the ``.part`` of a crashed run up to its last
    complete chunk (``complete`` is False then)."""
    path = Path(path)
    raw = _scan(path)
    messages: dict[str, list[tuple[int, Any]]] = {}
    schemas: dict[str, dict] = {}
    schema_names: dict[str, str] = {}
    for ch in raw.channels.values():
        messages.setdefault(ch.topic, [])
        sch = raw.schemas.get(ch.schema_id)
        if sch is not None:
            schema_names[ch.topic] = sch.name
            schemas[ch.topic] = _decode(sch.data) if sch.data else {}
    start = end = None
    for m in raw.messages:
        topic = raw.channels[m.channel_id].topic
        messages[topic].append((m.log_time, _decode(m.data)))
        start = m.log_time if start is None else min(start, m.log_time)
        end = m.log_time if end is None else max(end, m.log_time)
    metadata = {md.name: dict(md.metadata) for md in raw.metadata}
    scenario: dict = {}
    if "scenario" in metadata and "json" in metadata["scenario"]:
        scenario = json.loads(metadata["scenario"]["json"])
    summary = None
    for t in messages:
        if schema_key(t) == "summary" and messages[t]:
            last = messages[t][-1]
            if summary is None or last[0] >= summary[0]:
                summary = last
    return Recording(
        path=path,
        complete=raw.complete,
        messages=messages,
        scenario=scenario,
        versions=metadata.get("versions", {}),
        run=metadata.get("run", {}),
        metadata=metadata,
        attachments={a.name: a.data for a in raw.attachments},
        schemas=schemas,
        schema_names=schema_names,
        summary=summary[1] if summary else None,
        start_ns=start,
        end_ns=end,
        stopped_because=raw.stopped_because,
    )


def recover(part_path: Path | str, out_path: Path | str | None = None, *,
            overwrite: bool = False) -> Path:
    """Write what a truncated MCAP (the ``.part`` of a crashed run) holds as a complete file.

    Schemas, channels, metadata, attachments and every message of the complete chunks are copied;
    a metadata record ``recovered`` notes the source and why reading stopped. The output defaults
    to the input without ``.part`` (``<name>.recovered.mcap`` for any other name). An existing
    output is only replaced with ``overwrite=True``. Returns the output path.
    """
    part_path = Path(part_path)
    if out_path is None:
        if part_path.name.endswith(PART_SUFFIX):
            out_path = part_path.with_name(part_path.name[: -len(PART_SUFFIX)])
        else:
            out_path = part_path.with_name(
                (part_path.name[:-5] if part_path.name.endswith(".mcap") else part_path.name)
                + ".recovered.mcap")
    out_path = Path(out_path)
    if out_path.resolve() == part_path.resolve():
        raise ValueError("recover() needs an output different from its input")
    if out_path.exists() and not overwrite:
        raise FileExistsError(f"{out_path} exists; pass overwrite=True to replace it")
    raw = _scan(part_path)

    tmp = out_path.with_name(out_path.name + ".recovering")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with open(tmp, "wb") as fh:
        w = Writer(fh, chunk_size=1024 * 1024, compression=_compression())
        header = raw.header or Header(profile="", library="")
        w.start(profile=header.profile, library=header.library or _library_id())
        schema_ids = {0: 0}
        for sid, s in sorted(raw.schemas.items()):
            schema_ids[sid] = w.register_schema(name=s.name, encoding=s.encoding, data=s.data)
        channel_ids = {}
        for cid, c in sorted(raw.channels.items()):
            channel_ids[cid] = w.register_channel(
                topic=c.topic, message_encoding=c.message_encoding,
                schema_id=schema_ids.get(c.schema_id, 0), metadata=dict(c.metadata))
        for md in raw.metadata:
            w.add_metadata(md.name, dict(md.metadata))
        w.add_metadata("recovered", {
            "from": part_path.name,
            "complete": str(raw.complete).lower(),
            "stopped_because": raw.stopped_because or "",
            "messages": str(len(raw.messages)),
        })
        for a in raw.attachments:
            w.add_attachment(create_time=a.create_time, log_time=a.log_time, name=a.name,
                             media_type=a.media_type, data=a.data)
        for m in raw.messages:
            w.add_message(channel_id=channel_ids[m.channel_id], log_time=m.log_time,
                          data=m.data, publish_time=m.publish_time, sequence=m.sequence)
        w.finish()
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, out_path)
    return out_path


# ---- info ------------------------------------------------------------------------------------


def _iso(ns: int | None) -> str | None:
    if ns is None:
        return None
    t = _dt.datetime.fromtimestamp(ns / 1e9, tz=_dt.timezone.utc)
    return t.strftime("%Y-%m-%dT%H:%M:%S.") + f"{ns % 1_000_000_000:09d}Z"


_CONTROLLER_DETAIL_KEYS = ("controller", "from", "to")


def info(path: Path | str) -> dict:
    """A JSON-ready description of a recording (complete or truncated)."""
    path = Path(path)
    rec = read_recording(path)
    controllers: set[str] = set()
    for t in rec.topics_of("command"):
        for _, m in rec.messages[t]:
            if isinstance(m, dict) and isinstance(m.get("controller"), str):
                controllers.add(m["controller"])
    events = []
    for t in rec.topics_of("events"):
        for _, m in rec.messages[t]:
            if not isinstance(m, dict):
                continue
            events.append({"kind": m.get("kind"), "step": m.get("step")})
            detail = m.get("detail")
            if isinstance(detail, dict):
                for k in _CONTROLLER_DETAIL_KEYS:
                    if isinstance(detail.get(k), str) and detail[k]:
                        controllers.add(detail[k])
    for t in rec.topics_of("diagnostics"):
        controllers.add(t.rsplit("/", 1)[1])
    if rec.summary and isinstance(rec.summary.get("controller"), str):
        controllers.add(rec.summary["controller"])
    return {
        "path": str(path),
        "complete": rec.complete,
        "size_bytes": path.stat().st_size,
        "duration_s": rec.duration_s,
        "start_time": _iso(rec.start_ns),
        "end_time": _iso(rec.end_ns),
        "start_ns": rec.start_ns,
        "end_ns": rec.end_ns,
        "messages": sum(rec.topics().values()),
        "topics": rec.topics(),
        "schemas": dict(rec.schema_names),
        "scenario": rec.scenario.get("name"),
        "controllers": sorted(controllers),
        "events": events,
        "summary": rec.summary,
        "attachments": {name: len(data) for name, data in rec.attachments.items()},
        "versions": dict(rec.versions),
        "run": dict(rec.run),
        "stopped_because": rec.stopped_because,
    }


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"


def format_info(d: Mapping[str, Any]) -> str:
    """``info()`` as text, in the manner of ``ros2 bag info``."""
    w = 19
    lines = []

    def row(label: str, value: Any) -> None:
        lines.append(f"{label + ':':<{w}}{value}")

    row("File", d["path"])
    status = "yes" if d["complete"] else "no (truncated; recover() makes it complete)"
    row("Complete", status)
    if d.get("size_bytes") is not None:
        row("Size", _size(d["size_bytes"]))
    row("Scenario", d.get("scenario") or "-")
    row("Controllers", ", ".join(d.get("controllers") or []) or "-")
    row("Duration", f"{d['duration_s']:.3f} s")
    row("Start", d.get("start_time") or "-")
    row("End", d.get("end_time") or "-")
    row("Messages", d.get("messages", sum(d["topics"].values())))
    topics = d.get("topics") or {}
    if topics:
        schemas = d.get("schemas") or {}
        tw = max(len(t) for t in topics)
        cw = max(len(str(c)) for c in topics.values())
        for i, (t, c) in enumerate(sorted(topics.items())):
            text = f"{t:<{tw}} | Count: {c:>{cw}} | Schema: {schemas.get(t, '-')}"
            if i == 0:
                row("Topic information", text)
            else:
                lines.append(" " * w + text)
    else:
        row("Topic information", "-")
    att = d.get("attachments") or {}
    row("Attachments", ", ".join(f"{n} ({_size(s)})" for n, s in att.items()) or "-")
    events = d.get("events") or []
    if events:
        counts: dict[str, int] = {}
        for e in events:
            counts[str(e.get("kind"))] = counts.get(str(e.get("kind")), 0) + 1
        row("Events", ", ".join(f"{k} x{n}" for k, n in counts.items()))
        shown = events if len(events) <= 20 else events[:10] + [None] + events[-9:]
        for e in shown:
            lines.append(" " * w + ("..." if e is None else f"step {e.get('step')}: {e.get('kind')}"))
    else:
        row("Events", "-")
    s = d.get("summary")
    if s:
        solve = s.get("solve_ms") or {}

        def num(x: Any, fmt: str = ".3g") -> str:
            return format(x, fmt) if isinstance(x, (int, float)) and not isinstance(x, bool) else "-"

        row("Summary", f"{'success' if s.get('success') else 'no success'}, "
                       f"{s.get('steps')} steps, controller {s.get('controller')}")
        lines.append(" " * w + f"max final error {num(s.get('max_final_error_um'))} um, "
                                f"sim {num(s.get('sim_time_s'))} s, wall {num(s.get('wall_s'))} s")
        lines.append(" " * w + f"solve ms median {num(solve.get('median'))}, "
                                f"p95 {num(solve.get('p95'))}, max {num(solve.get('max'))}")
    else:
        row("Summary", "-")
    versions = d.get("versions") or {}
    if versions:
        row("Versions", ", ".join(f"{k} {v}" for k, v in versions.items()))
    if d.get("stopped_because") and not d["complete"]:
        row("Read stopped at", d["stopped_because"])
    return "\n".join(lines)
