"""Writing one run to an MCAP file, crash-safely: the ``Recorder``.

The recorder writes to ``<path>.part`` and renames it to ``<path>`` when closed, so a file without
``.part`` is always complete. Messages are collected in small chunks, and at least once per
``flush_interval_s`` (checked on every ``write()``, and by ``maybe_flush()`` for callers that are
idle) the open chunk is closed and written to the operating system: a process killed outright
loses at most the last interval.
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
from pathlib import Path
from typing import Any, Mapping

import msgspec
from mcap.writer import CompressionType, Writer

from twin.recording.schemas import MESSAGE_ENCODING, SCHEMA_ENCODING, schema_for

PART_SUFFIX = ".part"
ATTACHMENT_MEDIA_TYPE_FMU = "application/x-fmu+zip"
_VERSION_PACKAGES = ("numpy", "fmpy", "casadi", "eclipse-zenoh", "mcap", "nanowire-twin")


def _json_default(o: Any) -> Any:
    # message structs, numpy arrays and scalars (duck-typed, so numpy need not be imported
    # here), paths, times
    if isinstance(o, msgspec.Struct):  # as msgspec encodes it: unset and omitted defaults left out
        return msgspec.to_builtins(o, enc_hook=_json_default)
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
