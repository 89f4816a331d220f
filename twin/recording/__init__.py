"""Recording every run to MCAP, reading recordings back, recovering crashed ones.

The package by idea: ``schemas`` (the JSON Schema of each channel, generated from the message
structs: ``nanowire_core.messages`` and, for the Foxglove channels, ``foxglove``), ``writer``
(``Recorder``), ``reader`` (``read_recording``, ``recover``) and ``info``.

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

from twin.recording.info import format_info, info
from twin.recording.reader import Recording, read_recording, recover
from twin.recording.schemas import (
    CHANNELS, KEY_PREFIX, MESSAGE_ENCODING, SCHEMA_ENCODING, SCHEMA_NAMES, SCHEMAS, recorded_schema, schema_for,
    schema_key,
)  # fmt: skip
from twin.recording.writer import (
    ATTACHMENT_MEDIA_TYPE_FMU, PART_SUFFIX, Recorder, _dumps, _json_default, default_path, software_versions,
)  # fmt: skip

__all__ = [
    "ATTACHMENT_MEDIA_TYPE_FMU",
    "CHANNELS",
    "KEY_PREFIX",
    "MESSAGE_ENCODING",
    "PART_SUFFIX",
    "Recorder",
    "Recording",
    "SCHEMAS",
    "SCHEMA_ENCODING",
    "SCHEMA_NAMES",
    "default_path",
    "format_info",
    "info",
    "read_recording",
    "recorded_schema",
    "recover",
    "schema_for",
    "schema_key",
    "software_versions",
]
