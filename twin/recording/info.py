"""What a recording holds, as a JSON-ready dict (``info``) and as text (``format_info``,
in the manner of ``ros2 bag info``)."""

from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import Any, Mapping

from twin.recording.reader import read_recording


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
