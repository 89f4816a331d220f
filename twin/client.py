"""A client of a running twin (``twin status``, ``twin switch``): a selection that waits a bounded
time for a controller that is still starting, and what may be wrong when no twin answers.

A controller declares itself alive only once it can answer a step: the MPC first compiles its
solver for the scenario's structure, 12-30 s on a quiet machine and about 100 s on a loaded
2-core one. A switch typed while it compiles would be refused; it waits instead, up to
``DEFAULT_SWITCH_WAIT_S`` (above the slowest first compile measured, so the README's swap example
works on a cold cache), saying what it waits for. ``--wait 0`` refuses at once, as before.
"""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Callable
from pathlib import Path

from nanowire_core.bus import Keys

DEFAULT_SWITCH_WAIT_S = 120.0
POLL_S = 0.5  # how often the twin's status is asked while waiting


class NoAnswer(Exception):
    """No twin answered a query on key."""

    def __init__(self, key: str) -> None:
        super().__init__(key)
        self.key = key


def ask(session, key: str, payload: str | None, timeout_s: float) -> dict:
    """The twin's JSON reply on key; NoAnswer when none came within timeout_s."""
    from controller_service.service import query_json

    reply = query_json(session, key, payload, timeout_s=timeout_s)
    if not isinstance(reply, dict):
        raise NoAnswer(key)
    return reply


def select_when_alive(session, keys: Keys, name: str, *, wait_s: float, timeout_s: float,
                      say: Callable[[str], None]) -> dict:  # fmt: skip
    """Ask the twin to make name active; while it is refused because name is not alive yet (and the
    run goes on), wait for it up to wait_s and ask again. Returns the twin's last reply."""
    deadline = time.monotonic() + max(0.0, wait_s)
    payload = json.dumps({"select": name})
    told = False
    while True:
        reply = ask(session, keys.select, payload, timeout_s)
        if reply.get("ok") or time.monotonic() >= deadline:
            return reply
        status = ask(session, keys.control, None, timeout_s)
        if status.get("finished") or name in (status.get("alive") or []):
            return reply  # refused for another reason than a controller that is starting
        if not told:
            alive = ", ".join(status.get("alive") or []) or "none"
            say(f"controller {name!r} is not alive yet (alive: {alive}); waiting up to {wait_s:g} s for it to "
                f"start (a first MPC compile can take a minute or two; --wait S to change, Ctrl-C to stop)")  # fmt: skip
            told = True
        while time.monotonic() < deadline:
            time.sleep(POLL_S)
            status = ask(session, keys.control, None, timeout_s)
            if status.get("finished") or name in (status.get("alive") or []):
                break


def _config_endpoints(config_file: str) -> list[str]:
    """The connect endpoints of a Zenoh configuration written as JSON (as 'twin secure init' does)."""
    try:
        conf = json.loads(Path(config_file).read_text())
        return [str(e) for e in conf.get("connect", {}).get("endpoints", [])]
    except (OSError, ValueError, AttributeError):
        return []


def listens(endpoint: str, timeout_s: float = 1.0) -> bool | None:
    """Whether something accepts TCP connections at a tcp/ or tls/ endpoint (None: not such an endpoint)."""
    scheme, _, address = endpoint.partition("/")
    if scheme not in ("tcp", "tls") or ":" not in address:
        return None
    host, _, port = address.split("#")[0].split("?")[0].rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            return True
    except (OSError, ValueError):
        return False


def no_answer_message(twin_id: str, key: str, timeout_s: float, *, connect: list[str], config_file: str | None,
                      secure_dir: str | None, selecting: bool) -> str:  # fmt: skip
    """What a client says when no twin answered: the likely causes for how it connected."""
    endpoints = _config_endpoints(config_file) if config_file else connect
    heard = {ep: listens(ep) for ep in endpoints}
    lines = [f"no twin {twin_id!r} answered on {key} within {timeout_s:g} s. What may be wrong:"]
    silent = [ep for ep, up in heard.items() if up is False]
    if silent and len(silent) == len(heard):
        lines.append(f"- nothing listens on {', '.join(silent)}: no twin is running there (start one with "
                     "'twin serve' or 'twin run'), or it listens elsewhere (--connect ENDPOINT)")  # fmt: skip
        return "\n".join(lines)
    if not config_file:
        lines.append("- the twin may be in secure mode: it answers only processes with credentials; pass "
                     "--secure DIR (the folder 'twin secure init' wrote)")  # fmt: skip
    else:
        where = f"the files in {secure_dir}" if secure_dir else "this configuration"
        lines.append(f"- the credentials may not be this twin's: {where} and the twin's must come from the same "
                     "'twin secure init' (a new init makes new passwords; restart the twin with the new files)")  # fmt: skip
    if selecting and config_file and not secure_dir:  # with --secure DIR the operator's file is taken
        lines.append("- the role may not select: the access rules answer a selection for operators only, not "
                     "observers or controllers; use an operator's file (--secure DIR --as OPERATOR)")
    lines.append(f"- the twin's id may not be {twin_id!r} (--twin-id ID), or it is busy: a longer --timeout S")
    return "\n".join(lines)
