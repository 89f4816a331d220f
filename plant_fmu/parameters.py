"""A scenario as the plant FMU's parameters: the one mapping from a scenario's device, fluid, AC,
wires and run settings to the FMU's variables (``plant_fmu.variables``), in SI.

``model_parameters`` gives the model's physical parameters (the names ``model.pack_params`` takes):
the plant's truth or, with ``nominal``, what the controllers believe; ``field_geometry`` the chip's
as ``coupling.array_field_gain`` takes them. ``fmu_parameters`` adds the initial pose and the run's
settings: every parameter an FMU is initialised with, each as the type the variables table gives it
(Float64 arrays or floats, Int32 and UInt64 ints, Booleans).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from plant_fmu.coupling import ELECTROSTATICS
from plant_fmu.model import GLOBAL_PARAMS, WIRE_PARAMS
from plant_fmu.variables import BY_NAME

UM = 1e-6

# FMU variable <- ([[wires]] key, scale to SI); a [nominal] table may give any of these keys.
WIRE_KEYS: dict[str, tuple[str, float]] = {
    "zeta_par": ("zeta_par_V", 1.0),
    "zeta_perp": ("zeta_perp_V", 1.0),
    "epsilon": ("epsilon", 1.0),
    "kappa": ("kappa", 1.0),
    "length": ("length_um", UM),
    "diameter": ("diameter_um", UM),
}
# FMU variable <- (scenario table, key, scale to SI).
GLOBAL_KEYS: dict[str, tuple[str, str, float]] = {
    "viscosity": ("fluid", "viscosity_Pa_s", 1.0),
    "relative_permittivity": ("fluid", "relative_permittivity", 1.0),
    "temperature": ("fluid", "temperature_K", 1.0),
    "height": ("device", "height_um", UM),
    "pitch": ("device", "pitch_um", UM),
    "electrode_radius": ("device", "electrode_radius_um", UM),
    "omega_ac": ("ac", "omega_rad_s", 1.0),
    "ac_electrode_radius": ("device", "ac_electrode_radius_um", UM),
    "ac_electrode_gap": ("device", "ac_electrode_gap_um", UM),
    "cover_height": ("device", "cover_height_um", UM),
}


def model_parameters(scenario, nominal: bool = False) -> dict[str, Any]:
    """The physical parameters in ``model.WIRE_PARAMS`` + ``GLOBAL_PARAMS`` order, SI (wire values as
    arrays). With ``nominal`` the wire values are the controllers' ([nominal], else the truth)."""
    out: dict[str, Any] = {}
    for name in WIRE_PARAMS:
        key, scale = WIRE_KEYS[name]
        out[name] = scenario.wire_values(key, nominal) * scale
    for name in GLOBAL_PARAMS:
        table, key, scale = GLOBAL_KEYS[name]
        out[name] = getattr(getattr(scenario, table), key) * scale
    return out


def field_geometry(scenario, nominal: bool = False) -> dict[str, Any]:
    """The keywords of ``coupling.array_field_gain`` for the plant's field or, with ``nominal``, the
    controllers' (the AC electrodes and the cover only where the device has them)."""
    d, p = scenario.device, model_parameters(scenario)
    ac = d.ac_electrodes
    return dict(rows=d.rows, cols=d.cols, pitch=p["pitch"], radius=p["electrode_radius"], height=p["height"],
                field=scenario.field_model(nominal), ac_radius=p["ac_electrode_radius"] if ac else None,
                ac_gap=p["ac_electrode_gap"] if ac else None, cover=d.cover,
                cover_height=p["cover_height"] if d.cover != "none" else None)  # fmt: skip


def fmu_parameters(scenario) -> dict[str, Any]:
    """Every parameter the scenario's FMU is initialised with: the plant's truth, the initial pose,
    the voltage bound and the run's settings, typed as in ``plant_fmu.variables``."""
    n = scenario.n_wires
    x0 = scenario.initial_state()
    run = scenario.run
    p = model_parameters(scenario)
    p.update(
        x0=x0[:n], y0=x0[n : 2 * n], theta0=x0[2 * n :],
        u_bound=scenario.device.u_bound_V,
        noise=run.noise, seed=run.seed, substeps=run.substeps,
        electrostatics=ELECTROSTATICS.index(scenario.field_model()),
    )  # fmt: skip
    return {name: typed(name, value) for name, value in p.items()}


_SCALARS = {"Float64": float, "Int32": int, "UInt64": int, "Boolean": bool}


def typed(name: str, value: Any) -> Any:
    """value as the FMU parameter ``name`` holds it: a float array for a wire block, else a scalar of
    the variable's type. KeyError names a variable the FMU does not have as a parameter."""
    v = BY_NAME.get(name)
    if v is None or v.causality != "parameter":
        raise KeyError(f"unknown plant parameter {name!r}")
    if v.size != "1":
        return np.asarray(value, dtype=float)
    return _SCALARS[v.type](value)
