"""The JSON Schema of each recorded channel, and which channel a topic is.

Every channel is named by its full Zenoh key; its schema is found from the key's suffix after
``nanowire/<twin>/`` (``schema_key``). Topics outside the key space are recorded with the empty
schema ``any``.
"""

from __future__ import annotations

from twin import scene as _scene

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
