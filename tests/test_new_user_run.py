"""A new user's run: `twin run --mode realtime` takes the run's simulated time (a viewer or a switch
can follow it), and the first compile of a controller's problem says what it compiles and why."""

from __future__ import annotations

import json
import subprocess

import casadi as ca

from busutil import ENV, cli


def test_twin_run_in_realtime_takes_its_simulated_time():
    res = subprocess.run(cli("run", "one-wire", "--controller", "zero", "--mode", "realtime", "--max-steps", "20",
                             "--no-record", "--json"), capture_output=True, text=True, env=ENV, timeout=120)  # fmt: skip
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["steps"] == 20 and summary["sim_time_s"] == 2.0
    # paced by the wall clock: never faster than the simulated time (lockstep takes a few ms)
    assert summary["wall_s"] >= 0.9 * summary["sim_time_s"], summary
    res = subprocess.run(cli("run", "one-wire", "--in-process", "--mode", "realtime"), capture_output=True,
                         text=True, env=ENV, timeout=120)  # fmt: skip
    assert res.returncode == 2 and "over the bus" in res.stderr


def test_a_first_compile_says_what_it_compiles_where_and_that_it_is_cached(tmp_path, monkeypatch, capsys):
    from controller_service.compiled import compiled_functions

    monkeypatch.setenv("NANOWIRE_TWIN_CACHE", str(tmp_path))
    x = ca.SX.sym("x")
    f = ca.Function("twice", [x], [2 * x])
    (first,) = compiled_functions([("tiny_problem", f)])
    err = capsys.readouterr().err
    assert float(first(3.0)) == 6.0
    assert "compiling tiny_problem to C" in err and "first use" in err and str(tmp_path) in err
    assert "compiled in" in err
    (again,) = compiled_functions([("tiny_problem", f)])
    assert float(again(4.0)) == 8.0
    assert "compiling" not in capsys.readouterr().err, "a cached problem loads without a word"
