"""Scenario files: bundled set, validation messages, defaults, SI conversion."""

from __future__ import annotations

import copy
import itertools
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nanowire_core.scenario import (
    DEFAULT_SCENARIO,
    SCENARIO_DIR,
    Scenario,
    ScenarioError,
    bundled_names,
    bundled_scenarios,
    load_scenario,
)

EXPECTED_BUNDLED = {
    "one-wire",
    "paper-mpc-4",
    "paper-mpc-5",
    "paper-mpc-6",
    "paper-two-stage-3-k800",
    "paper-two-stage-3-k2500",
    "paper-two-stage-4-k800",
    "paper-two-stage-5-k3000",
}

MINIMAL = """\
name = "tiny"

[device]
rows = 2
cols = 3
pitch_um = 300
electrode_radius_um = 75
height_um = 100
u_bound_V = 200

[controller]
name = "mpc"
horizon = 10

[[wires]]
x_um = 100
y_um = 100
theta_deg = 0
target_x_um = 150
target_y_um = 120
zeta_par_V = 0.2
zeta_perp_V = 0.12
epsilon = 1.0
length_um = 10
diameter_um = 0.2

[[wires]]
x_um = 400
y_um = 200
theta_deg = 90
target_x_um = 420
target_y_um = 150
zeta_par_V = 0.25
zeta_perp_V = 0.15
epsilon = 0.7
length_um = 10
diameter_um = 0.2
"""


def write(tmp_path: Path, text: str, name: str = "case.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def error_of(path: Path) -> str:
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    return str(info.value)


# ---- bundled scenarios ------------------------------------------------------------------------


def test_bundled_set_is_complete_and_sorted():
    names = [s.name for s in bundled_scenarios()]
    assert set(names) == EXPECTED_BUNDLED
    assert names == sorted(names)
    assert bundled_names() == sorted(EXPECTED_BUNDLED)
    assert DEFAULT_SCENARIO in names


@pytest.mark.parametrize("name", sorted(EXPECTED_BUNDLED))
def test_bundled_loads_and_round_trips(name):
    s = load_scenario(name)
    assert s.name == name == Path(s.source).stem
    d = s.to_dict()
    # JSON-ready and exact through JSON.
    d2 = json.loads(json.dumps(d))
    assert d2 == d
    s2 = Scenario.from_dict(d2)
    assert s2 == s
    assert s2.to_dict() == d
    # Loading by path gives the same scenario.
    assert load_scenario(SCENARIO_DIR / f"{name}.toml") == s
    assert load_scenario(str(SCENARIO_DIR / f"{name}.toml")) == s
    assert s.summary_line().startswith(name)


@pytest.mark.parametrize("scenario", bundled_scenarios(), ids=lambda s: s.name)
def test_bundled_follow_the_paper_setup(scenario):
    s = scenario
    d = s.device
    assert (d.rows, d.cols, d.pitch_um, d.electrode_radius_um, d.height_um) == (2, 3, 300, 75, 100)
    assert (s.fluid.viscosity_Pa_s, s.fluid.relative_permittivity, s.fluid.temperature_K) == (
        0.217,
        2.17,
        298.0,
    )
    r = s.run
    assert (r.dt_s, r.tolerance_um, r.noise, r.seed, r.mode) == (0.1, 5.0, False, 1, "lockstep")
    assert s.nominal == {}
    ctrl = s.controller["name"]
    if ctrl == "two-stage":
        assert d.u_bound_V == 500
        assert r.max_steps == s.controller["k"] + 200
    else:
        assert ctrl == "mpc"
        assert d.u_bound_V == 200
        assert isinstance(s.controller["horizon"], int) and s.controller["horizon"] >= 1
    centres = d.electrode_centres_um()
    eps = [w.epsilon for w in s.wires]
    assert len(set(eps)) == len(eps)
    for w in s.wires:
        assert 0.1 <= w.zeta_par_V <= 0.3
        assert 0.5 <= w.zeta_perp_V / w.zeta_par_V <= 0.8
        assert 0.6 <= w.epsilon <= 1.4
        assert (w.length_um, w.diameter_um, w.kappa) == (10.0, 0.2, 1.0)
        for x, y in ((w.x_um, w.y_um), (w.target_x_um, w.target_y_um)):
            assert 0 < x < 600 and 0 < y < 300
            assert np.min(np.hypot(centres[:, 0] - x, centres[:, 1] - y)) > 75
        assert 20 <= math.hypot(w.target_x_um - w.x_um, w.target_y_um - w.y_um) <= 80
    for a, b in itertools.combinations(s.wires, 2):
        assert math.hypot(a.x_um - b.x_um, a.y_um - b.y_um) >= 40
        assert math.hypot(a.target_x_um - b.target_x_um, a.target_y_um - b.target_y_um) >= 40


def test_bundled_wire_sets_extend_each_other():
    by_name = {s.name: s for s in bundled_scenarios()}
    six = by_name["paper-mpc-6"].wires
    for s in by_name.values():
        assert s.wires == six[: s.n_wires]
    assert by_name["paper-mpc-4"].run.max_steps == 3000
    assert by_name["paper-mpc-5"].run.max_steps == 6000
    assert by_name["paper-mpc-6"].run.max_steps == 20000
    assert by_name["one-wire"].run.max_steps == 1000
    assert by_name["paper-two-stage-5-k3000"].controller["k"] == 3000


# ---- loading and defaults ---------------------------------------------------------------------


def test_reading_a_scenario_loads_no_casadi():
    """Every client reads scenarios (the controllers, the CLI, the sweep's workers): loading and
    validating one imports the plant's plain-Python parts only, never CasADi."""
    code = (
        "import sys, nanowire_core, nanowire_core.scenario as sc\n"
        "for s in sc.bundled_scenarios():\n"
        "    t = sc.Scenario.from_dict(s.to_dict(), source='again')\n"
        "    t.device.bounds_um(), t.device.ac_electrodes_um()\n"
        "sc.load_scenario('paper-mpc-4').with_changes(device={'ac_electrodes': True, 'cover': 'grounded'})\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('casadi', 'scipy', 'fmpy', 'zenoh')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out


def test_minimal_file_gets_defaults(tmp_path):
    s = load_scenario(write(tmp_path, MINIMAL))
    assert s.description == ""
    assert (s.fluid.viscosity_Pa_s, s.fluid.relative_permittivity, s.fluid.temperature_K) == (
        0.217,
        2.17,
        298.0,
    )
    assert s.ac.omega_rad_s == 1.0
    assert s.run.mode == "lockstep" and s.run.substeps == 10 and s.run.command_timeout_s == 0.5
    assert all(w.kappa == 1.0 for w in s.wires)
    # ints were accepted for floats and are floats now
    assert isinstance(s.device.pitch_um, float) and isinstance(s.wires[0].x_um, float)
    assert s.controller == {"name": "mpc", "horizon": 10}
    assert s.source == str(tmp_path / "case.toml")
    assert Scenario.from_dict(s.to_dict()) == s


def test_nominal_defaults_to_truth_and_overrides_apply(tmp_path):
    s = load_scenario(write(tmp_path, MINIMAL))
    truth, believed = s.plant_parameters(), s.plant_parameters(nominal=True)
    for k in truth:
        np.testing.assert_array_equal(truth[k], believed[k])

    text = MINIMAL + "\n[nominal]\nzeta_par_V = [0.3, 0.1]\nlength_um = [12, 8]\n"
    s = load_scenario(write(tmp_path, text))
    assert s.nominal == {"zeta_par_V": (0.3, 0.1), "length_um": (12.0, 8.0)}
    truth, believed = s.plant_parameters(), s.plant_parameters(nominal=True)
    np.testing.assert_allclose(believed["zeta_par"], [0.3, 0.1])
    np.testing.assert_allclose(truth["zeta_par"], [0.2, 0.25])
    np.testing.assert_allclose(believed["length"], [12e-6, 8e-6])
    np.testing.assert_allclose(truth["length"], [10e-6, 10e-6])
    for k in ("zeta_perp", "epsilon", "kappa", "diameter"):
        np.testing.assert_array_equal(truth[k], believed[k])
    d = s.to_dict()
    assert d["nominal"] == {"zeta_par_V": [0.3, 0.1], "length_um": [12.0, 8.0]}
    assert Scenario.from_dict(json.loads(json.dumps(d))) == s


def test_si_conversion():
    s = load_scenario(DEFAULT_SCENARIO)
    p = s.plant_parameters()
    assert p["pitch"] == pytest.approx(3e-4)
    assert p["electrode_radius"] == pytest.approx(75e-6)
    assert p["height"] == pytest.approx(1e-4)
    assert p["viscosity"] == 0.217 and p["omega_ac"] == 1.0
    np.testing.assert_allclose(p["length"], [10e-6] * 4)
    np.testing.assert_allclose(p["diameter"], [0.2e-6] * 4)
    n = s.n_wires
    x = s.initial_state()
    assert x.shape == (3 * n,)
    for i, w in enumerate(s.wires):
        assert x[i] == pytest.approx(w.x_um * 1e-6)
        assert x[n + i] == pytest.approx(w.y_um * 1e-6)
        assert x[2 * n + i] == pytest.approx(math.radians(w.theta_deg))
    t = s.targets_m()
    assert t.shape == (n, 2)
    assert t[1, 0] == pytest.approx(s.wires[1].target_x_um * 1e-6)
    assert t[1, 1] == pytest.approx(s.wires[1].target_y_um * 1e-6)
    assert s.tolerance_m == pytest.approx(5e-6)


def test_structure_and_pack_params():
    model = pytest.importorskip("plant_fmu.model")
    s = load_scenario("paper-mpc-5")
    st = s.structure
    assert (st.rows, st.cols, st.n_wires) == (2, 3, 5)
    vec = model.pack_params(st, s.plant_parameters())
    assert vec.shape == (st.n_params,)
    assert vec[st.param_offset("pitch")] == pytest.approx(3e-4)
    assert vec[st.param_offset("epsilon") + 4] == s.wires[4].epsilon


def test_with_changes_validates():
    s = load_scenario("one-wire")
    horizon = s.controller["horizon"]
    t = s.with_changes(run={"max_steps": 50}, controller={"horizon": horizon + 3})
    assert t.run.max_steps == 50 and t.controller["horizon"] == horizon + 3
    assert t.run.dt_s == s.run.dt_s and t.controller["name"] == "mpc"
    assert s.run.max_steps == 1000 and s.controller["horizon"] == horizon  # original unchanged
    with pytest.raises(ScenarioError, match=r"run\.max_steps"):
        s.with_changes(run={"max_steps": 0})


def test_to_dict_is_a_copy():
    s = load_scenario("one-wire")
    d = s.to_dict()
    horizon = s.controller["horizon"]
    d["controller"]["horizon"] = 99
    d["wires"][0]["x_um"] = 0.0
    assert s.controller["horizon"] == horizon != 99 and s.wires[0].x_um != 0.0


def test_unknown_bundled_name():
    with pytest.raises(ScenarioError) as info:
        load_scenario("paper-mpc-44")
    msg = str(info.value)
    assert "paper-mpc-44" in msg
    assert "did you mean 'paper-mpc-4'" in msg
    for name in EXPECTED_BUNDLED:
        assert name in msg


def test_missing_file(tmp_path):
    msg = error_of(tmp_path / "nope.toml")
    assert "nope.toml" in msg and "not found" in msg


def test_toml_syntax_error(tmp_path):
    text = MINIMAL.replace("rows = 2", "rows = = 2")
    path = write(tmp_path, text, "broken.toml")
    msg = error_of(path)
    assert str(path) in msg
    assert "line 4" in msg
    assert "TOML syntax error" in msg


# ---- validation messages ----------------------------------------------------------------------

BROKEN = [
    # (id, (text to replace, replacement) or ("", text to append), expected substrings)
    (
        "unknown key",
        ("pitch_um = 300", "pich_um = 300"),
        ["device.pich_um", "unknown key", "did you mean 'pitch_um'"],
    ),
    (
        "unknown section",
        ("[device]", "[devise]"),
        ["devise", "unknown key", "did you mean 'device'"],
    ),
    ("missing key", ("height_um = 100\n", ""), ["device.height_um", "missing", "add height_um"]),
    (
        "bool is not a number",
        ("height_um = 100", "height_um = true"),
        ["device.height_um", "expected a number", "boolean"],
    ),
    (
        "string is not a number",
        ("epsilon = 0.7", 'epsilon = "0.7"'),
        ["wires[1].epsilon", "expected a number", "string"],
    ),
    (
        "float rows",
        ("rows = 2", "rows = 2.0"),
        ["device.rows", "expected an integer", "without a decimal point"],
    ),
    ("rows range", ("rows = 2", "rows = 21"), ["device.rows", "1..20", "21"]),
    ("non-finite", ("u_bound_V = 200", "u_bound_V = inf"), ["device.u_bound_V", "finite"]),
    (
        "radius vs pitch",
        ("electrode_radius_um = 75", "electrode_radius_um = 150"),
        ["device.electrode_radius_um", "pitch_um / 2"],
    ),
    ("negative pitch", ("pitch_um = 300", "pitch_um = -300"), ["device.pitch_um", "> 0"]),
    (
        "length vs diameter",
        ("diameter_um = 0.2\n\n[[wires]]", "diameter_um = 20\n\n[[wires]]"),
        ["wires[0].length_um", "greater than diameter_um"],
    ),
    (
        "negative kappa",
        ("epsilon = 1.0\n", "epsilon = 1.0\nkappa = -1\n"),
        ["wires[0].kappa", ">= 0"],
    ),
    (
        "unknown wire key",
        ("epsilon = 1.0\n", "epsilon = 1.0\nepsilom = 2\n"),
        ["wires[0].epsilom", "did you mean 'epsilon'"],
    ),
    ("missing wire key", ("zeta_perp_V = 0.15\n", ""), ["wires[1].zeta_perp_V", "missing"]),
    (
        "outside the array",
        ("x_um = 400", "x_um = 1000"),
        ["wires[1].x_um", "outside the array region", "-300..900"],
    ),
    (
        "starts too close",
        ("x_um = 400\ny_um = 200", "x_um = 105\ny_um = 103"),
        ["wires[1]", "start", "10 um apart", "wires[0]"],
    ),
    (
        "targets too close",
        ("target_x_um = 420\ntarget_y_um = 150", "target_x_um = 152\ntarget_y_um = 121"),
        ["wires[1]", "target", "10 um apart"],
    ),
    (
        "bad mode",
        ("[controller]", '[run]\nmode = "lockstp"\n\n[controller]'),
        ["run.mode", "lockstep", "did you mean 'lockstep'"],
    ),
    ("seed negative", ("[controller]", "[run]\nseed = -1\n\n[controller]"), ["run.seed", ">= 0"]),
    (
        "substeps range",
        ("[controller]", "[run]\nsubsteps = 0\n\n[controller]"),
        ["run.substeps", "1..100000"],
    ),
    (
        "max_steps",
        ("[controller]", "[run]\nmax_steps = 0\n\n[controller]"),
        ["run.max_steps", ">= 1"],
    ),
    (
        "noise not bool",
        ("[controller]", '[run]\nnoise = "yes"\n\n[controller]'),
        ["run.noise", "boolean"],
    ),
    (
        "fluid viscosity",
        ("[controller]", "[fluid]\nviscosity_Pa_s = 0\n\n[controller]"),
        ["fluid.viscosity_Pa_s", "> 0"],
    ),
    ("controller name empty", ('name = "mpc"', 'name = ""'), ["controller.name", "non-empty"]),
    ("controller name missing", ('name = "mpc"\n', ""), ["controller.name", "missing"]),
    (
        "controller datetime",
        ("horizon = 10", "horizon = 1979-05-27"),
        ["controller.horizon", "unsupported"],
    ),
    (
        "nominal length",
        ("", "\n[nominal]\nepsilon = [1.0]\n"),
        ["nominal.epsilon", "1 value(s)", "2 wire(s)"],
    ),
    (
        "nominal unknown",
        ("", "\n[nominal]\nzeta_par = [1.0, 2.0]\n"),
        ["nominal.zeta_par", "did you mean 'zeta_par_V'"],
    ),
    (
        "nominal element",
        ("", '\n[nominal]\nepsilon = [1.0, "x"]\n'),
        ["nominal.epsilon[1]", "expected a number"],
    ),
    (
        "nominal geometry",
        ("", "\n[nominal]\ndiameter_um = [0.2, 11]\n"),
        ["nominal.diameter_um[1]", "greater than"],
    ),
    (
        "bad name",
        ('name = "tiny"', 'name = "my scenario"'),
        ["name", "not a valid scenario name"],
    ),
]


@pytest.mark.parametrize("edit,expected", [b[1:] for b in BROKEN], ids=[b[0] for b in BROKEN])
def test_broken_variants(tmp_path, edit, expected):
    old, new = edit
    if old:
        assert old in MINIMAL, old
        text = MINIMAL.replace(old, new, 1)
    else:
        text = MINIMAL + new
    path = write(tmp_path, text, "broken.toml")
    msg = error_of(path)
    assert msg.startswith(str(path) + ": "), msg
    for part in expected:
        assert part in msg, (part, msg)


def test_no_wires(tmp_path):
    # at the top: after [controller] it would belong to that table
    text = "wires = []\n" + MINIMAL.split("[[wires]]")[0]
    msg = error_of(write(tmp_path, text))
    assert "wires" in msg and "at least one wire" in msg


def test_missing_sections(tmp_path):
    no_device = MINIMAL.replace("[device]", "[other]")
    msg = error_of(write(tmp_path, no_device))
    assert "other" in msg and "unknown key" in msg
    d = load_scenario(write(tmp_path, MINIMAL)).to_dict()
    for key in ("device", "controller", "wires", "name"):
        broken = copy.deepcopy(d)
        del broken[key]
        with pytest.raises(ScenarioError) as info:
            Scenario.from_dict(broken, source="inline.json")
        assert str(info.value).startswith(f"inline.json: {key}: missing")


def test_from_dict_type_errors():
    d = load_scenario("one-wire").to_dict()
    bad = copy.deepcopy(d)
    bad["device"] = 5
    with pytest.raises(ScenarioError, match=r"<dict>: device: expected a table"):
        Scenario.from_dict(bad)
    bad = copy.deepcopy(d)
    bad["wires"] = bad["wires"][0]
    with pytest.raises(ScenarioError, match=r"wires: expected an array of tables"):
        Scenario.from_dict(bad)
    bad = copy.deepcopy(d)
    bad["run"]["dt_s"] = float("nan")
    with pytest.raises(ScenarioError, match=r"run\.dt_s: must be a finite number"):
        Scenario.from_dict(bad)
    bad = copy.deepcopy(d)
    bad["wires"][0]["kappa"] = True
    with pytest.raises(ScenarioError, match=r"wires\[0\]\.kappa: expected a number, got boolean"):
        Scenario.from_dict(bad)


def test_scenario_error_is_value_error_and_pickles():
    import pickle

    assert issubclass(ScenarioError, ValueError)
    err = ScenarioError("a.toml", "device.rows", "must be in 1..20, got 0", "use 2")
    back = pickle.loads(pickle.dumps(err))
    assert str(back) == str(err) == "a.toml: device.rows: must be in 1..20, got 0; use 2"
    assert (back.source, back.key) == ("a.toml", "device.rows")
