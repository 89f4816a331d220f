"""A new user's first run: what a controller compiles on first use, and why, reaches the terminal
of `twin run` before the run's steps (it used to stay in the controller's log, with the run silent
at 0 steps for up to 100 s), with a line that counts the seconds while it compiles."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

from busutil import ENV, cli

from controller_service.compile_report import DONE, STARTED, Elapsed
from twin.launcher import ControllerLog

# A controller whose reset compiles a tiny function, as the MPC compiles its NLP: the same path
# (compiled.py, its cache and its lines) in a second instead of half a minute.
PLUGIN = '''
import casadi as ca
import numpy as np
from controller_service.base import Command, Controller, Diagnostics
from controller_service.compiled import compiled_functions

class TinyCompiled(Controller):
    name = "tiny-compiled"
    def reset(self, scenario):
        x = ca.SX.sym("x")
        (self.f,) = compiled_functions([("tiny_first_use", ca.Function("half", [x], [x / 2]))])
        self.m = scenario.device.rows * scenario.device.cols
    def step(self, observation):
        return Command(np.zeros(self.m) + float(self.f(0.0)), 1.0, Diagnostics(0.0, 0.0, "ok"))
'''


def _env(tmp_path: Path) -> dict:
    """A fresh cache for compiled problems (the plant FMUs shared with the usual cache, built
    already) and the plug-in on the path."""
    from plant_fmu.build import cache_dir

    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "fmu").symlink_to(cache_dir(), target_is_directory=True)
    plugin = tmp_path / "plugin"
    info = plugin / "nanowire_plugin_tiny-0.1.dist-info"
    info.mkdir(parents=True)
    (plugin / "nanowire_plugin_tiny.py").write_text(PLUGIN)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: nanowire-plugin-tiny\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[nanowire_twin.controllers]\ntiny-compiled = nanowire_plugin_tiny:TinyCompiled\n")
    path = os.pathsep.join(p for p in (str(plugin), ENV.get("PYTHONPATH")) if p)
    return dict(ENV, PYTHONPATH=path, NANOWIRE_TWIN_CACHE=str(cache))


def test_twin_run_shows_a_first_compile_on_its_own_terminal(tmp_path):
    args = cli("run", "one-wire", "--controller", "tiny-compiled", "--max-steps", "3", "--no-record")
    first = subprocess.run(args, capture_output=True, text=True, env=_env(tmp_path), timeout=180)
    assert first.returncode == 0, first.stderr
    lines = first.stderr.splitlines()
    said = [i for i, line in enumerate(lines) if line.startswith("controller tiny-compiled: compiling tiny_first_use")]
    assert said, first.stderr
    assert "first use" in lines[said[0]] and str(tmp_path / "cache" / "nlp") in lines[said[0]]
    assert any(line.startswith("controller tiny-compiled: compiled in ") for line in lines[said[0]:]), first.stderr
    assert "steps" in first.stdout and "3" in first.stdout


def test_a_controllers_compile_is_shown_with_its_seconds_counted_and_its_log_kept(tmp_path):
    script = (f"import sys, time; print({STARTED!r} + 'mpc_x to C (first use)', file=sys.stderr, flush=True); "
              f"time.sleep(1.6); print({DONE!r} + '1.6 s', file=sys.stderr, flush=True); "
              "print('another line', file=sys.stderr)")  # fmt: skip
    proc = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.PIPE, text=True)
    terminal = io.StringIO()
    log = ControllerLog("mpc", proc.stderr, count=True, terminal=terminal)
    proc.wait(timeout=30)
    kept = log.text()
    log.close()
    shown = terminal.getvalue()
    assert "controller mpc: compiling mpc_x to C (first use)\n" in shown
    assert "controller mpc: compiled in 1.6 s\n" in shown
    counted = [s for s in shown.split("\r") if s.startswith("controller mpc: compiling: 00:0")]
    assert len(counted) >= 2 and any("00:01" in s for s in counted), shown  # redrawn as the seconds pass
    assert shown.index("compiling mpc_x") < shown.index("compiling: 00:0") < shown.index("compiled in")
    assert "another line" not in shown and "another line" in kept and "compiling mpc_x" in kept


def test_the_counting_line_stops_when_told():
    terminal = io.StringIO()
    with Elapsed("work", file=terminal, tick_s=0.05) as line:
        import time

        time.sleep(0.3)
    line.close()  # twice: nothing more
    drawn = terminal.getvalue()
    assert drawn.count("work: 00:00") >= 3
    size = len(drawn)
    time.sleep(0.2)
    assert len(terminal.getvalue()) == size, "nothing drawn once closed"
    assert not Elapsed("quiet", enabled=False, file=terminal)._thread
