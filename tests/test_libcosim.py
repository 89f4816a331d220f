"""The FMI 2 FMU in another importer: libcosim (the Open Simulation Platform's co-simulation
library) steps it beside the FMI 3 FMU in FMPy, with the same voltages, to the same states."""

from __future__ import annotations

import numpy as np
from libcosimpy import CosimExecution as libcosim

from plant_fmu.build import cached_fmu
from plant_fmu.model import Structure
from plant_fmu.variables import BY_NAME, FMI2_VR_STRIDE, default_start_values
from twin.plant import PlantRunner


def test_libcosim_runs_the_fmi2_fmu_like_fmpy_runs_the_fmi3_fmu():
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    s = Structure(2, 3, 2)
    u = [120.0, -80.0, 40.0, 0.0, 60.0, -30.0]
    steps, dt = 30, 0.1
    execution = libcosim.CosimExecution.from_step_size(step_size=int(dt * 1e9))  # ns
    index = execution.add_local_slave(CosimLocalSlave(fmu_path=str(cached_fmu(s, fmi=2)), instance_name="plant"))
    for j, v in enumerate(u):
        assert execution.real_initial_value(index, BY_NAME["u"].vr * FMI2_VR_STRIDE + j, v)
    observer = CosimObserver.create_last_value()
    assert execution.add_observer(observer)
    assert execution.step(steps)
    vrs = [BY_NAME[k].vr * FMI2_VR_STRIDE + i for k in ("x", "y", "theta") for i in range(s.n_wires)]
    cosim = np.array(observer.last_real_values(index, vrs))

    params = default_start_values(s)
    params.pop("u")
    params.pop("ac_scale")
    with PlantRunner(cached_fmu(s)) as plant:
        plant.initialize(params)
        for _ in range(steps):
            out = plant.step(np.array(u), dt)
        fmpy = np.concatenate([out[0], out[1], out[2]])
    np.testing.assert_allclose(cosim, fmpy, rtol=1e-12, atol=1e-15)
    moved = np.abs(fmpy[:2] - default_start_values(s)["x0"])
    assert moved.max() > 1e-7, "the voltages move the wires: the comparison is not of two idle runs"
