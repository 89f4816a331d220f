"""What a controller's step sends: its command checked by the twin's own rule, and its diagnostics
message (what a controller service puts on ``diagnostics/<name>``, and what an in-process run
records under the same key)."""

from __future__ import annotations

import math

import msgspec
import numpy as np

from controller_service.base import Command
from nanowire_core.messages import (
    UNSET, CommandMessage, Diagnostics, Estimate, MessageRejected, check_command, check_voltages, encode_json,
)  # fmt: skip

STATUS_CHARS = 1000  # the schema allows 1024: a controller's long status is cut, not refused


def checked_command(controller: str, step: int, command: Command, n_electrodes: int, u_bound: float
                    ) -> CommandMessage:  # fmt: skip
    """The command as the twin will read it, checked as the twin checks it (``check_command``);
    raises MessageRejected with the reason it would be refused."""
    try:
        u = np.asarray(command.u_V, dtype=float)
        ac_scale = float(command.ac_scale)
    except (TypeError, ValueError) as exc:
        raise MessageRejected(f"the command is not numbers: {exc}") from None
    if u.ndim != 1:
        raise MessageRejected(check_voltages(u, n_electrodes, u_bound))
    message = CommandMessage(controller, int(step), u.tolist(), ac_scale)
    check_command(message, n_electrodes, u_bound)
    return message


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
