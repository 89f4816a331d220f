"""Lockstep shows its State again while it waits: a State lost on its way (in open mode, a flood of
forged States overruns the ring a controller keeps them in) costs a second, not the watchdog and a
safe step."""

from __future__ import annotations

import signal
import time

from busutil import StateWatcher, client_session, finish, start_controller, start_twin, stop_all
from twin.recording import read_recording
from twin.service import RESEND_S


def test_lockstep_shows_its_state_again_while_it_waits_and_goes_on_without_a_safe_step(tmp_path):
    rec = tmp_path / "resend.mcap"
    twin, ep = start_twin("one-wire", "--controller", "independent", "--max-steps", "200",
                          "--command-timeout", "60", record=rec)  # fmt: skip
    ctrl = start_controller("independent", ep)
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session)
            watcher.wait_step(20, timeout_s=120)
            ctrl.send_signal(signal.SIGSTOP)  # alive for Zenoh, but it hears nothing: as if its States were lost
            time.sleep(0.5)  # a command on its way when it stopped is applied meanwhile
            frozen = watcher.last_step
            deadline = time.monotonic() + 50  # inside the watchdog's 60 s at any load
            while sum(1 for s, _ in watcher.seen if s == frozen) < 3:
                assert time.monotonic() < deadline, f"State {frozen} was not shown again while the twin waited"
                time.sleep(0.05)
            ctrl.send_signal(signal.SIGCONT)
            out, err = finish(twin, timeout_s=120)
            watcher.close()
    finally:
        stop_all(twin, ctrl)
    assert twin.returncode == 0, err
    r = read_recording(rec)
    kinds = [e["kind"] for e in r.events()]
    assert "timeout" not in kinds and "safe" not in kinds, kinds
    assert [s["step"] for s in r.states()] == list(range(r.summary["steps"] + 1)), "the recording keeps one State a step"
    assert r.summary["steps"] > frozen and RESEND_S < 60, "and went on after the controller did"
