"""Reading a recording back, complete or the truncated ``.part`` of a crashed run, and
``recover``, which turns a truncated one into a complete file.

The reader scans front to back without seeking and stops cleanly at a truncated tail, so it
reads what a crash left up to the last complete record.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import Writer

from twin.recording.schemas import KEY_PREFIX, schema_key
from twin.recording.writer import PART_SUFFIX, _compression, _library_id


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
    out_path = _recovered_path(part_path) if out_path is None else Path(out_path)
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


def _recovered_path(part_path: Path) -> Path:
    """The input without ``.part``; ``<name>.recovered.mcap`` for any other name."""
    if part_path.name.endswith(PART_SUFFIX):
        return part_path.with_name(part_path.name[: -len(PART_SUFFIX)])
    stem = part_path.name[:-5] if part_path.name.endswith(".mcap") else part_path.name
    return part_path.with_name(stem + ".recovered.mcap")
