"""Floods from peers that may put where they put (a standby on its own diagnostics key, anyone on
the active controller's command key): the run goes on, the active controller loses nothing, and
the recording keeps a bounded record with the counts of the rest."""

from __future__ import annotations

import json
import subprocess
import time

import numpy as np

from busutil import ENV, StateWatcher, cli, client_session, finish, start_controller, start_twin, stop_all, stop_twin, summary_of
from nanowire_core.messages import encode_command, encode_json
from twin.recording import read_recording

STEPS = 4000


def _flood(session, key: str, payload_of, seconds: float) -> int:
    pub = session.declare_publisher(key)
    end, i = time.monotonic() + seconds, 0
    while time.monotonic() < end:
        pub.put(payload_of(i))
        i += 1
    return i


def _run_under(tmp_path, key: str, payload_of, seconds: float = 1.5):
    rec = tmp_path / "run.mcap"
    twin, endpoint = start_twin("one-wire", "--max-steps", str(STEPS), "--controller", "zero", record=rec)
    ctrl = start_controller("zero", endpoint)
    try:
        with client_session(endpoint) as s:
            w = StateWatcher(s, n_wires=1)
            w.wait_step(20, timeout_s=120)
            sent = _flood(s, key, payload_of, seconds)
            w.close()
        out, err = finish(twin, timeout_s=300)
        assert twin.returncode == 0, err
    finally:
        stop_all(twin, ctrl)
    return summary_of(out), read_recording(rec), sent


def _diagnostics(name: str) -> bytes:
    """Valid diagnostics of about 30 KB (an estimate of 360 wires)."""
    per_wire = [0.123456789012345] * 360
    keys = ("zeta_par", "zeta_perp", "epsilon", "kappa", "zeta_par_std", "zeta_perp_std", "epsilon_std", "kappa_std")
    return encode_json({"controller": name, "step": 1, "solve_time_s": 0.001, "cost": None, "status": "ok",
                        "fallback": False, "worker_restarts": 0, "estimate": {"updates": 1, **{k: per_wire for k in keys}}})


def test_a_standby_flooding_its_own_diagnostics_is_summarised_and_the_active_loses_none(tmp_path):
    blob = _diagnostics("other")
    summary, r, sent = _run_under(tmp_path, "nanowire/twin0/diagnostics/other", lambda i: blob)
    assert summary["steps"] == STEPS
    topics = r.topics()
    kept = topics.get("nanowire/twin0/diagnostics/other", 0)
    assert sent > 1000, f"the flood sent only {sent}: it proves nothing"
    # 20 a second by name, a burst of 20, and 256 KiB a second together: a few dozen in 1.5 s
    assert kept <= 20 + 1.5 * 20 + 10, f"{kept} of {sent} standby diagnostics recorded whole"
    # all but perhaps the last step's, which may leave the controller after the run ended
    assert topics["nanowire/twin0/diagnostics/zero"] >= STEPS - 1, "the active controller's diagnostics were lost"
    overloads = [e["detail"] for e in r.events() if e["kind"] == "overload"]
    counted = sum(d.get("diagnostics", {}).get("other", 0) for d in overloads)
    assert counted > 0 and kept + counted <= sent, (kept, counted, sent)


def test_a_flood_of_wrong_steps_on_the_active_key_is_counted_and_recorded_bounded(tmp_path):
    summary, r, sent = _run_under(
        tmp_path, "nanowire/twin0/command/zero", lambda i: encode_command("zero", 10**9 + i, np.zeros(6)))
    assert summary["steps"] == STEPS, "the run must go on under the flood"
    assert sent > 1000, f"the flood sent only {sent}: it proves nothing"
    rejected = r.rejected()
    # at most 100 whole records a second for the key (the flood lasts 1.5 s: at most two windows and a bit)
    assert 0 < len(rejected) <= 300, len(rejected)
    assert all(x["key"] == "nanowire/twin0/command/zero" for x in rejected)
    suppressed = [e["detail"] for e in r.events() if e["kind"] == "rejections_suppressed"]
    unrecorded = sum(d.get("unrecorded", {}).get("nanowire/twin0/command/zero", 0) for d in suppressed)
    # every payload that reached the twin is either recorded whole or counted; none applied
    assert len(rejected) + unrecorded <= sent and unrecorded > 0
    assert all(c["controller"] == "zero" and c["step"] < STEPS for c in r.commands())
    assert len(r.commands()) == STEPS


def test_a_replay_onto_a_live_twin_is_counted_and_neither_applied_nor_recorded(tmp_path):
    """`twin replay` of an old run onto a live twin's keys: its diagnostics stay out of the live
    recording (they used to go in, indistinguishable from live ones), its commands are not applied."""
    from pathlib import Path

    old = Path(__file__).parent / "data" / "recording_before_the_field_model.mcap"
    rec = tmp_path / "live.mcap"
    twin, endpoint = start_twin("one-wire", "--max-steps", "10000000", "--controller", "zero", record=rec)
    ctrl = start_controller("zero", endpoint)
    try:
        with client_session(endpoint) as s:
            w = StateWatcher(s, n_wires=1)
            w.wait_step(5, timeout_s=120)
            w.close()
        res = subprocess.run(cli("replay", str(old), "--connect", endpoint, "--wait", "1", "--rate", "100"),
                             capture_output=True, text=True, env=ENV, timeout=120)  # fmt: skip
        assert res.returncode == 0, res.stderr
        res = subprocess.run(cli("status", "--connect", endpoint, "--json"), capture_output=True, text=True, env=ENV,
                             timeout=60)  # fmt: skip
        assert res.returncode == 0, res.stderr
        status = json.loads(res.stdout)
        out, err = stop_twin(twin)
        assert twin.returncode == 0, err
    finally:
        stop_all(twin, ctrl)
    assert status["replayed"] > 0, status
    r = read_recording(rec)
    assert "nanowire/twin0/diagnostics/mpc" not in r.topics(), "the replay's diagnostics went into the live recording"
    assert all(c["controller"] == "zero" for c in r.commands()) and not r.rejected()
