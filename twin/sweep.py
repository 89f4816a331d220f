"""Campaigns: many in-process runs on Dask distributed, one table of results.

A spec (TOML) names base scenarios and/or generated families, and the controllers to run:

    seed = 1                      # expansion is deterministic from it
    time_limit_s = 300            # per case, the controller's reset included
    scenarios = ["paper-mpc-4", "cases/mine.toml"]     # bundled names or files (relative to the spec)
    controllers = ["mpc", { name = "two-stage", k = 2500 }]   # names, or tables with settings

    [[family]]
    name = "random-2x3"
    base = "paper-mpc-4"          # device, fluid, AC and run defaults (default: paper-mpc-4)
    cases = 20                    # scenarios drawn from this family
    rows = 2
    cols = 3
    wires = [2, 6]                # inclusive range, or one number
    region_um = [0, 600, 0, 300]  # x_min, x_max, y_min, y_max of starts and targets (default: electrode centres)
    move_um = [50, 150]           # distance from start to target
    zeta_par_V = [0.15, 0.3]
    zeta_ratio = [0.5, 0.8]       # zeta_perp / zeta_par
    epsilon = [0.6, 1.4]
    mismatch = 0.3                # [nominal] zeta and epsilon off by up to +-30 %
    noise = true
    tolerance_um = 5.0
    max_steps = 3000
    draws = "random-2x3"          # optional: draw as that family does (same wires, starts, targets)
    sensing = { position_noise_um = 0.5, heading_noise_deg = 3, latency_steps = 1, dropout = 0.02 }

Every scenario with every controller is one case. Each case's scenario, with its controller, is
written to ``DIR/cases/<case>.toml`` (``twin run DIR/cases/<case>.toml --in-process`` reruns it
alone); results go to ``DIR/results.csv``, one row per case, appended as cases finish, so a run
with the same DIR resumes where the last stopped.
"""

from __future__ import annotations

import csv
import hashlib
import math
import os
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nanowire_core.scenario import FIELD_MODELS

RESULT_COLUMNS = [
    "case", "family", "scenario", "controller", "rows", "cols", "wires", "mismatch", "noise", "seed",
    "success", "steps", "floor_steps", "steps_per_floor", "max_final_error_um", "final_error_um",
    "collisions", "solve_median_ms", "solve_p95_ms", "estimate_error_300_pct", "estimate_error_pct", "wall_s",
    "error",
]  # fmt: skip
ESTIMATE_CHECK_STEP = 300  # the estimates' error is reported after this many steps, and at the end
DEFAULT_BASE = "paper-mpc-4"
MIN_SEPARATION_UM = 20.0  # between generated starts, and between targets (the scenario's floor is 10)


class SpecError(ValueError):
    """A sweep spec that cannot be used; the message names the file, the key and the fix."""


@dataclass(frozen=True)
class ControllerSpec:
    name: str
    settings: tuple[tuple[str, Any], ...] = ()

    @property
    def label(self) -> str:
        if not self.settings:
            return self.name
        return self.name + "[" + ",".join(f"{k}={v}" for k, v in self.settings) + "]"


@dataclass(frozen=True)
class Family:
    name: str
    base: str = DEFAULT_BASE
    cases: int = 10
    rows: int | None = None
    cols: int | None = None
    wires: tuple[int, int] = (2, 4)
    region_um: tuple[float, float, float, float] | None = None
    move_um: tuple[float, float] = (50.0, 150.0)
    zeta_par_V: tuple[float, float] = (0.15, 0.3)
    zeta_ratio: tuple[float, float] = (0.5, 0.8)
    epsilon: tuple[float, float] = (0.6, 1.4)
    mismatch: float = 0.0
    noise: bool = False
    tolerance_um: float | None = None
    max_steps: int | None = None
    draws: str | None = None  # draw as the family of this name does (the same wires and moves)
    sensing: dict | None = None  # the scenarios' [sensing] table
    field: str | None = None  # the plant's field model ([device] field)
    nominal_field: str | None = None  # the controllers' ([nominal] field)


@dataclass
class Spec:
    path: Path
    seed: int = 0
    time_limit_s: float = 300.0
    scenarios: list[str] = field(default_factory=list)
    controllers: list[ControllerSpec] = field(default_factory=list)
    families: list[Family] = field(default_factory=list)


@dataclass(frozen=True)
class Case:
    id: str
    family: str
    controller: ControllerSpec
    scenario: dict  # the scenario's dict, its [controller] set for this case
    mismatch: float = 0.0


# ---- the spec ----


def _range(v: Any, key: str, path: Path, integer: bool = False) -> tuple:
    if isinstance(v, bool) or not (isinstance(v, (int, float)) or (isinstance(v, list) and len(v) == 2)):
        raise SpecError(f"{path}: {key}: expected a number or [low, high], got {v!r}")
    lo, hi = (v, v) if not isinstance(v, list) else v
    for x in (lo, hi):
        if isinstance(x, bool) or not isinstance(x, (int, float)) or (integer and not float(x).is_integer()):
            raise SpecError(f"{path}: {key}: expected {'integers' if integer else 'numbers'}, got {v!r}")
    if lo > hi:
        raise SpecError(f"{path}: {key}: low {lo} is above high {hi}")
    return (int(lo), int(hi)) if integer else (float(lo), float(hi))


def _family(t: Any, i: int, path: Path) -> Family:
    key = f"family[{i}]"
    if not isinstance(t, dict):
        raise SpecError(f"{path}: {key}: expected a [[family]] table")
    known = set(Family.__dataclass_fields__)
    unknown = sorted(set(t) - known)
    if unknown:
        raise SpecError(f"{path}: {key}.{unknown[0]}: unknown key; known: {', '.join(sorted(known))}")
    if not isinstance(t.get("name"), str) or not t["name"]:
        raise SpecError(f'{path}: {key}.name: missing; add name = "my-family"')
    kw: dict[str, Any] = {"name": t["name"]}
    for k in ("base", "draws", "field", "nominal_field"):
        if k in t:
            if not isinstance(t[k], str) or not t[k]:
                raise SpecError(f"{path}: {key}.{k}: expected a name, got {t[k]!r}")
            kw[k] = t[k]
    for k in ("field", "nominal_field"):
        if k in kw and kw[k] not in FIELD_MODELS:
            raise SpecError(f"{path}: {key}.{k}: unknown field model {kw[k]!r}; use one of: {', '.join(FIELD_MODELS)}")
    if "sensing" in t:
        if not isinstance(t["sensing"], dict):
            raise SpecError(f"{path}: {key}.sensing: expected a table like {{ position_noise_um = 0.5 }}")
        kw["sensing"] = dict(t["sensing"])
    for k in ("cases", "rows", "cols", "max_steps"):
        if k in t:
            v = t[k]
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise SpecError(f"{path}: {key}.{k}: expected a positive integer, got {v!r}")
            kw[k] = v
    if "wires" in t:
        kw["wires"] = _range(t["wires"], f"{key}.wires", path, integer=True)
        if kw["wires"][0] < 1:
            raise SpecError(f"{path}: {key}.wires: at least one wire")
    for k in ("move_um", "zeta_par_V", "zeta_ratio", "epsilon"):
        if k in t:
            kw[k] = _range(t[k], f"{key}.{k}", path)
            if kw[k][0] <= 0:
                raise SpecError(f"{path}: {key}.{k}: must be > 0")
    if "region_um" in t:
        r = t["region_um"]
        if not (isinstance(r, list) and len(r) == 4 and all(isinstance(x, (int, float)) for x in r)
                and r[0] < r[1] and r[2] < r[3]):  # fmt: skip
            raise SpecError(f"{path}: {key}.region_um: expected [x_min, x_max, y_min, y_max] with min < max")
        kw["region_um"] = tuple(float(x) for x in r)
    if "mismatch" in t:
        m = t["mismatch"]
        if isinstance(m, bool) or not isinstance(m, (int, float)) or not 0 <= m < 1:
            raise SpecError(f"{path}: {key}.mismatch: expected a fraction in 0..1, got {m!r}")
        kw["mismatch"] = float(m)
    if "noise" in t:
        if not isinstance(t["noise"], bool):
            raise SpecError(f"{path}: {key}.noise: expected true or false")
        kw["noise"] = t["noise"]
    if "tolerance_um" in t:
        kw["tolerance_um"] = float(t["tolerance_um"])
    return Family(**kw)


def _controller(v: Any, i: int, path: Path) -> ControllerSpec:
    if isinstance(v, str) and v:
        return ControllerSpec(v)
    if isinstance(v, dict) and isinstance(v.get("name"), str):
        return ControllerSpec(v["name"], tuple(sorted((k, x) for k, x in v.items() if k != "name")))
    raise SpecError(f'{path}: controllers[{i}]: expected a name or a table like {{ name = "mpc", horizon = 5 }}')


def load_spec(path: Path | str) -> Spec:
    path = Path(path)
    try:
        d = tomllib.loads(path.read_text())
    except OSError as exc:
        raise SpecError(f"{path}: cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path}: not valid TOML: {exc}") from None
    known = {"seed", "time_limit_s", "scenarios", "controllers", "family"}
    unknown = sorted(set(d) - known)
    if unknown:
        raise SpecError(f"{path}: {unknown[0]}: unknown key; known: {', '.join(sorted(known))}")
    spec = Spec(path=path)
    if "seed" in d:
        if isinstance(d["seed"], bool) or not isinstance(d["seed"], int) or d["seed"] < 0:
            raise SpecError(f"{path}: seed: expected an integer >= 0")
        spec.seed = d["seed"]
    if "time_limit_s" in d:
        v = d["time_limit_s"]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
            raise SpecError(f"{path}: time_limit_s: expected a number > 0")
        spec.time_limit_s = float(v)
    scen = d.get("scenarios", [])
    if not isinstance(scen, list) or not all(isinstance(x, str) and x for x in scen):
        raise SpecError(f'{path}: scenarios: expected a list of names or files, e.g. ["paper-mpc-4"]')
    spec.scenarios = [str((path.parent / x).resolve()) if (path.parent / x).suffix == ".toml" else x for x in scen]
    ctrls = d.get("controllers")
    if not isinstance(ctrls, list) or not ctrls:
        raise SpecError(f'{path}: controllers: missing; add controllers = ["mpc"]')
    spec.controllers = [_controller(v, i, path) for i, v in enumerate(ctrls)]
    fams = d.get("family", [])
    if not isinstance(fams, list):
        raise SpecError(f"{path}: family: write each family as a [[family]] table")
    spec.families = [_family(t, i, path) for i, t in enumerate(fams)]
    if not spec.scenarios and not spec.families:
        raise SpecError(f"{path}: nothing to run: add scenarios = [...] or a [[family]] table")
    names = [f.name for f in spec.families]
    if len(set(names)) != len(names):
        raise SpecError(f"{path}: family: every family needs its own name")
    return spec


# ---- expansion ----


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


def _with_controller(scenario: dict, ctrl: ControllerSpec) -> dict:
    base = scenario["controller"] if scenario["controller"].get("name") == ctrl.name else {}
    return {**scenario, "controller": {**base, "name": ctrl.name, **dict(ctrl.settings)}}


def expand(spec: Spec) -> list[Case]:
    """Every case of the spec, in a fixed order; the same spec gives the same cases."""
    from nanowire_core.scenario import Scenario, load_scenario

    cases: list[Case] = []
    bases = []
    for s in spec.scenarios:
        try:
            bases.append(("scenarios", load_scenario(s).to_dict(), 0.0))
        except ValueError as exc:
            raise SpecError(f"{spec.path}: scenarios: {exc}") from None
    for i, fam in enumerate(spec.families):
        try:
            bases += [(fam.name, family_scenario(fam, k, spec.seed), fam.mismatch) for k in range(fam.cases)]
        except ValueError as exc:  # a family that cannot be drawn, or draws a scenario that is not valid
            raise SpecError(f"{spec.path}: family[{i}] ({fam.name}): {exc}") from None
    for family, d, mismatch in bases:
        try:  # a generated scenario is valid, or the spec is wrong
            Scenario.from_dict(d, source=d["name"])
        except ValueError as exc:
            raise SpecError(f"{spec.path}: {family}: {exc}") from None
        for ctrl in spec.controllers:
            # a file name a shell takes as it is: settings become a short digest
            tag = ctrl.name if not ctrl.settings else f"{ctrl.name}-{hashlib.sha256(ctrl.label.encode()).hexdigest()[:8]}"
            cid = f"{d['name']}--{tag}"
            cases.append(Case(cid, family, ctrl, _with_controller(d, ctrl), mismatch))
    ids = [c.id for c in cases]
    if len(set(ids)) != len(ids):
        raise SpecError(f"{spec.path}: two cases share a name; give the scenarios distinct names")
    return cases


# ---- one case, on a worker ----


def _shipped_fmu(blob: bytes, name: str) -> Path:
    """The FMU sent by the client, cached on this worker by its hash."""
    from plant_fmu.build import cache_dir

    digest = hashlib.sha256(blob).hexdigest()[:16]
    path = cache_dir() / "shipped" / f"{digest}-{name}"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(blob)
        os.replace(tmp, path)
    return path


def run_case(case: Case, fmu_blob: bytes | None, fmu_name: str, time_limit_s: float,
             record_dir: str | None = None) -> dict:  # fmt: skip
    """One case in process; never raises: an exception or a timeout is the row's ``error``."""
    row: dict[str, Any] = {
        "case": case.id, "family": case.family, "scenario": case.scenario["name"],
        "controller": case.controller.label, "rows": case.scenario["device"]["rows"],
        "cols": case.scenario["device"]["cols"], "wires": len(case.scenario["wires"]),
        "mismatch": case.mismatch, "noise": case.scenario["run"]["noise"], "seed": case.scenario["run"]["seed"],
        "success": False, "error": "",
    }  # fmt: skip
    t0 = time.perf_counter()
    try:
        from twin.floor import physical_floor
        from twin.inprocess import run_in_process
        from nanowire_core.scenario import Scenario

        scenario = Scenario.from_dict(case.scenario, source=case.id)
        fmu = _shipped_fmu(fmu_blob, fmu_name) if fmu_blob is not None else None
        estimates = _EstimateErrors(scenario)
        outputs = recorder = None
        if record_dir is not None:  # the same channels a bus run records, scene included
            from nanowire_core.bus import Keys
            from twin.camera import camera_for
            from twin.outputs import RunOutputs
            from twin.recording import Recorder

            recorder = Recorder(Path(record_dir) / f"{case.id}.mcap", scenario.to_dict(),
                                metadata={"command": "sweep"}, fmu_path=fmu)  # fmt: skip
            outputs = RunOutputs(scenario, Keys(), [recorder], truth=camera_for(scenario) is not None)
        try:
            result = run_in_process(scenario, case.controller.name, fmu_path=fmu, time_limit_s=time_limit_s,
                                    on_command=estimates, record=outputs)  # fmt: skip
        finally:
            if recorder is not None:
                recorder.close()
        row.update(estimates.columns())
        s = result.summary
        floor = physical_floor(scenario)
        row.update(success=s.success, steps=s.steps, floor_steps=round(floor, 2),
                   steps_per_floor=round(s.steps / floor, 3) if s.success and floor > 0 else "",
                   max_final_error_um=s.max_final_error_um, final_error_um=" ".join(f"{e:.3f}" for e in s.final_error_um),
                   collisions=result.collisions, solve_median_ms=s.solve_ms["median"],
                   solve_p95_ms=s.solve_ms["p95"])  # fmt: skip
        if s.error is not None:
            row["error"] = s.error[:500]
        elif result.timed_out:
            row["error"] = f"timeout: over the case's time limit of {time_limit_s:g} s at step {s.steps}"
    except Exception as exc:  # the case's result, never the sweep's end
        row["error"] = f"{type(exc).__name__}: {exc}"[:500]
    row["wall_s"] = round(time.perf_counter() - t0, 3)
    return row


class _EstimateErrors:
    """An estimator's largest relative error in zeta_par, zeta_perp and epsilon over the wires,
    in per cent, after ESTIMATE_CHECK_STEP steps and at the end (blank without an estimator)."""

    KEYS = ("zeta_par", "zeta_perp", "epsilon")

    def __init__(self, scenario) -> None:
        true = scenario.plant_parameters()
        self.truth = {k: true[k] for k in self.KEYS}
        self.at_check: float | str = ""
        self.last: float | str = ""

    def __call__(self, k: int, outputs, command) -> None:
        e = command.diagnostics.extra.get("estimate")
        if e is None:
            return
        err = max(float(np.max(np.abs(np.asarray(e[k_]) / self.truth[k_] - 1))) for k_ in self.KEYS)
        self.last = round(100 * err, 3)
        if k == ESTIMATE_CHECK_STEP:
            self.at_check = self.last

    def columns(self) -> dict:
        return {"estimate_error_300_pct": self.at_check, "estimate_error_pct": self.last}


# ---- results ----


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


# ---- the campaign ----


def write_cases(cases: list[Case], out_dir: Path) -> None:
    from nanowire_core.scenario import dict_to_toml

    d = out_dir / "cases"
    d.mkdir(parents=True, exist_ok=True)
    for c in cases:
        p = d / f"{c.id}.toml"
        if not p.exists():
            p.write_text(f"# sweep case {c.id}: rerun alone with 'twin run {p.name} --in-process'\n"
                         + dict_to_toml(c.scenario))  # fmt: skip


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


# ---- the report ----


def plot_report(out_dir: Path | str, output: Path | str) -> Path:
    """Success rate (with its interval) and steps against wire count, per controller."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_results(Path(out_dir) / "results.csv")
    if not rows:
        raise ValueError(f"{out_dir}: no results.csv with rows; run 'twin sweep SPEC -o {out_dir}' first")
    by_ctrl: dict[str, dict[int, list[dict]]] = {}
    for r in rows:
        by_ctrl.setdefault(r["controller"], {}).setdefault(int(r["wires"]), []).append(r)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for ctrl, per in sorted(by_ctrl.items()):  # families pooled per wire count
        ws = sorted(per)
        wins = [sum(map(_succeeded, per[w])) for w in ws]
        rate = np.array([k / len(per[w]) for k, w in zip(wins, ws)])
        ci = np.array([wilson(k, len(per[w])) for k, w in zip(wins, ws)])
        line = a1.errorbar(ws, 100 * rate, yerr=100 * np.abs(ci.T - rate), marker="o", capsize=3, label=ctrl)
        steps = [[float(r["steps"]) for r in per[w] if _succeeded(r)] for w in ws]
        med = [np.median(x) if x else np.nan for x in steps]
        lo = [np.percentile(x, 10) if x else np.nan for x in steps]
        hi = [np.percentile(x, 90) if x else np.nan for x in steps]
        a2.plot(ws, med, marker="o", color=line[0].get_color(), label=ctrl)
        a2.fill_between(ws, lo, hi, color=line[0].get_color(), alpha=0.15)
    a1.set(xlabel="wires", ylabel="success (%)", ylim=(-5, 105), title="success rate, 95 % Wilson interval")
    a2.set(xlabel="wires", ylabel="steps to success", title="steps of the successful cases (median, p10-p90)")
    from matplotlib.ticker import MaxNLocator

    for a in (a1, a2):
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
        a.grid(alpha=0.3)
        a.legend(loc="best", fontsize=8)
    fig.tight_layout()
    output = Path(output)
    fig.savefig(output, dpi=120)
    plt.close(fig)
    return output
