"""A stand-in device: the twin's run core on its own wall clock, stepping a hidden truth.

`twin rig SCENARIO --truth TRUTH.toml` speaks only the device protocol (docs/device.md): it publishes
measured States and the command it applied at each step, takes the active controller's commands,
and answers the ``scenario`` query with the NOMINAL scenario, never the truth. Behind that protocol:

- the plant FMU steps the scenario's wires with the truth's parameters (``[[wires]]``, one table per
  wire, missing keys the scenario's);
- the amplifier applies each command ``[amplifier] latency_steps`` steps after the tick that took
  it (``Amplifier``): the applied command recorded and published at step k is the one held at
  step k - latency;
- the camera is the scenario's ``[sensing]`` (the run core's, ``twin.camera``);
- ``[[drift]]`` tables change a wire's parameters from their step on, set on the FMU in step mode
  (tunable parameters, ``plant_fmu.variables.TUNABLE``); a drift is the rig's secret, never said on
  the bus.

Wires in a truth file are counted from 0, as in the scenario's error messages (``wires[2]``).
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
import tomllib
from collections import deque
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from nanowire_core.scenario import Scenario, ScenarioError
from twin.config import UsageError
from twin.run import SAFE
from twin.service import TwinService
from twin.summary import RunSummary

log = logging.getLogger("twin.rig")

TRUTH_KEYS = ("wires", "amplifier", "drift")
TRUTH_WIRE_KEYS = ("zeta_par_V", "zeta_perp_V", "epsilon", "kappa")
# [[drift]] factor key -> the FMU's tunable parameter it scales
DRIFT_FACTORS = {"zeta_par_factor": "zeta_par", "zeta_perp_factor": "zeta_perp", "epsilon_factor": "epsilon",
                 "kappa_factor": "kappa"}  # fmt: skip
MAX_LATENCY_STEPS = 1000
MAX_DRIFT_FACTOR = 10.0


@dataclass(frozen=True)
class Drift:
    """From ``step`` on (the step from ``step`` to ``step + 1`` is the first), ``wire``'s parameters
    are the truth's times these factors (FMU parameter name -> factor)."""

    step: int
    wire: int
    factors: dict[str, float]


@dataclass(frozen=True)
class Truth:
    """What the rig hides: the wires' parameters (scenario keys, per wire), the amplifier, drifts."""

    wires: tuple[dict[str, float], ...]
    latency_steps: int = 0
    drift: tuple[Drift, ...] = ()
    source: str = "<truth>"


# ---- the truth file ----


def _fail(source: str, key: str | None, problem: str, hint: str | None = None):
    raise ScenarioError(source, key, problem, hint)


def _integer(source: str, key: str, value, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        _fail(source, key, f"expected an integer, got {value!r}")
    if not lo <= value <= hi:
        _fail(source, key, f"{value} is outside {lo}..{hi}")
    return value


def _table(source: str, key: str, value) -> dict:
    if not isinstance(value, dict):
        _fail(source, key, f"expected a table, got {type(value).__name__}")
    return value


def _unknown(source: str, where: str, t: dict, allowed) -> None:
    for k in t:
        if k not in allowed:
            _fail(source, f"{where}{k}" if where else k, "unknown key", f"allowed: {', '.join(allowed)}")


def parse_truth(data: dict, scenario: Scenario, source: str = "<truth>") -> Truth:
    """A truth for scenario from a TOML structure; ``ScenarioError`` names the file, key and reason."""
    _unknown(source, "", data, TRUTH_KEYS)
    wires = data.get("wires", [])
    if not isinstance(wires, list) or len(wires) != scenario.n_wires:
        got = f"{len(wires)} [[wires]] tables" if isinstance(wires, list) else type(wires).__name__
        _fail(source, "wires", f"the scenario {scenario.name} has {scenario.n_wires} wire(s), the truth {got}",
              "give one [[wires]] table per wire of the scenario, in its order")  # fmt: skip
    for i, w in enumerate(wires):
        _unknown(source, f"wires[{i}].", _table(source, f"wires[{i}]", w), TRUTH_WIRE_KEYS)
    amplifier = _table(source, "amplifier", data.get("amplifier", {}))
    _unknown(source, "amplifier.", amplifier, ("latency_steps",))
    latency = _integer(source, "amplifier.latency_steps", amplifier.get("latency_steps", 0), 0, MAX_LATENCY_STEPS)
    raw_drift = data.get("drift", [])
    if not isinstance(raw_drift, list):
        _fail(source, "drift", "expected an array of tables", "write each drift as a [[drift]] table")
    drift = tuple(_parse_drift(source, f"drift[{k}]", _table(source, f"drift[{k}]", d), scenario.n_wires)
                  for k, d in enumerate(raw_drift))  # fmt: skip
    truth = Truth(tuple(dict(w) for w in wires), latency, drift, source)
    truth_scenario(scenario, truth)  # the values' types and ranges, as the scenario's own
    return truth


def _parse_drift(source: str, where: str, d: dict, n_wires: int) -> Drift:
    _unknown(source, f"{where}.", d, ("step", "wire", *DRIFT_FACTORS))
    for k in ("step", "wire"):
        if k not in d:
            _fail(source, f"{where}.{k}", "missing")
    step = _integer(source, f"{where}.step", d["step"], 0, 10_000_000)
    wire = _integer(source, f"{where}.wire", d["wire"], 0, n_wires - 1)
    factors = {}
    for key, name in DRIFT_FACTORS.items():
        if key in d:
            v = d[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or not 0 < v <= MAX_DRIFT_FACTOR:  # fmt: skip
                _fail(source, f"{where}.{key}", f"expected a number in (0, {MAX_DRIFT_FACTOR:g}], got {v!r}")
            factors[name] = float(v)
    if not factors:
        _fail(source, where, "names no parameter", f"give one or more of {', '.join(DRIFT_FACTORS)}")
    return Drift(step, wire, factors)


def load_truth(path: str | Path, scenario: Scenario) -> Truth:
    source = str(path)
    try:
        data = tomllib.loads(Path(path).read_bytes().decode("utf-8"))
    except FileNotFoundError:
        _fail(source, None, "file not found")
    except OSError as exc:
        _fail(source, None, f"cannot read the file ({exc.strerror})")
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        _fail(source, None, f"not a TOML file: {exc}")
    return parse_truth(data, scenario, source)


def truth_scenario(nominal: Scenario, truth: Truth) -> Scenario:
    """The scenario the rig's plant steps: the nominal's wires with the truth's parameters, on the
    rig's wall clock. A bad value is named by the truth file's key."""
    wires = [{**w, **t} for w, t in zip(nominal.to_dict()["wires"], truth.wires)]
    try:
        return nominal.with_changes(wires=wires, run={"mode": "realtime"})
    except ScenarioError as exc:
        if exc.key and exc.key.startswith("wires["):
            raise ScenarioError(truth.source, exc.key, exc.problem, exc.hint) from None
        raise


def told_scenario(nominal: Scenario) -> Scenario:
    """What the rig tells controllers and records: the nominal, on the rig's own clock."""
    return nominal.with_changes(run={"mode": "realtime"})


# ---- what stands between the controller and the plant ----


class Amplifier:
    """A delay line of latency_steps commands: what goes in at one tick comes out that many ticks
    later; until then the amplifier holds zero volts."""

    def __init__(self, latency_steps: int, n_electrodes: int) -> None:
        self._line: deque = deque((np.zeros(n_electrodes), 1.0, SAFE) for _ in range(latency_steps))

    def push(self, u, ac_scale: float, controller: str) -> tuple:
        self._line.append((np.array(u, dtype=float), float(ac_scale), controller))
        return self._line.popleft()


class Drifts:
    """The truth's drifts, set on the plant when their step comes."""

    def __init__(self, scenario: Scenario, drifts: tuple[Drift, ...]) -> None:
        from plant_fmu.parameters import model_parameters

        self._base = {k: np.array(v, dtype=float) for k, v in model_parameters(scenario).items()}
        self._pending = sorted(drifts, key=lambda d: d.step)
        self._current = {k: v.copy() for k, v in self._base.items()}

    def due(self, plant, step: int) -> None:
        """Before the step from ``step``: every drift whose step has come, set in step mode."""
        changed = set()
        while self._pending and self._pending[0].step <= step:
            d = self._pending.pop(0)
            for name, factor in d.factors.items():
                self._current[name][d.wire] = self._base[name][d.wire] * factor
                changed.add(name)
            log.info("drift at step %d: wire %d %s", step, d.wire, d.factors)
        if changed:
            plant.set_tunable({name: self._current[name] for name in sorted(changed)})


class RigService(TwinService):
    """The twin service as a device: the truth's plant, the nominal told, the applied command
    published, commands through the amplifier, drifts at their steps. In realtime mode every
    voltage the service applies, a controller's or its own zero volts, goes through ``_apply``:
    the one method overridden here."""

    def __init__(self, nominal: Scenario, truth: Truth, session, keys, **kwargs) -> None:
        stepped = truth_scenario(nominal, truth)
        super().__init__(stepped, session, keys, published_scenario=told_scenario(nominal), publish_applied=True,
                         **kwargs)  # fmt: skip
        self.amplifier = Amplifier(truth.latency_steps, stepped.n_electrodes)
        self.drifts = Drifts(stepped, truth.drift)

    def _apply(self, u, ac_scale: float, controller: str) -> None:
        # every voltage, a controller's or the safe one, passes the amplifier
        self.drifts.due(self.run_core.plant, self.run_core.step)
        super()._apply(*self.amplifier.push(u, ac_scale, controller))


# ---- the assembly ----


@dataclass(frozen=True)
class RigConfig:
    scenario: str
    truth: str
    device_id: str = "rig0"
    controllers: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    zenoh_config: str | None = None
    secure: str | None = None
    record: str | None = None
    force: bool = False
    max_steps: int | None = None
    start_timeout_s: float = 60.0
    command_timeout_s: float | None = None
    fmu: str | None = None
    verbose: bool = False


def _zenoh_config(config: RigConfig) -> str | None:
    if not config.secure:
        return config.zenoh_config
    if config.zenoh_config:
        raise UsageError("give --secure DIR or --zenoh-config FILE, not both")
    from twin.secure import SecureError, config_file

    try:
        return str(config_file(config.secure, "device", config.device_id))
    except SecureError as exc:
        raise UsageError(str(exc)) from None


def serve_rig(config: RigConfig) -> RunSummary | None:
    """Run the stand-in device to its end; the summary, or None when the run could not start."""
    from nanowire_core.bus import (
        DEFAULT_PORT,
        Keys,
        loopback_endpoint,
        make_config,
        open_session,
    )
    from nanowire_core.scenario import load_scenario
    from plant_fmu.build import cached_fmu
    from twin.serve import check_names, check_record_path, open_listen, stop_on_signals
    from twin.service import TwinStartError

    logging.basicConfig(level=logging.INFO if config.verbose else logging.WARNING, format="rig: %(message)s")
    try:
        nominal = load_scenario(config.scenario)
        if config.max_steps is not None:
            nominal = nominal.with_changes(run={"max_steps": config.max_steps})
        truth = load_truth(config.truth, nominal)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    check_names([config.device_id, *config.controllers])
    names = list(config.controllers) or [nominal.controller["name"]]
    check_record_path(config.record, False, config.force)
    zenoh_config = _zenoh_config(config)
    fmu = Path(config.fmu) if config.fmu else cached_fmu(nominal.structure)
    listen = list(config.listen) or ([] if zenoh_config else [loopback_endpoint(DEFAULT_PORT)])
    if not zenoh_config:
        open_listen(listen)
    make_config(listen, list(config.connect), zenoh_config)
    keys = Keys(config.device_id)
    with ExitStack() as stack:
        recorder = None
        if config.record:
            from twin.outputs import RunOutputs
            from twin.recording import Recorder

            # the scenario told; the hidden truth beside it, for checking what a calibration finds
            metadata = {"command": "rig", "device_id": config.device_id, "controllers": ",".join(names),
                        "truth": json.dumps({"wires": truth.wires, "latency_steps": truth.latency_steps,
                                             "drift": [asdict(d) for d in truth.drift]})}  # fmt: skip
            rec = Recorder(Path(config.record), told_scenario(nominal).to_dict(), metadata=metadata, fmu_path=fmu, flush_interval_s=0.5)
            stack.callback(rec.close)
            recorder = RunOutputs(told_scenario(nominal), keys, [rec], scene=False, truth=True)
        with open_session(listen=listen, connect=list(config.connect), config_file=zenoh_config) as session:
            service = RigService(nominal, truth, session, keys, controllers=names, recorder=recorder, fmu_path=fmu,
                                 command_timeout_s=config.command_timeout_s, start_timeout_s=config.start_timeout_s)  # fmt: skip
            stop_on_signals(service.stop)
            print(f"rig: device {config.device_id} on {', '.join(listen) or 'its configuration'}; "
                  f"waiting for {', '.join(names)}", file=sys.stderr, flush=True)  # fmt: skip
            try:
                summary = service.run()
            except TwinStartError as exc:
                print(f"error: {exc}", file=sys.stderr)
                return None
            time.sleep(0.2)  # let the summary and the last events leave before the session closes
    if config.record:
        summary.recording = config.record
    return summary
