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
    events, drift = [], []
    for t in rec.topics_of("events"):
        for _, m in rec.messages[t]:
            if not isinstance(m, dict):
                continue
            events.append({"kind": m.get("kind"), "step": m.get("step")})
            detail = m.get("detail")
            if m.get("kind") == "drift" and isinstance(detail, dict):
                drift.append({"step": m.get("step"), "shadow": t.split("/")[1], "wire": detail.get("wire"),
                              "statistics": detail.get("statistics"), "gain_estimate": detail.get("gain_estimate")})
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
        "drift": drift,  # a shadow's drift events (twin shadow), in order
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


_LABEL_WIDTH = 19


def format_info(d: Mapping[str, Any]) -> str:
    """``info()`` as text, in the manner of ``ros2 bag info``."""
    status = "yes" if d["complete"] else "no (truncated; recover() makes it complete)"
    lines = _rows("File", d["path"]) + _rows("Complete", status)
    if d.get("size_bytes") is not None:
        lines += _rows("Size", _size(d["size_bytes"]))
    lines += _rows("Scenario", d.get("scenario") or "-")
    lines += _rows("Controllers", ", ".join(d.get("controllers") or []) or "-")
    lines += _rows("Duration", f"{d['duration_s']:.3f} s")
    lines += _rows("Start", d.get("start_time") or "-") + _rows("End", d.get("end_time") or "-")
    lines += _rows("Messages", d.get("messages", sum(d["topics"].values())))
    lines += _rows("Topic information", *_topic_lines(d.get("topics") or {}, d.get("schemas") or {}))
    att = d.get("attachments") or {}
    lines += _rows("Attachments", ", ".join(f"{n} ({_size(s)})" for n, s in att.items()) or "-")
    lines += _rows("Events", *_event_lines(d.get("events") or []))
    if (d.get("run") or {}).get("kind") == "shadow":
        run = d["run"]
        lines += _rows("Shadow", f"{run.get('shadow')} of {run.get('device')}, horizon {run.get('horizon')} steps")
        lines += _rows("Drift", *_drift_lines(d.get("drift") or []))
    lines += _rows("Summary", *_summary_lines(d.get("summary")))
    versions = d.get("versions") or {}
    if versions:
        lines += _rows("Versions", ", ".join(f"{k} {v}" for k, v in versions.items()))
    if d.get("stopped_because") and not d["complete"]:
        lines += _rows("Read stopped at", d["stopped_because"])
    return "\n".join(lines)


def _rows(label: str, first: Any = "-", *more: str) -> list[str]:
    """The label and its first value on one line, further values indented below it."""
    return [f"{label + ':':<{_LABEL_WIDTH}}{first}"] + [" " * _LABEL_WIDTH + m for m in more]


def _topic_lines(topics: Mapping[str, int], schemas: Mapping[str, str]) -> list[str]:
    if not topics:
        return []
    tw = max(len(t) for t in topics)
    cw = max(len(str(c)) for c in topics.values())
    return [f"{t:<{tw}} | Count: {c:>{cw}} | Schema: {schemas.get(t, '-')}" for t, c in sorted(topics.items())]


def _event_lines(events: list[dict]) -> list[str]:
    if not events:
        return []
    counts: dict[str, int] = {}
    for e in events:
        counts[str(e.get("kind"))] = counts.get(str(e.get("kind")), 0) + 1
    shown = events if len(events) <= 20 else events[:10] + [None] + events[-9:]
    return [", ".join(f"{k} x{n}" for k, n in counts.items())] + [
        "..." if e is None else f"step {e.get('step')}: {e.get('kind')}" for e in shown]


def _drift_lines(drift: list[dict]) -> list[str]:
    """One line per drift event: the step, the wire named and how its motion differed."""
    if not drift:
        return ["none"]
    out = []
    for e in drift:
        stats = ", ".join(e.get("statistics") or []) or "-"
        gain = e.get("gain_estimate")
        moved = f"; moved {1 + gain:.2f} x the predicted displacement" if isinstance(gain, (int, float)) else ""
        out.append(f"step {e.get('step')}: wire {e.get('wire')} ({stats}{moved})")
    return out


def _summary_lines(s: Mapping[str, Any] | None) -> list[str]:
    if not s:
        return []
    solve = s.get("solve_ms") or {}

    def num(x: Any, fmt: str = ".3g") -> str:
        return format(x, fmt) if isinstance(x, (int, float)) and not isinstance(x, bool) else "-"

    return [f"{'success' if s.get('success') else 'no success'}, {s.get('steps')} steps, controller {s.get('controller')}",
            f"max final error {num(s.get('max_final_error_um'))} um, sim {num(s.get('sim_time_s'))} s, "
            f"wall {num(s.get('wall_s'))} s",
            f"solve ms median {num(solve.get('median'))}, p95 {num(solve.get('p95'))}, max {num(solve.get('max'))}"]  # fmt: skip
