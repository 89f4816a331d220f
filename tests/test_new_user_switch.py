"""`twin switch NAME --wait S` over real processes: a realtime twin with two controllers, the
standby started late (as the MPC is while it compiles). The switch waits for it, saying so, and
takes effect once it is alive; with a short wait it gives up with the twin's reason."""

from __future__ import annotations

import json
import subprocess
import time

from busutil import ENV, cli, client_session, finish, start_controller, start_twin, StateWatcher, stop_all
from test_bus import write_scenario


def _switch(ep: str, name: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen(cli("switch", name, "--connect", ep, *args), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip


def test_switch_waits_for_a_controller_that_starts_late(tmp_path):
    endless = write_scenario(tmp_path, "one-wire", name="endless-realtime",
                             run={"mode": "realtime", "dt_s": 0.05, "tolerance_um": 1e-9})  # fmt: skip
    twin, ep = start_twin(str(endless), "--controller", "zero", "--controller", "independent",
                          "--max-steps", "10000000")  # fmt: skip
    procs = [twin, start_controller("zero", ep)]
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session, n_wires=1)
            watcher.wait_step(5, timeout_s=120)
            # a short wait gives up, after waiting, with the twin's reason
            t0 = time.monotonic()
            out, err = finish(_switch(ep, "independent", "--wait", "1.5"), timeout_s=60)
            assert time.monotonic() - t0 >= 1.5, "it waited"
            assert "waiting up to 1.5 s" in err and "'independent' is not alive" in err, err
            # a long one is still waiting when the controller starts, then switches to it
            waiting = _switch(ep, "independent", "--wait", "90", "--json")
            procs.append(waiting)
            time.sleep(3.0)
            assert waiting.poll() is None, f"the switch gave up: {waiting.communicate()}"
            procs.append(start_controller("independent", ep))
            out, err = finish(waiting, timeout_s=120)
            assert waiting.returncode == 0, err
            assert "waiting up to 90 s for it to start" in err
            ack = json.loads(out)
            assert ack["ok"] is True and ack["active"] == "independent" and ack["previous"] == "zero"
            watcher.close()
    finally:
        stop_all(*procs)


def test_wait_zero_refuses_at_once_and_a_negative_wait_is_a_usage_error(tmp_path):
    twin, ep = start_twin("one-wire", "--controller", "zero", "--max-steps", "10000000")
    try:
        t0 = time.monotonic()
        _, err = finish(_switch(ep, "independent", "--wait", "0"), timeout_s=60)
        assert "not alive" in err and "waiting" not in err and time.monotonic() - t0 < 30
        res = subprocess.run(cli("switch", "zero", "--connect", ep, "--wait", "-1"), capture_output=True,
                             text=True, env=ENV, timeout=60)  # fmt: skip
        assert res.returncode == 2 and "--wait" in res.stderr
    finally:
        stop_all(twin)
