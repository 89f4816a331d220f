"""A small sweep ends quietly: its local cluster's workers stop their heartbeats, wait for the one
in flight and close while the scheduler still answers them, so that no heartbeat meets a closed
connection (one small sweep in four used to end with a 35-line "Failed to communicate with
scheduler during heartbeat" traceback, its results complete). The test makes the scheduler slow to
answer heartbeats, as a busy one is at shutdown, so that one is nearly always in flight."""

from __future__ import annotations

import asyncio
from pathlib import Path

import distributed
from distributed import Scheduler

from twin.sweep import run_sweep

SPEC = """
seed = 5
time_limit_s = 60
scenarios = ["one-wire"]
controllers = ["zero", "independent"]
"""


def test_a_small_sweep_closes_its_workers_before_its_scheduler_and_says_nothing(tmp_path: Path, monkeypatch, capfd):
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC)
    at_close = []
    close = distributed.LocalCluster.close

    def noting_close(self, *args, **kwargs):
        at_close.append(len(self.scheduler.workers))
        return close(self, *args, **kwargs)

    monkeypatch.setattr(distributed.LocalCluster, "close", noting_close)
    init = Scheduler.__init__

    def slow_to_answer(self, *args, **kwargs):  # the scheduler runs in this process
        init(self, *args, **kwargs)
        answer = self.handlers["heartbeat_worker"]  # what a worker's heartbeat call runs

        async def later(**msg):
            await asyncio.sleep(0.4)  # of the 0.5 s between a worker's heartbeats
            return answer(**msg)

        self.handlers["heartbeat_worker"] = later

    monkeypatch.setattr(Scheduler, "__init__", slow_to_answer)
    rows = run_sweep(spec, tmp_path / "out", workers=1, progress=False)
    assert sorted(r["controller"] for r in rows) == ["independent", "zero"] and not any(r["error"] for r in rows)
    assert at_close == [0], "the workers were still up when the scheduler was closed"
    err = capfd.readouterr().err  # the worker processes write to this process's stderr
    assert "Traceback" not in err and "Failed to communicate" not in err, err[-3000:]
