"""The plant's own parameter mapping: a scenario as the FMU's variables, typed by the variables
table, and the structure's tag read back by the code that writes it."""

from __future__ import annotations

import numpy as np
import pytest

from nanowire_core.scenario import NOMINAL_KEYS, bundled_scenarios, load_scenario
from plant_fmu.build import model_identifier, structure_of
from plant_fmu.model import GLOBAL_PARAMS, WIRE_PARAMS, Structure, pack_params
from plant_fmu.parameters import WIRE_KEYS, fmu_parameters, model_parameters, typed
from plant_fmu.variables import VARIABLES

PYTHON_TYPE = {"Float64": float, "Int32": int, "UInt64": int, "Boolean": bool}


@pytest.mark.parametrize("scenario", bundled_scenarios(), ids=lambda s: s.name)
def test_every_fmu_parameter_is_set_with_its_type(scenario):
    p = fmu_parameters(scenario)
    assert set(p) == {v.name for v in VARIABLES if v.causality == "parameter"}
    by_name = {v.name: v for v in VARIABLES}
    for name, value in p.items():
        v = by_name[name]
        if v.size == "wires":
            assert isinstance(value, np.ndarray) and value.shape == (scenario.n_wires,), name
        else:
            assert type(value) is PYTHON_TYPE[v.type], (name, type(value))


def test_the_wire_keys_are_the_nominal_keys_and_the_model_parameters():
    assert [key for key, _ in WIRE_KEYS.values()] == list(NOMINAL_KEYS)
    s = load_scenario("paper-mpc-5")
    assert tuple(model_parameters(s)) == WIRE_PARAMS + GLOBAL_PARAMS
    assert pack_params(s.structure, model_parameters(s)).shape == (s.structure.n_params,)


def test_fmu_parameters_carry_the_run_and_the_pose():
    s = load_scenario("paper-mpc-4").with_changes(run={"seed": 7, "noise": True, "substeps": 12},
                                                  device={"field": "superposition"})  # fmt: skip
    p = fmu_parameters(s)
    assert (p["seed"], p["noise"], p["substeps"], p["electrostatics"]) == (7, True, 12, 0)
    np.testing.assert_array_equal(p["x0"], [w.x_um * 1e-6 for w in s.wires])
    np.testing.assert_array_equal(p["theta0"], np.deg2rad([w.theta_deg for w in s.wires]))
    assert p["u_bound"] == s.device.u_bound_V and p["pitch"] == s.device.pitch_um * 1e-6


def test_typed_refuses_what_is_not_a_parameter():
    for name in ("x", "u", "ac_scale", "bogus"):
        with pytest.raises(KeyError, match=name):
            typed(name, 1.0)
    assert typed("seed", np.uint64(3)) == 3 and type(typed("noise", np.bool_(True))) is bool


@pytest.mark.parametrize("s", [Structure(2, 3, 4), Structure(1, 1, 1, True), Structure(5, 5, 3, False, "grounded"),
                               Structure(20, 20, 99, True, "insulating")], ids=lambda s: s.tag)  # fmt: skip
def test_structure_tag_round_trips(s):
    assert Structure.from_tag(s.tag) == s
    assert structure_of(model_identifier(s)) == s


@pytest.mark.parametrize("tag", ["", "r2c3", "r2c3w4x", "r02c3w4", "r2c3w4gq", "r2c3w4qq", "R2C3W4", "r2c3w4 "])
def test_structure_from_tag_refuses_other_strings(tag):
    with pytest.raises(ValueError, match="not a structure's tag"):
        Structure.from_tag(tag)


def test_structure_from_tag_keeps_the_structure_limits():
    with pytest.raises(ValueError, match="1..99"):
        Structure.from_tag("r2c3w100")
    with pytest.raises(ValueError, match="model identifier"):
        structure_of("OtherPlant_r2c3w4")
