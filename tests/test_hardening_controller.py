"""A controller's memory under a flood of large forged States while its step waits: what queues is
bounded (the newest good state only), whatever arrives."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import psutil
import zenoh

from busutil import ENV, StateWatcher, cli, client_session, start_twin, stop_all
from test_bus import write_scenario

MB = 1_000_000


def _workers(pid: int) -> list[int]:
    return [c.pid for c in psutil.Process(pid).children() if "spawn_main" in " ".join(c.cmdline())]


def _peak_rss(pid: int) -> int:
    """The process's resident high-water mark, bytes."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmHWM")


def _forged_state(n_bytes: int) -> bytes:
    n = n_bytes // 24
    state = {"step": 10**9, "t_s": 0.0, "x_m": [1e-4] * n, "y_m": [0.0], "theta_rad": [0.0],
             "field_V_per_m": [[0.0, 0.0]]}  # fmt: skip
    return json.dumps(state).encode()


def test_forged_states_while_a_step_waits_grow_the_controller_by_at_most_50_mb(tmp_path):
    endless = write_scenario(tmp_path, "one-wire", name="endless", run={"tolerance_um": 1e-9, "noise": True})
    # the twin's watchdog and the controller's step budget far beyond the flood at any load: no step
    # may be taken while the stopped worker's step waits (the flood's premise, checked below)
    twin, ep = start_twin(str(endless), "--controller", "independent", "--max-steps", "1000000",
                          "--command-timeout", "600")  # fmt: skip
    ctrl = subprocess.Popen(cli("controller", "--controller", "independent", "--connect", ep, "--step-budget", "600"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
    worker = None
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session, n_wires=1)
            watcher.wait_step(20, timeout_s=120)
            (worker,) = _workers(ctrl.pid)
            os.kill(worker, signal.SIGSTOP)  # the controller's next step waits for its budget
            time.sleep(0.5)
            step = watcher.last_step
            before = psutil.Process(ctrl.pid).memory_info().rss
            pub = session.declare_publisher("nanowire/twin0/state", congestion_control=zenoh.CongestionControl.BLOCK)
            forged = _forged_state(3 * MB)
            for _ in range(200):
                pub.put(forged)
            time.sleep(2.0)  # for the last of them to arrive
            assert watcher.last_step == step, "the flood came while the controller's step waited"
            growth = _peak_rss(ctrl.pid) - before
            os.kill(worker, signal.SIGCONT)
            watcher.wait_step(step + 20, timeout_s=60)  # and the controller serves on
            assert ctrl.poll() is None
            watcher.close()
    finally:
        if worker is not None and psutil.pid_exists(worker):
            os.kill(worker, signal.SIGCONT)
        stop_all(twin, ctrl)
    assert growth <= 50 * MB, f"the controller grew by {growth / MB:.0f} MB"


def test_a_lockstep_state_shown_again_gets_the_same_answer_again_and_nothing_else_does():
    """Lockstep shows a State again only while it waits for its answer, so an answer lost on its
    way (a congested link, a subscriber the twin declared too lately for this session to know) is
    sent again, the same bytes; a new step is answered anew, a standby and realtime send nothing
    again. Pure logic: the run's answering state, with a publisher that keeps what it is given."""
    import types

    import numpy as np
    import zenoh

    from controller_service.service import _Run
    from nanowire_core.messages import DEFAULT_LIMITS, encode_state
    from nanowire_core.scenario import load_scenario

    class Kept:
        def __init__(self) -> None:
            self.puts: list[bytes] = []

        def put(self, payload: bytes) -> None:
            self.puts.append(payload)

    def answer(state, run) -> None:  # what the service sends: one command a step, its step in it
        run.send_command(state.step, b"command %d" % state.step)

    def state(step: int) -> zenoh.ZBytes:
        return zenoh.ZBytes(encode_state(step, 0.01 * step, np.zeros((5, 1))))

    def runs(mode: str) -> tuple[_Run, Kept]:
        scenario = load_scenario("one-wire").with_changes(run={"mode": mode})
        service = types.SimpleNamespace(limits=DEFAULT_LIMITS, _answer=answer, _garbage=None)
        pub = Kept()
        return _Run(service, scenario, 1.0, pub, Kept(), active=False), pub

    run, pub = runs("lockstep")
    run.offer(state(7))
    assert pub.puts == [], "a standby answers nothing"
    run.set_active(True)
    assert pub.puts == [b"command 7"]
    run.offer(state(7))  # shown again: the answer is sent again
    assert pub.puts == [b"command 7"] * 2
    run.offer(state(8))
    run.offer(state(8))
    assert pub.puts == [b"command 7"] * 2 + [b"command 8"] * 2
    run.set_active(False)
    run.offer(state(8))
    assert len(pub.puts) == 4, "no longer active: nothing again"

    run, pub = runs("realtime")
    run.set_active(True)
    run.offer(state(3))
    run.offer(state(3))  # a switch's copy in realtime: the held command stands, nothing again
    assert pub.puts == [b"command 3"]
