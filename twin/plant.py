"""Step the plant FMU with FMPy: parameters from the scenario (``plant_fmu.parameters``), buffers
allocated once.

The hot path (``PlantRunner.step``) makes three raw FMI 3 calls through FMPy's ctypes bindings on
preallocated numpy buffers: SetFloat64 (voltages and AC scale), DoStep, GetFloat64 (all outputs).
"""

from __future__ import annotations

import ctypes
import shutil
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi3 import FMU3Slave

from plant_fmu.build import structure_of
from plant_fmu.model import Structure
from plant_fmu.parameters import fmu_parameters, typed
from plant_fmu.variables import BY_NAME

_STATUS = ["OK", "WARNING", "DISCARD", "ERROR", "FATAL", "PENDING"]
_OUTPUTS = ("x", "y", "theta", "Ex", "Ey")
# The FMI 3 setter and C type of each variable type of plant_fmu.variables.
_SETTERS = {
    "Float64": ("fmi3SetFloat64", ctypes.c_double),
    "Int32": ("fmi3SetInt32", ctypes.c_int32),
    "UInt64": ("fmi3SetUInt64", ctypes.c_uint64),
    "Boolean": ("fmi3SetBoolean", ctypes.c_bool),
}
# The scenario's parameters, as twin.replay and the tests have called them here.
scenario_parameters = fmu_parameters


class PlantError(RuntimeError):
    """The FMU refused a call; the message is the FMU's own reason."""


@dataclass(frozen=True)
class LogEntry:
    status: str
    category: str
    message: str


def _vr_array(names) -> ctypes.Array:
    vrs = [BY_NAME[n].vr for n in names]
    return (ctypes.c_uint32 * len(vrs))(*vrs)


def _ptr(a: np.ndarray):
    return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


class PlantRunner:
    """One FMU instance. Use as a context manager, or call close()."""

    def __init__(self, fmu_path: str | Path, instance_name: str = "plant") -> None:
        self.fmu_path = Path(fmu_path)
        self._unzip = extract(str(self.fmu_path))
        md = read_model_description(self._unzip)
        if md.fmiVersion != "3.0" or md.coSimulation is None:
            raise PlantError(f"{self.fmu_path}: expected an FMI 3.0 Co-Simulation FMU, got FMI {md.fmiVersion}")
        dims = {v.name: (int(v.dimensions[0].start) if v.dimensions else 1) for v in md.modelVariables}
        self.variables = frozenset(dims)  # an FMU of an earlier version has fewer parameters
        self.n_wires = dims["x"]
        self.n_electrodes = dims["u"]
        self.structure = _structure_from_identifier(md.coSimulation.modelIdentifier, self.n_wires, self.n_electrodes)
        self.log: deque[LogEntry] = deque(maxlen=1000)
        self._fmu = FMU3Slave(
            guid=md.guid,
            unzipDirectory=self._unzip,
            modelIdentifier=md.coSimulation.modelIdentifier,
            instanceName=instance_name,
        )
        self._fmu.instantiate(logMessage=self._on_log)
        f = self._fmu._functions
        self._set_f64, self._get_f64, self._do_step = f["fmi3SetFloat64"], f["fmi3GetFloat64"], f["fmi3DoStep"]
        self._inst = self._fmu.component
        n, m = self.n_wires, self.n_electrodes
        self._in_vr = _vr_array(("u", "ac_scale"))
        self._in = np.zeros(m + 1)
        self._in_ptr = _ptr(self._in)
        self._out_vr = _vr_array(_OUTPUTS)
        self._out = np.zeros(5 * n)
        self._out_ptr = _ptr(self._out)
        self._flags = [ctypes.c_bool() for _ in range(3)]
        self._last = ctypes.c_double()
        self._flag_refs = [ctypes.byref(b) for b in self._flags] + [ctypes.byref(self._last)]
        self.time = 0.0
        self.initialized = False

    # ---- life cycle ----

    def _on_log(self, env, status, category, message) -> None:
        self.log.append(LogEntry(_STATUS[status], category.decode(), message.decode()))

    def _check(self, status: int, what: str) -> int:
        if status > 1:
            reason = self.log[-1].message if self.log else "no reason logged"
            raise PlantError(f"{what}: {reason}")
        return status

    def initialize(self, parameters: dict, start_time: float = 0.0) -> None:
        """Set parameters (names of the FMU's variables, SI) and enter stepping mode."""
        fmu = self._fmu
        self._check(fmu._functions["fmi3EnterInitializationMode"](self._inst, False, 0.0, start_time, False, 0.0),
                    "enterInitializationMode")  # fmt: skip
        for name, value in parameters.items():
            self._set_parameter(name, value)
        self._check(fmu._functions["fmi3ExitInitializationMode"](self._inst), "exitInitializationMode")
        self.time = start_time
        self.initialized = True
        self._read_outputs()

    def _set_parameter(self, name: str, value) -> None:
        """One parameter, through the setter of its type in the variables table."""
        try:
            value = typed(name, value)
        except KeyError:
            raise PlantError(f"unknown plant parameter {name!r}") from None
        setter, ctype = _SETTERS[BY_NAME[name].type]
        values = np.atleast_1d(value)
        array = (ctype * values.size)(*values.tolist())
        self._check(self._fmu._functions[setter](self._inst, _vr_array((name,)), 1, array, values.size), f"set {name}")

    def set_tunable(self, parameters: dict) -> None:
        """Set tunable parameters (``plant_fmu.variables.TUNABLE``) in step mode: they take effect
        at the next step (a device's drift)."""
        for name, value in parameters.items():
            self._set_parameter(name, value)

    def reset(self) -> None:
        self._check(self._fmu._functions["fmi3Reset"](self._inst), "reset")
        self.initialized = False
        self.time = 0.0

    def close(self) -> None:
        if self._fmu is not None:
            try:
                if self.initialized:
                    self._fmu._functions["fmi3Terminate"](self._inst)
                self._fmu.freeInstance()
            finally:
                self._fmu = None
                shutil.rmtree(self._unzip, ignore_errors=True)

    def __enter__(self) -> PlantRunner:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- stepping ----

    def _read_outputs(self) -> None:
        self._check(self._get_f64(self._inst, self._out_vr, 5, self._out_ptr, self._out.size), "get outputs")

    def set_inputs(self, voltages: np.ndarray, ac_scale: float = 1.0) -> int:
        """Set voltages and AC scale; returns the FMU status (1 = warning, e.g. saturated)."""
        self._in[:-1] = voltages
        self._in[-1] = ac_scale
        return self._check(self._set_f64(self._inst, self._in_vr, 2, self._in_ptr, self._in.size), "set inputs")

    def step(self, voltages: np.ndarray, dt: float, ac_scale: float = 1.0) -> np.ndarray:
        """Apply voltages for dt seconds; returns the outputs as a (5, n) view: x, y, theta, Ex, Ey.

        The returned array is the runner's buffer: copy it to keep it past the next step.
        """
        self.set_inputs(voltages, ac_scale)
        self._check(self._do_step(self._inst, self.time, dt, True, *self._flag_refs), "doStep")
        self.time = self._last.value
        self._read_outputs()
        return self.outputs

    @property
    def outputs(self) -> np.ndarray:
        return self._out.reshape(5, self.n_wires)

    def state(self) -> np.ndarray:
        """X = [x, y, theta] (copy)."""
        return self._out[: 3 * self.n_wires].copy()


def _structure_from_identifier(identifier: str, n_wires: int, n_electrodes: int) -> Structure:
    """The structure the FMU was built for (``plant_fmu.build.structure_of``), checked against its sizes."""
    try:
        s = structure_of(identifier)
    except ValueError as exc:
        raise PlantError(f"not a nanowire plant FMU: {exc}") from None
    if s.n_electrodes != n_electrodes or s.n_wires != n_wires:
        raise PlantError(f"FMU {identifier}: variable sizes (u {n_electrodes}, x {n_wires}) do not match its name")
    return s


def open_plant(scenario, fmu_path: str | Path | None = None) -> PlantRunner:
    """Build or load the scenario's FMU, instantiate it and set the scenario's parameters."""
    from plant_fmu.build import cached_fmu

    path = fmu_path or cached_fmu(scenario.structure)
    runner = PlantRunner(path, instance_name=scenario.name)
    try:
        runner.initialize(fmu_parameters(scenario))
    except Exception:
        runner.close()
        raise
    return runner
