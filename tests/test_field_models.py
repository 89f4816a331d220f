"""The field models through every layer: scenario keys, the FMU's electrostatics parameter and its
AC electrodes, the controllers' nominal field, the sweep's families."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from controller_service.nominal import NominalModel
from nanowire_core.scenario import ScenarioError, Scenario, load_scenario
from plant_fmu import coupling, physics
from plant_fmu.build import cached_fmu
from plant_fmu.model import Structure
from plant_fmu.variables import default_start_values
from twin.plant import PlantError, PlantRunner, scenario_parameters

U = np.array([50.0, -20.0, 10.0, 80.0, -60.0, 5.0])


def _gain(scenario, nominal=False) -> ca.Function:
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    return ca.Function("g", [x, y], [coupling.array_field_gain(x, y, **scenario.field_geometry(nominal))])


def _fmu_fields(scenario, u=U) -> tuple[np.ndarray, np.ndarray]:
    with PlantRunner(cached_fmu(scenario.structure)) as plant:
        plant.initialize(scenario_parameters(scenario))
        out = plant.step(u[: scenario.n_electrodes], 0.1).copy()
    return out[:3], out[3:5]


def _scenario(**device) -> Scenario:
    return load_scenario("paper-mpc-4").with_changes(device=device)


@pytest.mark.parametrize("device", [{}, {"field": "superposition"}, {"ac_electrodes": True},
                                    {"ac_electrodes": True, "ac_electrode_radius_um": 100.0, "ac_electrode_gap_um": 40.0},
                                    {"cover": "insulating", "cover_height_um": 250.0}],
                         ids=["array", "superposition", "ac-electrodes", "ac-electrodes-moved", "insulating-cover"])  # fmt: skip
def test_the_fmu_field_is_the_models_field_at_the_wires(device):
    sc = _scenario(**device)
    poses, (ex, ey) = _fmu_fields(sc)
    g = _gain(sc)
    n = sc.n_wires
    want = np.array([np.asarray(g(poses[0][i], poses[1][i])) @ U for i in range(n)])
    np.testing.assert_allclose(np.column_stack([ex, ey]), want, rtol=1e-12, atol=1e-9 * np.abs(want).max())


def test_the_models_differ_as_measured_and_superposition_is_the_isolated_disks():
    base = _scenario()
    d = base.device
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    old = ca.Function("o", [x, y], [physics.field_gain(x, y, d.rows, d.cols, 300e-6, 75e-6, 100e-6)])
    sup, arr, ac = (_gain(_scenario(**kw)) for kw in ({"field": "superposition"}, {}, {"ac_electrodes": True}))
    rng = np.random.default_rng(2)
    rel_arr, rel_ac = [], []
    for px, py in zip(rng.uniform(-300e-6, 900e-6, 50), rng.uniform(-300e-6, 600e-6, 50)):
        e_old, e_sup = np.asarray(old(px, py)) @ U, np.asarray(sup(px, py)) @ U
        np.testing.assert_allclose(e_sup, e_old, rtol=1e-12, atol=1e-12 * np.abs(e_old).max())
        e_arr, e_ac = np.asarray(arr(px, py)) @ U, np.asarray(ac(px, py)) @ U
        rel_arr.append(np.linalg.norm(e_arr - e_old) / np.linalg.norm(e_arr))
        rel_ac.append(np.linalg.norm(e_ac - e_arr) / np.linalg.norm(e_arr))
    assert 0.1 < np.median(rel_arr) < 0.4, np.median(rel_arr)  # about 22 % (docs/physics.md)
    assert 0.01 < np.median(rel_ac) < 0.2, np.median(rel_ac)  # the AC electrodes' share, about 5 %


def test_an_unknown_electrostatics_value_is_refused_with_its_reason():
    s = Structure(2, 3, 4)
    with PlantRunner(cached_fmu(s)) as plant:
        with pytest.raises(PlantError, match="electrostatics must be 1 .* or 0"):
            plant.initialize({"electrostatics": 2})


def test_the_fmu_default_is_the_array_solved_together():
    s = Structure(2, 3, 4)
    assert default_start_values(s)["electrostatics"] == coupling.ELECTROSTATICS.index("array")
    sc = _scenario()
    with PlantRunner(cached_fmu(s)) as plant:
        params = {k: v for k, v in scenario_parameters(sc).items() if k != "electrostatics"}
        plant.initialize(params)
        out = plant.step(U, 0.1).copy()
    np.testing.assert_array_equal(out[3:5], _fmu_fields(sc)[1])


def test_scenario_field_keys_check_and_round_trip():
    sc = load_scenario("paper-mpc-4")
    assert sc.field_model() == "array" and sc.field_model(nominal=True) == "array"
    assert not sc.structure.ac_electrodes
    cheap = sc.with_changes(nominal={"field": "superposition"}, device={"ac_electrodes": True})
    assert cheap.field_model() == "array" and cheap.field_model(nominal=True) == "superposition"
    assert cheap.structure.ac_electrodes and cheap.structure.tag.endswith("q")
    again = Scenario.from_dict(cheap.to_dict())
    assert again == cheap
    for change, key in (({"device": {"field": "fem"}}, "device.field"), ({"nominal": {"field": 1}}, "nominal.field"),
                        ({"device": {"ac_electrodes": "yes"}}, "device.ac_electrodes"),
                        ({"device": {"ac_electrode_radius_um": -1.0}}, "device.ac_electrode_radius_um")):  # fmt: skip
        with pytest.raises(ScenarioError, match=key):
            sc.with_changes(**change)


def test_the_controllers_predict_with_the_nominal_field():
    sc = load_scenario("paper-mpc-4")
    pos = sc.targets_m()
    for nominal, plant in (("superposition", "array"), ("array", "array")):
        model = NominalModel(sc.with_changes(nominal={"field": nominal}))
        g = _gain(sc.with_changes(device={"field": nominal}))
        want = np.array([np.asarray(g(px, py)) for px, py in pos])
        np.testing.assert_allclose(model.gains(pos), want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
    cheap = NominalModel(sc.with_changes(nominal={"field": "superposition"}))
    exact = NominalModel(sc)
    assert np.abs(cheap.gains(pos) - exact.gains(pos)).max() > 0.05 * np.abs(exact.gains(pos)).max()


def test_sweep_families_set_the_plant_and_nominal_fields(tmp_path):
    from twin.sweep import SpecError, family_scenario, load_spec

    spec = tmp_path / "s.toml"
    spec.write_text('controllers = ["mpc"]\n[[family]]\nname = "a"\ncases = 2\nnominal_field = "superposition"\n'
                    '[[family]]\nname = "b"\ndraws = "a"\ncases = 2\nfield = "superposition"\n')  # fmt: skip
    fams = {f.name: f for f in load_spec(spec).families}
    a, b = (Scenario.from_dict(family_scenario(fams[k], 0, 1)) for k in ("a", "b"))
    assert a.field_model() == "array" and a.field_model(nominal=True) == "superposition"
    assert b.field_model() == "superposition" and b.field_model(nominal=True) == "superposition"
    spec.write_text('controllers = ["mpc"]\n[[family]]\nname = "a"\nfield = "exact"\n')
    with pytest.raises(SpecError, match="family\\[0\\].field: unknown field model 'exact'"):
        load_spec(spec)


def test_under_an_insulating_cover_the_conductors_float_and_a_grounded_one_pulls_the_field_down():
    """Insulated, only voltage differences make a field (equal voltages: none at all); grounded,
    the cover takes field lines, so the far field is weaker than with no cover."""
    sc = _scenario(cover="insulating", cover_height_um=250.0)
    g = _gain(sc)
    pts = np.random.default_rng(4).uniform(-200e-6, 700e-6, (20, 2))
    ones = np.ones(sc.n_electrodes)
    for px, py in pts:
        gain = np.asarray(g(px, py))
        assert np.linalg.norm(gain @ ones) <= 1e-12 * np.abs(gain).max()
    far = np.array([1500e-6, 300e-6])
    e = {cover: np.linalg.norm(np.asarray(_gain(_scenario(cover=cover))(*far)) @ U) for cover in ("none", "grounded")}
    assert e["grounded"] < 0.5 * e["none"], e
    with pytest.raises(ScenarioError, match="device.cover_height_um: must be above height_um"):
        _scenario(cover="grounded", cover_height_um=80.0)


def test_an_fmu_with_a_cover_refuses_a_cover_below_the_wires():
    sc = _scenario(cover="insulating", cover_height_um=250.0)
    with PlantRunner(cached_fmu(sc.structure)) as plant:
        with pytest.raises(PlantError, match="cover_height .* must be above the wires' height"):
            plant.initialize({**scenario_parameters(sc), "cover_height": 50e-6})


def test_a_device_too_large_to_solve_is_refused_with_the_way_out():
    """More conductors than the solve handles: the scenario says so and how to go on (the FMU of
    such a structure carries only the superposition and refuses electrostatics = 1 as well)."""
    big = {"rows": 11, "cols": 10}
    with pytest.raises(ScenarioError, match='device.field: the array solved together handles at most 100.*superposition'):
        _scenario(**big)
    sc = _scenario(**big, field="superposition")
    assert sc.field_model(nominal=True) == "superposition" and not sc.structure.solvable
    with pytest.raises(ScenarioError, match="nominal.field"):
        sc.with_changes(nominal={"field": "array"})
    assert Structure(10, 10, 1).solvable and not Structure(10, 10, 1, ac_electrodes=True).solvable
