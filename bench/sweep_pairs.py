"""Compare two groups of a sweep's cases scenario by scenario: the same draw (families drawn alike,
``draws = ...``) run another way. Prints each group's successes and the ratio of steps where both
arrived: median, range, and how many stayed within a bound.

A group is FAMILY:CONTROLLER, the controller as the results name it (e.g. ``mpc[estimator=rls]``).
Usage: python bench/sweep_pairs.py DIR --case FAMILY:CONTROLLER --against FAMILY:CONTROLLER
       [--other DIR2] [--bound 1.15]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from twin.sweep import read_results  # noqa: E402


def group(rows: list[dict], spec: str) -> dict[str, dict]:
    """The rows of FAMILY:CONTROLLER by case index (the scenario name's last part)."""
    family, _, controller = spec.partition(":")
    return {r["scenario"].rsplit("-", 1)[-1]: r for r in rows if r["family"] == family and r["controller"] == controller}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--case", required=True, help="FAMILY:CONTROLLER of the cases to judge")
    ap.add_argument("--against", required=True, help="FAMILY:CONTROLLER of the reference cases")
    ap.add_argument("--other", type=Path, help="the reference's sweep directory, if not DIR")
    ap.add_argument("--bound", type=float, default=1.15, help="a steps ratio to count the cases within")
    a = ap.parse_args()
    rows = read_results(a.dir / "results.csv")
    ref_rows = read_results(a.other / "results.csv") if a.other else rows
    case, ref = group(rows, a.case), group(ref_rows, a.against)
    if not case or not ref:
        sys.exit(f"no rows for {a.case if not case else a.against}; families and controllers: "
                 f"{sorted({(r['family'], r['controller']) for r in rows + ref_rows})}")
    ok = lambda r: r["success"] in ("True", "true")  # noqa: E731
    both = sorted(k for k in case if k in ref and ok(case[k]) and ok(ref[k]))
    print(f"{a.case}: {sum(map(ok, case.values()))} / {len(case)} reached; "
          f"{a.against}: {sum(map(ok, ref.values()))} / {len(ref)}")
    if both:
        ratio = np.array([float(case[k]["steps"]) / float(ref[k]["steps"]) for k in both])
        print(f"steps ratio over the {len(both)} cases both reached: median {np.median(ratio):.3f}, "
              f"range {ratio.min():.3f}-{ratio.max():.3f}, within {a.bound:g}: {int(np.sum(ratio <= a.bound))}")
    missed = sorted(k for k in case if not ok(case[k]))
    for k in missed:
        r = case[k]
        print(f"  not reached: {r['scenario']} ({r['wires']} wires): {r['max_final_error_um']} um {r['error']}")


if __name__ == "__main__":
    main()
