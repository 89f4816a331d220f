"""What a run reports, the same in process and over the bus: success, errors, timings."""

from __future__ import annotations

import json

import msgspec
import numpy as np

from nanowire_core.messages import Summary


def position_errors_um(x_m: np.ndarray, y_m: np.ndarray, targets_m: np.ndarray) -> np.ndarray:
    """Distance of every wire to its target, um."""
    return np.hypot(np.asarray(x_m) - targets_m[:, 0], np.asarray(y_m) - targets_m[:, 1]) * 1e6


def all_within(errors_um: np.ndarray, tolerance_um: float) -> bool:
    """The success condition: every wire within tolerance at the same step."""
    return bool(np.all(errors_um <= tolerance_um))


class RunSummary(Summary):
    """The Summary message of a run (``nanowire_core.messages.Summary``: its fields), and how it
    is built and shown."""

    @classmethod
    def build(cls, scenario: str, controller: str, steps: int, success: bool, errors_um: np.ndarray,
              sim_time_s: float, wall_s: float, solve_times_s) -> RunSummary:  # fmt: skip
        return cls(
            scenario=scenario,
            controller=controller,
            steps=int(steps),
            success=bool(success),
            final_error_um=[round(float(e), 4) for e in errors_um],
            max_final_error_um=round(float(np.max(errors_um)), 4),
            sim_time_s=round(float(sim_time_s), 6),
            wall_s=round(float(wall_s), 4),
            solve_ms=solve_stats_ms(solve_times_s),
        )

    def to_dict(self) -> dict:
        """The message as a dict; recording and error only when set."""
        return msgspec.to_builtins(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    def table(self) -> str:
        """A human-readable summary table."""
        rows = [
            ("scenario", self.scenario),
            ("controller", self.controller),
            ("steps", str(self.steps)),
            ("success", "yes" if self.success else "no"),
            ("final error per wire (um)", ", ".join(f"{e:.2f}" for e in self.final_error_um)),
            ("max final error (um)", f"{self.max_final_error_um:.2f}"),
            ("simulated time (s)", f"{self.sim_time_s:.1f}"),
            ("wall time (s)", f"{self.wall_s:.2f}"),
            (
                "solve time median / p95 / max (ms)",
                " / ".join(f"{self.solve_ms.get(k, float('nan')):.3f}" for k in ("median", "p95", "max")),
            ),
        ]
        if self.recording:
            rows.append(("recording", self.recording))
        if self.error:
            rows.append(("error", self.error))
        width = max(len(k) for k, _ in rows)
        return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows)


class SolveTimes:
    """Solve times of a run in bounded memory: exact for the first ``capacity`` values, then a
    uniform reservoir sample of them (Vitter's algorithm R, seeded, so equal runs report equally);
    the maximum and the count are always exact."""

    def __init__(self, capacity: int = 8192, seed: int = 0) -> None:
        self.capacity = capacity
        self.count = 0
        self.max_s = 0.0
        self._sample = np.empty(capacity)
        self._rng = np.random.default_rng(seed)

    def add(self, seconds: float) -> None:
        self.max_s = max(self.max_s, seconds)
        if self.count < self.capacity:
            self._sample[self.count] = seconds
        else:
            j = int(self._rng.integers(0, self.count + 1))
            if j < self.capacity:
                self._sample[j] = seconds
        self.count += 1

    def values(self) -> np.ndarray:
        return self._sample[: min(self.count, self.capacity)]


def solve_stats_ms(solve_times_s) -> dict:
    """Median, p95 and max in ms of a list of seconds or a SolveTimes."""
    if isinstance(solve_times_s, SolveTimes):
        a, top = solve_times_s.values() * 1e3, solve_times_s.max_s * 1e3
    else:
        a = np.asarray(solve_times_s, dtype=float) * 1e3
        top = float(np.max(a)) if a.size else 0.0
    if not a.size:
        return {"median": 0.0, "p95": 0.0, "max": 0.0}
    return {
        "median": round(float(np.median(a)), 4),
        "p95": round(float(np.percentile(a, 95)), 4),
        "max": round(float(top), 4),
    }
