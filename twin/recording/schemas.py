"""The JSON Schema of each recorded channel, generated from the message structs, and which channel
a topic is.

Every channel is named by its full Zenoh key; its schema is found from the key's suffix after
``nanowire/<twin>/`` (``schema_key``). Topics outside the key space are recorded with the empty
schema ``any``. A schema is made from its struct by msgspec and then opened up for recordings: it
is self-contained (no ``$ref``), and it allows extra properties, so that a message may grow a
field without breaking old readers (the bus decoders do not allow them). The schema names are
those recordings have always used; Foxglove and its layouts know the channels by them.
"""

from __future__ import annotations

from typing import Any

import msgspec

from nanowire_core.messages import (
    Command,
    Diagnostics,
    Event,
    FreeDetail,
    Prediction,
    Rejected,
    Residual,
    ShadowEstimate,  # fmt: skip
    State,
    Summary,
)
from twin.recording.foxglove import Log, PositionErrors, SceneUpdate

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
KEY_PREFIX = "nanowire/"
DRAFT = "https://json-schema.org/draft/2020-12/schema"

# Topic suffix after ``nanowire/<twin>/``: the struct, the schema name, and a description when it
# is not the struct's docstring.
CHANNELS: dict[str, tuple[Any, str, str | None]] = {
    "state": (State, "nanowire.State", None),
    # With a camera ([sensing]) the State holds measured poses and the plant's own go here:
    # recorded for analysis and resimulation, never on the bus.
    "truth": (State, "nanowire.Truth", "The plant's true poses of step k, when the State holds a camera's."),
    "command": (Command, "nanowire.Command", None),
    "command/rejected": (Rejected, "nanowire.RejectedCommand", None),
    "events": (Event[FreeDetail], "nanowire.Event", None),
    "diagnostics": (Diagnostics, "nanowire.Diagnostics", None),
    "summary": (Summary, "nanowire.Summary", None),
    # derived for Foxglove (twin.scene): its well-known scene and log types, and the errors
    "scene": (SceneUpdate, "foxglove.SceneUpdate", None),
    "log": (Log, "foxglove.Log", None),
    "errors": (PositionErrors, "nanowire.PositionErrors", None),
}


def recorded_schema(struct: Any, name: str, description: str | None = None) -> dict:
    """The JSON Schema a recording holds for messages of ``struct``, titled ``name``."""
    (ref,), components = msgspec.json.schema_components([struct], ref_template="#/$defs/{name}")
    body = _open(ref, components)
    return {"$schema": DRAFT, "title": name, "description": description or body.pop("description"), **body}


def _open(node: Any, components: dict[str, Any]) -> Any:
    """node with every $ref replaced by its definition, "X or null" written as a list of types
    (as JSON Schema allows, and as the recordings' schemas always had it), and without
    ``additionalProperties: false`` or the structs' own titles (class names)."""
    if isinstance(node, list):
        return [_open(v, components) for v in node]
    if not isinstance(node, dict):
        return node
    if "$ref" in node:
        return _open(components[node["$ref"].rsplit("/", 1)[-1]], components)
    alternatives = node.get("anyOf")
    if alternatives and len(alternatives) == 2 and alternatives[1] == {"type": "null"}:
        first = _open(alternatives[0], components)
        if isinstance(first.get("type"), str):
            rest = {k: v for k, v in node.items() if k != "anyOf"}
            return {**first, "type": [first["type"], "null"], **_open(rest, components)}
    out = {}
    for k, v in node.items():
        if (k == "additionalProperties" and v is False) or k == "title":
            continue
        if k == "description":
            v = " ".join(v.split())  # a docstring's line breaks
        out[k] = {p: _open(s, components) for p, s in v.items()} if k == "properties" else _open(v, components)
    return out


# A shadow's own channels (twin shadow), under the shadow's id; not in a twin's recording.
SHADOW_CHANNELS: dict[str, tuple[Any, str, str | None]] = {
    "shadow/prediction": (Prediction, "nanowire.Prediction", None),
    "shadow/residual": (Residual, "nanowire.Residual", None),
    "shadow/estimate": (ShadowEstimate, "nanowire.ShadowEstimate", None),
}

SCHEMAS: dict[str, dict] = {key: recorded_schema(*spec) for key, spec in (CHANNELS | SHADOW_CHANNELS).items()}

# MCAP schema record names (what Foxglove shows as the type of a topic).
SCHEMA_NAMES: dict[str, str] = {k: v["title"] for k, v in SCHEMAS.items()}
_ANY_SCHEMA_NAME = "any"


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
