"""The wires' tunable parameters: set in FMPy's step mode, they change the motion from the next step."""

from __future__ import annotations

import numpy as np
import pytest
from fmpy import read_model_description

from nanowire_core.scenario import load_scenario
from plant_fmu.build import cached_fmu
from plant_fmu.variables import TUNABLE
from twin.plant import PlantError, open_plant

STEPS, AT = 12, 6


def _volts(n_electrodes: int) -> np.ndarray:
    return np.random.default_rng(3).choice([-1.0, 1.0], size=(STEPS, n_electrodes)) * 150.0


def _run(scenario, change: dict | None) -> np.ndarray:
    """Poses after each step; with change, tunable parameters set before step AT."""
    poses = []
    with open_plant(scenario) as plant:
        for k, u in enumerate(_volts(scenario.n_electrodes)):
            if change is not None and k == AT:
                plant.set_tunable(change)
            poses.append(plant.step(u, scenario.run.dt_s).copy()[:3])
    return np.array(poses)


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("one-wire")


def test_the_model_description_says_which_parameters_are_tunable(scenario):
    md = read_model_description(str(cached_fmu(scenario.structure)))
    variability = {v.name: v.variability for v in md.modelVariables if v.causality == "parameter"}
    assert {n for n, v in variability.items() if v == "tunable"} == set(TUNABLE)
    assert variability["viscosity"] == "fixed"


@pytest.mark.parametrize("name,factor", [("zeta_par", 1.5), ("epsilon", 0.5), ("zeta_perp", 2.0), ("kappa", 3.0)])
def test_a_tunable_parameter_set_in_step_mode_takes_effect_at_the_next_step(scenario, name, factor):
    base = _run(scenario, None)
    value = scenario.plant_parameters()[name] * factor
    changed = _run(scenario, {name: value})
    np.testing.assert_array_equal(changed[:AT], base[:AT])  # bit-identical before
    assert np.max(np.abs(changed[AT:] - base[AT:])) > 1e-9  # and moves otherwise from its step on


def test_the_same_value_set_again_changes_nothing(scenario):
    base = _run(scenario, None)
    same = _run(scenario, {"zeta_par": scenario.plant_parameters()["zeta_par"]})
    np.testing.assert_array_equal(same, base)


def test_a_negative_kappa_in_step_mode_is_refused_and_nothing_is_set(scenario):
    with open_plant(scenario) as plant:
        plant.step(np.zeros(scenario.n_electrodes), scenario.run.dt_s)
        with pytest.raises(PlantError, match="kappa must be >= 0"):
            plant.set_tunable({"kappa": np.array([-1.0])})
        assert np.all(np.isfinite(plant.step(np.zeros(scenario.n_electrodes), scenario.run.dt_s)))
