"""A campaign on Dask distributed: every case not yet in DIR/results.csv, rows appended as they finish."""

from __future__ import annotations

import csv
import os
from pathlib import Path

from twin.sweep.cases import RESULT_COLUMNS, expand, run_case, write_cases
from twin.sweep.results import read_results
from twin.sweep.spec import load_spec

def run_sweep(spec_path: Path | str, out_dir: Path | str, *, scheduler: str | None = None, workers: int | None = None,
              record: bool = False, progress: bool = True, time_limit_s: float | None = None) -> list[dict]:  # fmt: skip
    """Run every case not yet in DIR/results.csv; returns every row."""
    from dask.distributed import Client, LocalCluster, as_completed
    from tqdm import tqdm

    from plant_fmu.build import cached_fmu
    from nanowire_core.scenario import Scenario

    spec = load_spec(spec_path)
    out = Path(out_dir)
    cases = expand(spec)
    write_cases(cases, out)
    results = out / "results.csv"
    done = {r["case"] for r in read_results(results)}
    todo = [c for c in cases if c.id not in done]
    limit = time_limit_s or spec.time_limit_s
    record_dir = None
    if record:
        record_dir = out / "recordings"
        record_dir.mkdir(parents=True, exist_ok=True)
    if todo:
        # The FMU of each device configuration is built once, here, and shipped to the workers.
        structures = {c.id: Scenario.from_dict(c.scenario).structure for c in todo}
        fmus = {st: cached_fmu(st) for st in set(structures.values())}
        cluster = None if scheduler else LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                                                      processes=True, dashboard_address=None)  # fmt: skip
        try:
            with Client(scheduler or cluster) as client:
                blobs = {k: client.scatter(p.read_bytes(), broadcast=True) for k, p in fmus.items()}
                futures = []
                for c in todo:
                    k = structures[c.id]
                    futures.append(client.submit(run_case, c, blobs[k], fmus[k].name, limit,
                                                 str(record_dir) if record_dir else None, key=f"case-{c.id}",
                                                 pure=False))  # fmt: skip
                _upgrade_header(results)
                new = not results.exists()
                with results.open("a", newline="") as f, tqdm(total=len(todo), disable=not progress, unit="case",
                                                               desc=spec.path.stem) as bar:  # fmt: skip
                    w = csv.DictWriter(f, fieldnames=RESULT_COLUMNS, extrasaction="ignore")
                    if new:
                        w.writeheader()
                    for fut in as_completed(futures):
                        try:
                            row = fut.result()
                        except Exception as exc:  # a worker lost mid-case: the case's error
                            row = {"case": fut.key.removeprefix("case-"), "error": f"{type(exc).__name__}: {exc}"[:500]}
                        w.writerow(row)
                        f.flush()
                        bar.update(1)
                futures.clear()  # the cases' results, and the FMUs the workers hold, are released
                blobs.clear()
                if cluster is not None:
                    _close_workers(client, cluster)
        finally:
            if cluster is not None:
                cluster.close()
    return read_results(results)


async def _stop_heartbeat(dask_worker, wait_s: float = 5.0) -> None:
    """On a worker: no heartbeat from here on, and none still waiting for the scheduler's answer
    when this returns (at most wait_s later)."""
    import asyncio
    import time

    dask_worker.periodic_callbacks["heartbeat"].stop()
    deadline = time.monotonic() + wait_s
    while dask_worker.rpc.active and time.monotonic() < deadline:  # the heartbeat's call is the one left
        await asyncio.sleep(0.01)


def _close_workers(client, cluster, timeout_s: float = 30.0) -> None:
    """A local cluster's workers closed while its scheduler still answers them, their heartbeats
    stopped first; the scheduler goes afterwards (cluster.close), with no worker left to call it.

    Left to cluster.close alone, a worker's heartbeat (every 0.5 s) could still wait for the
    scheduler's answer, slow while it released the run's data and retired the workers, when the
    worker closed its connections: the worker then logged "Failed to communicate with scheduler
    during heartbeat" with a traceback, although every result was in."""
    import time

    client.run(_stop_heartbeat)
    cluster.scale(0)
    deadline = time.monotonic() + timeout_s
    while client.nthreads() and time.monotonic() < deadline:
        time.sleep(0.05)


def _upgrade_header(results: Path) -> None:
    """A results.csv of an earlier version (other columns) rewritten under today's, its rows kept
    (a column it lacked left blank), so that appended rows line up with the header."""
    if not results.exists():
        return
    with results.open(newline="") as f:
        header = next(csv.reader(f), None)
    if header is None or header == RESULT_COLUMNS:
        return
    rows = read_results(results)
    tmp = results.with_name(results.name + ".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=RESULT_COLUMNS, extrasaction="ignore", restval="")
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, results)
