"""The messages of the channels derived for Foxglove (``twin.scene``): its well-known
``foxglove.SceneUpdate`` and ``foxglove.Log``, and the project's ``nanowire.PositionErrors``.

Each class is named after the Foxglove message it stands for (``Pose`` is ``foxglove.Pose``),
with Foxglove's field names, so the recorded schema made from them reads like Foxglove's
published one; a test checks the scene's messages against both.
"""

from __future__ import annotations

from typing import Annotated, Any

import msgspec

Nsec = Annotated[int, msgspec.Meta(ge=0, le=999_999_999)]
Index = Annotated[int, msgspec.Meta(ge=0)]


def _enum(n: int) -> Any:
    """A Foxglove enum of n values, as its integer."""
    return Annotated[int, msgspec.Meta(ge=0, le=n - 1)]


class Time(msgspec.Struct):
    sec: Index
    nsec: Nsec


class Duration(msgspec.Struct):
    sec: int
    nsec: Nsec


class Vector3(msgspec.Struct):
    x: float
    y: float
    z: float


class Point3(msgspec.Struct):
    x: float
    y: float
    z: float


class Quaternion(msgspec.Struct):
    x: float
    y: float
    z: float
    w: float


class Pose(msgspec.Struct):
    position: Vector3
    orientation: Quaternion


class Color(msgspec.Struct):
    r: float
    g: float
    b: float
    a: float


class KeyValuePair(msgspec.Struct):
    key: str
    value: str


class SceneEntityDeletion(msgspec.Struct):
    timestamp: Time
    type: _enum(2)  # MATCHING_ID, ALL
    id: str


class ArrowPrimitive(msgspec.Struct):
    pose: Pose
    shaft_length: float
    shaft_diameter: float
    head_length: float
    head_diameter: float
    color: Color


class CubePrimitive(msgspec.Struct):
    pose: Pose
    size: Vector3
    color: Color


class SpherePrimitive(msgspec.Struct):
    pose: Pose
    size: Vector3
    color: Color


class CylinderPrimitive(msgspec.Struct):
    pose: Pose
    size: Vector3
    bottom_scale: float
    top_scale: float
    color: Color


class LinePrimitive(msgspec.Struct):
    type: _enum(3)  # LINE_STRIP, LINE_LOOP, LINE_LIST
    pose: Pose
    thickness: float
    scale_invariant: bool
    points: list[Point3]
    color: Color
    colors: list[Color]
    indices: list[Index]


class TextPrimitive(msgspec.Struct):
    pose: Pose
    billboard: bool
    font_size: float
    scale_invariant: bool
    color: Color
    text: str


class SceneEntity(msgspec.Struct):
    timestamp: Time
    frame_id: str
    id: str
    lifetime: Duration
    frame_locked: bool
    metadata: list[KeyValuePair]
    arrows: list[ArrowPrimitive]
    cubes: list[CubePrimitive]
    spheres: list[SpherePrimitive]
    cylinders: list[CylinderPrimitive]
    lines: list[LinePrimitive]
    triangles: list[dict[str, Any]]  # the scene draws none
    texts: list[TextPrimitive]
    models: list[dict[str, Any]]  # the scene draws none


class SceneUpdate(msgspec.Struct):
    """The chip, the wires, their targets and the field, as a Foxglove 3D scene (millimetres)."""

    deletions: list[SceneEntityDeletion]
    entities: list[SceneEntity]


class Log(msgspec.Struct):
    """A twin event as a log line."""

    timestamp: Time
    level: _enum(6)  # UNKNOWN, DEBUG, INFO, WARNING, ERROR, FATAL
    message: str
    name: str
    file: str
    line: Index


class PositionErrors(msgspec.Struct):
    """Each wire's distance to its target after a step, and the run's tolerance."""

    step: Annotated[int, msgspec.Meta(ge=0)]
    t_s: float
    error_um: list[float]
    max_error_um: float
    tolerance_um: float
