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
        finally:
            if cluster is not None:
                cluster.close()
    return read_results(results)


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
