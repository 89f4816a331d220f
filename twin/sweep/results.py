"""A campaign's table: its rows as written, success rates with their Wilson intervals, the summary."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

def read_results(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _succeeded(row: dict) -> bool:
    """A row's success, as written to the CSV (or still a bool, fresh from a worker)."""
    return str(row.get("success")) in ("True", "true", "1")


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The 95 % Wilson score interval of a success rate."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def summarise(rows: list[dict]) -> list[dict]:
    """Per controller x family x wire count: cases, successes, rate and its interval, errors,
    collisions (pairs closer than the run's collision distance, summed over the cases), steps."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["controller"], r["family"], int(r["wires"])), []).append(r)
    out = []
    for (ctrl, fam, wires), rs in sorted(groups.items()):
        ok = [r for r in rs if _succeeded(r)]
        steps = np.array([float(r["steps"]) for r in ok]) if ok else np.array([])
        lo, hi = wilson(len(ok), len(rs))
        out.append({"controller": ctrl, "family": fam, "wires": wires, "cases": len(rs), "successes": len(ok),
                    "rate": len(ok) / len(rs), "rate_lo": lo, "rate_hi": hi,
                    "errors": sum(1 for r in rs if r["error"]),
                    "collisions": sum(int(r["collisions"]) for r in rs if str(r.get("collisions", "")).isdigit()),
                    "steps_p10": float(np.percentile(steps, 10)) if steps.size else None,
                    "steps_median": float(np.median(steps)) if steps.size else None,
                    "steps_p90": float(np.percentile(steps, 90)) if steps.size else None,
                    "estimate_300_max_pct": _largest(rs, "estimate_error_300_pct")})  # fmt: skip
    return out


def _largest(rows: list[dict], column: str) -> float | None:
    values = [float(r[column]) for r in rows if str(r.get(column, "")) not in ("", "None")]
    return max(values) if values else None


def format_summary(summary: list[dict]) -> str:
    estimates = any(s.get("estimate_300_max_pct") is not None for s in summary)
    head = ("| controller | family | wires | cases | success | 95 % interval | errors | collisions | "
            "steps p10 / median / p90 |" + (" estimate error @300, max |" if estimates else ""))
    lines = [head, "|---|---|---|---|---|---|---|---|---|" + ("---|" if estimates else "")]

    def f(v):
        return "-" if v is None else f"{v:.0f}"

    for s in summary:
        lines.append(f"| {s['controller']} | {s['family']} | {s['wires']} | {s['cases']} | "
                     f"{s['successes']} ({100 * s['rate']:.0f} %) | {100 * s['rate_lo']:.0f}-{100 * s['rate_hi']:.0f} % | "
                     f"{s['errors']} | {s['collisions']} | {f(s['steps_p10'])} / {f(s['steps_median'])} / {f(s['steps_p90'])} |"
                     + (f" {'-' if s.get('estimate_300_max_pct') is None else format(s['estimate_300_max_pct'], '.1f') + ' %'} |"
                        if estimates else ""))  # fmt: skip
    return "\n".join(lines)
