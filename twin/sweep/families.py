"""Random scenarios nobody picked: the index-th scenario of a family, drawn from its own seeded generator."""

from __future__ import annotations

import hashlib
import math

import numpy as np

from twin.sweep.spec import Family, SpecError

MIN_SEPARATION_UM = 20.0  # between generated starts, and between targets (the scenario's floor is 10)


def _draw_points(rng, n: int, region, near: list | None, move) -> list[tuple[float, float]]:
    """n points in region, MIN_SEPARATION_UM apart; with near, each at a distance in move from near[i]."""
    x0, x1, y0, y1 = region
    pts: list[tuple[float, float]] = []
    for i in range(n):
        for _ in range(10_000):
            if near is None:
                p = (rng.uniform(x0, x1), rng.uniform(y0, y1))
            else:
                r, a = rng.uniform(*move), rng.uniform(0, 2 * math.pi)
                p = (near[i][0] + r * math.cos(a), near[i][1] + r * math.sin(a))
            if x0 <= p[0] <= x1 and y0 <= p[1] <= y1 and all(math.dist(p, q) >= MIN_SEPARATION_UM for q in pts):
                pts.append((round(p[0], 3), round(p[1], 3)))
                break
        else:
            raise SpecError(f"cannot place {n} wires {MIN_SEPARATION_UM:g} um apart in region {region}: "
                            "widen region_um or ask for fewer wires")  # fmt: skip
    return pts


def family_scenario(fam: Family, index: int, seed: int) -> dict:
    """The index-th scenario of a family, drawn from its own seeded generator."""
    from nanowire_core.scenario import load_scenario

    drawn_as = fam.draws or fam.name
    rng = np.random.default_rng([seed, int.from_bytes(hashlib.sha256(drawn_as.encode()).digest()[:4], "big"), index])
    base = load_scenario(fam.base).to_dict()
    dev = dict(base["device"])
    dev["rows"] = fam.rows or dev["rows"]
    dev["cols"] = fam.cols or dev["cols"]
    p = dev["pitch_um"]
    region = fam.region_um or (0.0, (dev["cols"] - 1) * p, 0.0, (dev["rows"] - 1) * p)
    n = int(rng.integers(fam.wires[0], fam.wires[1] + 1))
    starts = _draw_points(rng, n, region, None, None)
    targets = _draw_points(rng, n, region, starts, fam.move_um)
    wires, nominal = [], {"zeta_par_V": [], "zeta_perp_V": [], "epsilon": []}
    for (x, y), (tx, ty) in zip(starts, targets):
        zpar = float(rng.uniform(*fam.zeta_par_V))
        w = {"x_um": x, "y_um": y, "theta_deg": round(float(rng.uniform(0, 180)), 3), "target_x_um": tx,
             "target_y_um": ty, "zeta_par_V": round(zpar, 5),
             "zeta_perp_V": round(zpar * float(rng.uniform(*fam.zeta_ratio)), 5),
             "epsilon": round(float(rng.uniform(*fam.epsilon)), 5), "length_um": 10.0, "diameter_um": 0.2,
             "kappa": 1.0}  # fmt: skip
        wires.append(w)
        for k in nominal:
            nominal[k].append(round(w[k] * (1 + float(rng.uniform(-fam.mismatch, fam.mismatch))), 5))
    run = dict(base["run"], noise=fam.noise, seed=int(rng.integers(0, 2**31)))
    if fam.tolerance_um is not None:
        run["tolerance_um"] = fam.tolerance_um
    if fam.max_steps is not None:
        run["max_steps"] = fam.max_steps
    if fam.field is not None:
        dev = {**dev, "field": fam.field}
    nominal = nominal if fam.mismatch else {}
    if fam.nominal_field is not None:
        nominal = {**nominal, "field": fam.nominal_field}
    out = {**base, "name": f"{fam.name}-{index:04d}", "description": f"family {fam.name}, case {index}",
           "device": dev, "run": run, "wires": wires, "nominal": nominal}  # fmt: skip
    if fam.sensing is not None:
        out["sensing"] = dict(fam.sensing)
    return out
