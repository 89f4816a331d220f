"""A campaign's cases: the spec expanded (every scenario with every controller), and one case run on a
worker through the run core; a case never raises: an exception or a timeout is its row's error."""

from __future__ import annotations

import difflib
import hashlib
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from twin.sweep.families import family_scenario
from twin.sweep.spec import ControllerSpec, Spec, SpecError

RESULT_COLUMNS = [
    "case", "family", "scenario", "controller", "rows", "cols", "wires", "mismatch", "noise", "seed",
    "success", "steps", "floor_steps", "steps_per_floor", "max_final_error_um", "final_error_um",
    "collisions", "solve_median_ms", "solve_p95_ms", "path_ratio_median", "path_ratio_max",
    "estimate_error_300_pct", "estimate_error_pct", "wall_s", "error",
]  # fmt: skip
ESTIMATE_CHECK_STEP = 300  # the estimates' error is reported after this many steps, and at the end


@dataclass(frozen=True)
class Case:
    id: str
    family: str
    controller: ControllerSpec
    scenario: dict  # the scenario's dict, its [controller] set for this case
    mismatch: float = 0.0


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
    _check_controllers(spec, cases)
    return cases


def _check_controllers(spec: Spec, cases: list[Case]) -> None:
    """Every controller known and its settings valid for every case, before the first case runs:
    a misspelt name must not turn half a campaign into errors."""
    from controller_service.registry import available, controller_class
    from nanowire_core.scenario import Scenario

    known = available()
    for i, c in enumerate(spec.controllers):
        if c.name not in known:
            close = difflib.get_close_matches(c.name, known, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise SpecError(f"{spec.path}: controllers[{i}]: unknown controller {c.name!r}; {hint}"
                            f"available: {', '.join(known)}")  # fmt: skip
    for case in cases:
        try:
            controller_class(case.controller.name).check_settings(Scenario.from_dict(case.scenario, source=case.id))
        except ValueError as exc:
            raise SpecError(f"{spec.path}: controllers ({case.controller.label}), case {case.id}: {exc}") from None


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
                   solve_p95_ms=s.solve_ms["p95"], **_path_ratios(result.states, scenario.targets_m()))  # fmt: skip
        if s.error is not None:
            row["error"] = s.error[:500]
        elif result.timed_out:
            row["error"] = f"timeout: over the case's time limit of {time_limit_s:g} s at step {s.steps}"
    except Exception as exc:  # the case's result, never the sweep's end
        row["error"] = f"{type(exc).__name__}: {exc}"[:500]
    row["wall_s"] = round(time.perf_counter() - t0, 3)
    return row


def path_ratios(states: np.ndarray, targets_m: np.ndarray) -> np.ndarray:
    """Each wire's path length over its start-to-target distance (1: straight there; how much the
    one shared field made it zig-zag); states rows are x(n), y(n), theta(n) a step, row 0 the
    start. A wire that starts on its target has no ratio: it is left out."""
    n = len(targets_m)
    xy = np.stack([states[:, :n], states[:, n:2 * n]], axis=-1)  # (steps + 1, n, 2)
    path = np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=-1), axis=0)
    distance = np.linalg.norm(targets_m - xy[0], axis=-1)
    away = distance > 1e-9
    return path[away] / distance[away]


def _path_ratios(states: np.ndarray, targets_m: np.ndarray) -> dict:
    """The path ratios' median and largest over the wires, as the results' columns."""
    ratio = path_ratios(states, targets_m)
    if not ratio.size:
        return {"path_ratio_median": "", "path_ratio_max": ""}
    return {"path_ratio_median": round(float(np.median(ratio)), 3), "path_ratio_max": round(float(np.max(ratio)), 3)}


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


def write_cases(cases: list[Case], out_dir: Path) -> None:
    from nanowire_core.scenario import dict_to_toml

    d = out_dir / "cases"
    d.mkdir(parents=True, exist_ok=True)
    for c in cases:
        p = d / f"{c.id}.toml"
        if not p.exists():
            p.write_text(f"# sweep case {c.id}: rerun alone with 'twin run {p.name} --in-process'\n"
                         + dict_to_toml(c.scenario))  # fmt: skip
