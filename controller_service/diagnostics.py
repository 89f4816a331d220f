"""A controller's diagnostics message for one step: what a controller service puts on its
``diagnostics/<name>`` key, and what an in-process run records under the same key."""

from __future__ import annotations

import math

import msgspec

from controller_service.base import Command
from nanowire_core.messages import UNSET, Diagnostics, Estimate, encode_json

STATUS_CHARS = 1000  # the schema allows 1024: a controller's long status is cut, not refused


def diagnostics_payload(controller: str, step: int, command: Command, fallback: bool = False,
                        worker_restarts: int = 0) -> bytes:  # fmt: skip
    """The Diagnostics JSON; non-finite numbers become null or 0 (strict readers read it), and an
    estimate that holds one is left out rather than the whole message."""
    d = command.diagnostics
    fallback = fallback or d.fallback  # the controller's own fallback (a failed solve) is one too
    cost = d.cost if d.cost is not None and math.isfinite(d.cost) else None
    message = Diagnostics(controller, int(step), float(d.solve_time_s) if math.isfinite(d.solve_time_s) else 0.0,
                          None if cost is None else float(cost), str(d.status)[:STATUS_CHARS], bool(fallback),
                          int(worker_restarts))  # fmt: skip
    estimate = d.extra.get("estimate")
    if estimate is not None and not fallback:
        try:
            message.estimate = msgspec.convert(estimate, Estimate)
            return encode_json(message)
        except (ValueError, msgspec.ValidationError):  # a non-finite or malformed estimate: sent without it
            message.estimate = UNSET
    return encode_json(message)
