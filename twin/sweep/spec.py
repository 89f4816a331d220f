"""A campaign's spec (TOML): base scenarios, generated families and the controllers to run.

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
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from nanowire_core.scenario import FIELD_MODELS

DEFAULT_BASE = "paper-mpc-4"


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
