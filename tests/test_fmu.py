"""The plant FMU, built from its C sources and loaded by FMPy."""

from __future__ import annotations

import numpy as np
import pytest
from fmpy import simulate_fmu
from fmpy.validation import validate_fmu

from plant_fmu.build import build_fmu, cached_fmu
from plant_fmu.model import PlantModel, Structure, integrate_reference, pack_params
from plant_fmu.physics import as_array
from plant_fmu.variables import default_start_values
from twin.plant import PlantError, PlantRunner

CONFIGS = [Structure(1, 1, 1), Structure(2, 3, 3), Structure(2, 3, 6), Structure(3, 3, 9)]


def start_parameters(s: Structure, **changes) -> dict:
    p = default_start_values(s)
    p.pop("u")
    p.pop("ac_scale")
    p.update(changes)
    return p


@pytest.fixture(scope="module")
def fmu_2x3() -> str:
    return str(cached_fmu(Structure(2, 3, 2)))


@pytest.mark.parametrize("fmi", [3, 2])
def test_fmu_validates_and_simulates(tmp_path, fmi):
    path = build_fmu(Structure(2, 3, 2), tmp_path / f"plant{fmi}.fmu", fmi=fmi)
    assert validate_fmu(str(path)) == []
    u1 = "u[1]" if fmi == 2 else "u"
    start = {u1: 150.0} if fmi == 2 else {"u": [150.0, 0, 0, 0, 0, 0]}
    result = simulate_fmu(str(path), stop_time=2.0, output_interval=0.1, start_values=start)
    x = result["x[1]"] if fmi == 2 else result["x"][:, 0]
    assert len(result) == 21
    assert np.all(np.isfinite(x))
    assert abs(x[-1] - x[0]) > 1e-7, "a 150 V electrode should move the wire"


def test_fmi2_and_fmi3_give_the_same_trajectory(tmp_path):
    s = Structure(2, 3, 2)
    u = [120.0, -80.0, 40.0, 0.0, 60.0, -30.0]
    r2 = simulate_fmu(
        str(build_fmu(s, tmp_path / "p2.fmu", fmi=2)),
        stop_time=3.0,
        output_interval=0.1,
        start_values={f"u[{j + 1}]": v for j, v in enumerate(u)},
    )
    with PlantRunner(cached_fmu(s)) as plant:
        plant.initialize(start_parameters(s))
        for _ in range(30):
            out = plant.step(np.array(u), 0.1)
    assert out[0] == pytest.approx([r2["x[1]"][-1], r2["x[2]"][-1]], rel=1e-12)
    assert out[2] == pytest.approx([r2["theta[1]"][-1], r2["theta[2]"][-1]], rel=1e-12)


@pytest.mark.parametrize("s", CONFIGS, ids=lambda s: s.tag)
def test_trajectory_equals_casadi_rk4(s):
    rng = np.random.default_rng(s.n_wires * 7 + s.n_electrodes)
    steps, substeps, dt = 25, 4, 0.1
    voltages = rng.uniform(-200, 200, size=(steps, s.n_electrodes))
    params = start_parameters(s, substeps=substeps, theta0=rng.uniform(-np.pi, np.pi, s.n_wires))
    x0 = np.concatenate([params["x0"], params["y0"], params["theta0"]])
    reference = integrate_reference(s, x0, voltages, pack_params(s, params), dt, substeps)
    with PlantRunner(cached_fmu(s)) as plant:
        plant.initialize(params)
        got = np.array([plant.step(u, dt)[:3].ravel().copy() for u in voltages])
    moved = np.abs(reference[-1] - x0)
    assert moved[: 2 * s.n_wires].max() > 1e-7, "random voltages should move the wires measurably"
    np.testing.assert_allclose(got, reference, rtol=1e-9, atol=0)


def test_field_outputs_equal_physics(fmu_2x3):
    s = Structure(2, 3, 2)
    params = start_parameters(s)
    u = np.array([50.0, -20.0, 10.0, 80.0, -60.0, 5.0])
    with PlantRunner(fmu_2x3) as plant:
        plant.initialize(params)
        out = plant.step(u, 0.1).copy()
    model, P = PlantModel(s), pack_params(s, params)
    ex, ey = model.fields(out[:3].ravel(), u, P, model.coupling(P, 1))
    np.testing.assert_allclose(out[3], as_array(ex), rtol=1e-12)
    np.testing.assert_allclose(out[4], as_array(ey), rtol=1e-12)


def test_zero_voltages_leave_only_ac_rotation(fmu_2x3):
    s = Structure(2, 3, 2)
    params = start_parameters(s, epsilon=np.array([0.7, 1.3]), omega_ac=0.8, theta0=np.array([0.1, -0.4]))
    with PlantRunner(fmu_2x3) as plant:
        plant.initialize(params)
        for _ in range(40):
            out = plant.step(np.zeros(6), 0.1, ac_scale=0.5)
        np.testing.assert_allclose(out[0], params["x0"], rtol=0, atol=0)
        np.testing.assert_allclose(out[1], params["y0"], rtol=0, atol=0)
        expected = params["theta0"] + params["epsilon"] * 0.8 * 0.25 * 4.0
        np.testing.assert_allclose(out[2], expected, rtol=1e-12)


def run_twice(path, params, steps=30, seed_b=None):
    def run(p):
        with PlantRunner(path) as plant:
            plant.initialize(p)
            return np.array([plant.step(np.full(6, 90.0), 0.1)[:3].ravel().copy() for _ in range(steps)])

    a = run(params)
    b = run({**params, "seed": seed_b} if seed_b is not None else params)
    return a, b


def test_noise_off_runs_are_identical(fmu_2x3):
    a, b = run_twice(fmu_2x3, start_parameters(Structure(2, 3, 2), noise=False))
    assert np.array_equal(a, b)


def test_same_seed_same_noisy_run_other_seed_differs(fmu_2x3):
    params = start_parameters(Structure(2, 3, 2), noise=True, seed=42)
    a, b = run_twice(fmu_2x3, params)
    assert np.array_equal(a, b), "equal seeds must give bit-identical runs"
    quiet, _ = run_twice(fmu_2x3, {**params, "noise": False})
    assert not np.array_equal(a, quiet), "noise on must change the run"
    _, c = run_twice(fmu_2x3, params, seed_b=43)
    assert not np.array_equal(a, c), "another seed must give another run"


def test_the_noise_has_the_brownian_size_of_the_physics(fmu_2x3):
    """Over 64 seeds, the mean square of each wire's displacement from the quiet run after 3 s is
    2 D_t t with D_t from physics.brownian_coefficients: 256 samples give it to about 9 %, so the
    30 % band is 3.4 standard deviations wide, and noise ten times too small (100 x in the mean
    square) or too large fails by far."""
    from plant_fmu.physics import brownian_coefficients

    params = start_parameters(Structure(2, 3, 2), noise=True)
    steps, dt = 30, 0.1
    quiet, _ = run_twice(fmu_2x3, {**params, "noise": False}, steps=steps)
    squares = []
    for seed in range(1, 65):
        noisy, _ = run_twice(fmu_2x3, {**params, "seed": seed}, steps=steps)
        squares.append((noisy[-1, :4] - quiet[-1, :4]) ** 2)  # x and y of both wires
    d_t, _ = brownian_coefficients(np.asarray(params["length"]), np.asarray(params["diameter"]),
                                   float(params["viscosity"]), float(params["temperature"]))  # fmt: skip
    expected = 2 * float(np.mean(as_array(d_t))) * steps * dt
    measured = float(np.mean(squares))
    assert 0.7 < measured / expected < 1.3, f"mean square {measured:.3g} m^2, Brownian {expected:.3g} m^2"


def test_nan_input_is_rejected_and_the_instance_keeps_running(fmu_2x3):
    with PlantRunner(fmu_2x3) as plant:
        plant.initialize(start_parameters(Structure(2, 3, 2)))
        before = plant.step(np.full(6, 50.0), 0.1).copy()
        for bad in (np.nan, np.inf, -np.inf):
            u = np.full(6, 50.0)
            u[3] = bad
            with pytest.raises(PlantError, match="non-finite"):
                plant.step(u, 0.1)
        assert np.array_equal(plant.outputs, before), "a rejected input must not change the state"
        after = plant.step(np.full(6, 50.0), 0.1)
        assert np.all(np.isfinite(after)) and plant.time == pytest.approx(0.2)


def test_voltage_beyond_bound_saturates_with_warning(fmu_2x3):
    s = Structure(2, 3, 2)
    with PlantRunner(fmu_2x3) as plant, PlantRunner(fmu_2x3) as ref:
        plant.initialize(start_parameters(s, u_bound=100.0))
        ref.initialize(start_parameters(s, u_bound=100.0))
        status = plant.set_inputs(np.array([250.0, -300.0, 0, 0, 0, 0]))
        assert status == 1, "saturation is a warning"
        warnings = [e.message for e in plant.log if e.status == "WARNING"]
        assert any("electrode 1" in w and "saturated to 100 V" in w for w in warnings), warnings
        assert any("electrode 2" in w and "saturated to -100 V" in w for w in warnings), warnings
        a = plant.step(np.array([250.0, -300.0, 0, 0, 0, 0]), 0.1)
        b = ref.step(np.array([100.0, -100.0, 0, 0, 0, 0]), 0.1)
        assert np.array_equal(a, b)


@pytest.mark.parametrize(
    "name, value, reason",
    [
        ("viscosity", 0.0, "viscosity must be finite and > 0"),
        ("viscosity", -1.0, "viscosity must be finite and > 0"),
        ("temperature", np.nan, "non-finite"),
        ("electrode_radius", 200e-6, "less than half the pitch"),
        ("diameter", np.full(2, 20e-6), "length > diameter"),
        ("kappa", np.array([1.0, -1.0]), "kappa must be finite and >= 0"),
        ("substeps", 0, "substeps must be in 1..100000"),
    ],
)
def test_non_physical_parameters_give_an_error_with_reason(fmu_2x3, name, value, reason):
    s = Structure(2, 3, 2)
    plant = PlantRunner(fmu_2x3)
    try:
        with pytest.raises(PlantError, match=reason):
            plant.initialize(start_parameters(s, **{name: value}))
        assert any(reason in e.message for e in plant.log if e.status == "ERROR")
    finally:
        plant.close()
    # the process is fine: a good instance of the same FMU runs
    with PlantRunner(fmu_2x3) as good:
        good.initialize(start_parameters(s))
        assert np.all(np.isfinite(good.step(np.zeros(6), 0.1)))


def test_runner_reads_its_structure_and_sets_parameters_by_their_type(fmu_2x3):
    """The structure comes from the model identifier; each parameter is set through its type's setter
    (the variables table), and a name that is not a parameter is refused before the FMU sees it."""
    s = Structure(2, 3, 2)
    for name in ("u", "x", "bogus"):
        with PlantRunner(fmu_2x3) as plant:
            assert plant.structure == s
            with pytest.raises(PlantError, match=f"unknown plant parameter '{name}'"):
                plant.initialize({name: 1.0})
    with PlantRunner(fmu_2x3) as plant:  # UInt64 at its top, Boolean, Int32 and Float64 arrays
        plant.initialize(start_parameters(s, seed=2**64 - 1, noise=True, substeps=3, x0=[1e-4, 2e-4]))
        np.testing.assert_array_equal(plant.outputs[0], [1e-4, 2e-4])
        assert np.all(np.isfinite(plant.step(np.zeros(6), 0.1)))


def test_bad_step_size_and_late_parameter_are_refused(fmu_2x3):
    import ctypes

    from plant_fmu.variables import BY_NAME

    with PlantRunner(fmu_2x3) as plant:
        plant.initialize(start_parameters(Structure(2, 3, 2)))
        with pytest.raises(PlantError, match="step size must be finite and > 0"):
            plant.step(np.zeros(6), -0.1)
        vr = (ctypes.c_uint32 * 1)(BY_NAME["viscosity"].vr)
        value = (ctypes.c_double * 1)(0.5)
        status = plant._set_f64(plant._inst, vr, 1, value, 1)
        assert status == 3 and "fixed" in plant.log[-1].message
        assert np.all(np.isfinite(plant.step(np.zeros(6), 0.1)))


WATER = {"viscosity": 1e-3, "relative_permittivity": 80.0}


def _final_state(s: Structure, substeps: int, volts: float, fluid: dict, steps: int = 100) -> np.ndarray:
    """After 10 s of random +-volts on every electrode (the same draw for every call)."""
    voltages = np.random.default_rng(1).choice([-1.0, 1.0], size=(steps, s.n_electrodes)) * volts
    params = start_parameters(s, substeps=substeps, u_bound=max(volts, 200.0), **fluid)
    with PlantRunner(cached_fmu(s)) as plant:
        plant.initialize(params)
        for u in voltages:
            out = plant.step(u, 0.1)
    return out[:3].copy()


@pytest.mark.parametrize("volts, fluid", [(700.0, {}), (200.0, WATER)], ids=["oil-700V", "water-200V"])
def test_stiff_fields_match_a_1000_substep_reference(volts, fluid):
    """Beyond RK4's stability the default 10 substeps were silently wrong; now a step takes as many
    as the headings' relaxation needs."""
    s = Structure(2, 3, 6)
    got, ref = _final_state(s, 10, volts, fluid), _final_state(s, 1000, volts, fluid)
    assert np.max(np.abs(got[:2] - ref[:2])) * 1e6 <= 1e-3, "positions within 1e-3 um"
    turn = (got[2] - ref[2] + np.pi / 2) % np.pi - np.pi / 2  # a wire's heading is an axis: mod pi
    assert np.max(np.abs(turn)) <= 1e-4, "headings within 1e-4 rad"


def test_weak_fields_take_exactly_the_substeps_asked_for():
    s = Structure(2, 3, 6)
    volts, steps, substeps = 5.0, 20, 10
    voltages = np.random.default_rng(1).choice([-1.0, 1.0], size=(steps, s.n_electrodes)) * volts
    params = start_parameters(s, substeps=substeps)
    with PlantRunner(cached_fmu(s)) as plant:
        plant.initialize(params)
        for u in voltages:
            got = plant.step(u, 0.1)[:3].ravel().copy()
    model, P = PlantModel(s), pack_params(s, params)
    C = model.coupling(P, 1)
    x = np.concatenate([params["x0"], params["y0"], params["theta0"]])
    for u in voltages:
        for _ in range(substeps):
            x = as_array(model.rk4(x, u, 1.0, P, 0.1 / substeps, C))
    np.testing.assert_allclose(got, x, rtol=1e-12, atol=0)


# ---- what any importer may do -------------------------------------------------------------------


def _slave(path, fmi: int):
    import shutil
    import tempfile

    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi3 import FMU3Slave

    md = read_model_description(str(path))
    unzipped = extract(str(path), unzipdir=tempfile.mkdtemp(prefix="nanowire-test-"))
    cls = FMU3Slave if fmi == 3 else FMU2Slave
    slave = cls(guid=md.guid, unzipDirectory=unzipped, modelIdentifier=md.coSimulation.modelIdentifier,
                instanceName="test")
    return slave, {v.name: v.valueReference for v in md.modelVariables}, lambda: shutil.rmtree(unzipped, True)


def test_the_voltage_bound_applies_whatever_the_order_u_and_u_bound_are_set(fmu_2x3):
    from plant_fmu.variables import BY_NAME

    finals = []
    for order in (("u", "u_bound"), ("u_bound", "u")):
        slave, _, cleanup = _slave(fmu_2x3, 3)
        try:
            slave.instantiate()
            slave.enterInitializationMode()
            for name in order:
                values = [150.0, -150.0, 0, 0, 0, 0] if name == "u" else [100.0]
                slave.setFloat64([BY_NAME[name].vr], values)
            slave.exitInitializationMode()
            assert slave.getFloat64([BY_NAME["u"].vr], 6)[:2] == [100.0, -100.0], order
            slave.doStep(0.0, 0.1)
            finals.append(slave.getFloat64([BY_NAME["x"].vr], 2))
            slave.terminate()
            slave.freeInstance()
        finally:
            cleanup()
    assert finals[0] == finals[1]


def test_fmi2_checks_states_value_references_and_status_kinds(tmp_path):
    from fmpy.fmi1 import FMICallException as FMIError
    from fmpy.fmi2 import fmi2LastSuccessfulTime

    path = cached_fmu(Structure(2, 3, 2), fmi=2)
    slave, vrs, cleanup = _slave(path, 2)
    try:
        slave.instantiate()
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        slave.exitInitializationMode()
        slave.doStep(0.0, 0.1)
        with pytest.raises(FMIError):  # while stepping: it moved the time before
            slave.setupExperiment(startTime=5.0)
        assert slave.getRealStatus(fmi2LastSuccessfulTime) == pytest.approx(0.1)
        with pytest.raises(FMIError, match="discard"):
            slave.getRealStatus(0)  # fmi2DoStepStatus is not a Real status
        with pytest.raises(FMIError):
            slave.setInteger([vrs["substeps"] + 1], [5])  # no element 2 of a scalar
        with pytest.raises(FMIError):
            slave.getBoolean([vrs["noise"] + 7])
        assert slave.getInteger([vrs["substeps"]]) == [10]
        slave.doStep(0.1, 0.1)  # still stepping, from where it was
        assert slave.getRealStatus(fmi2LastSuccessfulTime) == pytest.approx(0.2)
        slave.terminate()
        slave.freeInstance()
    finally:
        cleanup()


@pytest.mark.parametrize("fmi", [3, 2])
def test_only_the_fmi_functions_are_exported(fmi, tmp_path):
    import shutil
    import subprocess
    import zipfile

    if shutil.which("nm") is None:
        pytest.fail("nm (binutils) is needed to list the binary's symbols")
    zipfile.ZipFile(cached_fmu(Structure(2, 3, 2), fmi=fmi)).extractall(tmp_path)
    (binary,) = tmp_path.glob("binaries/*/*.so")
    out = subprocess.run(["nm", "-D", "--defined-only", str(binary)], capture_output=True, text=True, check=True)
    names = [line.split()[-1] for line in out.stdout.splitlines() if line.strip()]
    assert names and all(n.startswith(f"fmi{fmi}") for n in names), [n for n in names if not n.startswith("fmi")]


@pytest.mark.parametrize("fmi", [3, 2])
def test_fmu_state_get_set_and_serialise_round_trip(fmi):
    """With noise on: the state includes the random generator, so a restored run repeats exactly."""
    from fmpy.fmi1 import FMICallException

    path = cached_fmu(Structure(2, 3, 2), fmi=fmi)
    slave, vrs, cleanup = _slave(path, fmi)
    x = [vrs["x[1]"], vrs["x[2]"]] if fmi == 2 else [vrs["x"]]
    noise = vrs["noise"]
    get = (lambda: slave.getReal(x)) if fmi == 2 else (lambda: slave.getFloat64(x, 2))
    get_state, set_state, free_state, ser, deser = (
        (slave.getFMUstate, slave.setFMUstate, slave.freeFMUstate, slave.serializeFMUstate, slave.deSerializeFMUstate)
        if fmi == 2 else
        (slave.getFMUState, slave.setFMUState, slave.freeFMUState, slave.serializeFMUState, slave.deserializeFMUState)
    )  # fmt: skip
    try:
        slave.instantiate()
        if fmi == 2:
            slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        (slave.setBoolean if fmi == 2 else slave.setBoolean)([noise], [True])
        slave.exitInitializationMode()
        t = 0.0
        for _ in range(5):
            slave.doStep(t, 0.1)
            t += 0.1
        state = get_state()
        blob = bytes(ser(state))
        for _ in range(5):
            slave.doStep(t, 0.1)
            t += 0.1
        after = get()
        set_state(state)
        for k in range(5):
            slave.doStep(0.5 + 0.1 * k, 0.1)
        assert get() == after, "restored: the same noisy steps again"
        free_state(state)
        restored = deser(blob)
        set_state(restored)
        for k in range(5):
            slave.doStep(0.5 + 0.1 * k, 0.1)
        assert get() == after, "deserialised: the same again"
        free_state(restored)
        with pytest.raises(FMICallException):
            deser(blob[:-1])
        broken = bytearray(blob)
        broken[0] ^= 0xFF
        with pytest.raises(FMICallException):
            deser(bytes(broken))
        header = 8 + 4 + 4 + 64  # magic, version, size, token: the body is the state itself
        garbage = blob[:header] + b"\xff" * (len(blob) - header)  # NaN everywhere, mode -1
        with pytest.raises(FMICallException):
            deser(garbage)
        with pytest.raises(FMICallException):  # a bound that is not positive is refused when set
            (slave.setReal if fmi == 2 else slave.setFloat64)([vrs["u_bound"]], [-5.0])
        slave.doStep(1.0, 0.1)  # the instance is fine after refused states
        slave.terminate()
        slave.freeInstance()
    finally:
        cleanup()


@pytest.mark.parametrize("fmi", [3, 2])
def test_directional_derivatives_match_finite_differences(fmi):
    """d(Ex, Ey)/du along a random seed, from CasADi's forward mode in the C, against central
    differences of the field outputs themselves (they feed through from u)."""
    s = Structure(2, 3, 2)
    n, m = s.n_wires, s.n_electrodes
    slave, vrs, cleanup = _slave(cached_fmu(s, fmi=fmi), fmi)
    rng = np.random.default_rng(4)
    if fmi == 3:
        u_vr, outs = [vrs["u"]], [vrs["Ex"], vrs["Ey"], vrs["x"]]

        def set_u(u):
            slave.setFloat64(u_vr, list(u))

        def fields():
            return np.array(slave.getFloat64([vrs["Ex"], vrs["Ey"]], 2 * n))

        def derivative(seed):
            return np.array(slave.getDirectionalDerivative(outs, u_vr, list(seed), 3 * n))
    else:
        u_vr = [vrs[f"u[{j + 1}]"] for j in range(m)]
        outs = [vrs[f"{k}[{i + 1}]"] for k in ("Ex", "Ey", "x") for i in range(n)]

        def set_u(u):
            slave.setReal(u_vr, list(u))

        def fields():
            return np.array(slave.getReal(outs[: 2 * n]))

        def derivative(seed):
            return np.array(slave.getDirectionalDerivative(outs, u_vr, list(seed)))
    try:
        slave.instantiate()
        if fmi == 2:
            slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        slave.exitInitializationMode()
        u = rng.uniform(-150, 150, m)
        set_u(u)
        slave.doStep(0.0, 0.1)  # the wires away from their start
        for _ in range(3):
            seed = rng.normal(size=m)
            set_u(u)
            d = derivative(seed)
            h = 1.0  # V: the field is linear in u, so the differences are exact but for rounding
            set_u(u + h * seed)
            plus = fields()
            set_u(u - h * seed)
            minus = fields()
            fd = (plus - minus) / (2 * h)
            assert np.allclose(d[: 2 * n], fd, rtol=1e-9, atol=1e-9 * np.abs(fd).max()), (d, fd)
            assert np.all(d[2 * n :] == 0.0), "positions do not move within an instant"
        slave.terminate()
        slave.freeInstance()
    finally:
        cleanup()
