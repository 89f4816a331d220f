"""A standby controller with valid credentials flooding its own diagnostics key, in secure mode:
the twin stops hearing it (Zenoh then sends the flood nowhere, seen from the standby's own
publisher), says so in one event, hears it again after the hold-off, and follows it once it is
made active, its diagnostics then never muted."""

from __future__ import annotations

import subprocess
import time

from busutil import ENV, StateWatcher, cli, stop_all, stop_twin, wait_listening
from test_bus import write_scenario
from test_secure import _controller, _secure_dir, _session, _status, _wait_alive

from nanowire_core.messages import encode_json
from twin.inbox import MUTE_MESSAGES
from twin.recording import read_recording

KEY = "nanowire/twin0/diagnostics/independent"


def _diagnostics(i: int) -> bytes:
    # steps no run reaches: what the flood got recorded is told apart from the controller's own
    return encode_json({"controller": "independent", "step": 10**9 + i, "solve_time_s": 0.001, "cost": None,
                        "status": "ok", "fallback": False, "worker_restarts": 0})  # fmt: skip


def _counted(st: dict) -> int:
    return st["rejected"] + st["dropped"]


def _muted_quietly(pub, watcher: StateWatcher, obs, within_s: float = 30.0) -> tuple[int, int, int]:
    """Flood until the standby's own publisher has nobody to send to, then on for a while with
    nobody to send to throughout: what the twin counted then, and again after; steps meanwhile."""
    deadline, i = time.monotonic() + within_s, 0
    while time.monotonic() < deadline:
        pub.put(_diagnostics(i))
        i += 1
        if pub.matching_status.matching:
            continue
        before, step = _status(obs), watcher.last_step
        sent_unheard, end = 0, time.monotonic() + 0.3
        while time.monotonic() < end and not pub.matching_status.matching:
            pub.put(_diagnostics(i))
            i, sent_unheard = i + 1, sent_unheard + 1
        after = _status(obs)
        if not pub.matching_status.matching and sent_unheard > 100:  # (else the hold-off ended meanwhile)
            # the status says so: the counts leave out what a muted peer sends
            assert after["mutes"] >= 1 and "independent" in after["muted"], after
            return _counted(before), _counted(after), watcher.last_step - step
    raise AssertionError(f"the twin kept hearing the flood: {i} diagnostics sent, still matched")


def secure_pair(tmp_path, *twin_args: str):
    """A secure twin on one wire that never arrives, recording, with `zero` active and `independent`
    standing by, each with its own credentials: (secure folder, twin, controllers, recording)."""
    d, port = _secure_dir(tmp_path)
    rec = tmp_path / "run.mcap"
    endless = write_scenario(tmp_path, "one-wire", name="endless-one-wire", run={"tolerance_um": 1e-9, "noise": True})
    twin = subprocess.Popen(cli("serve", str(endless), "--secure", str(d), "--json", "--controller", "zero",
                                "--controller", "independent", "--max-steps", "10000000", "--record", str(rec),
                                *twin_args),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
    wait_listening(port, twin)
    return d, twin, [_controller(d, "zero"), _controller(d, "independent")], rec


def test_a_flooding_standby_is_muted_heard_again_and_followed_when_active(tmp_path):
    d, twin, procs, rec = secure_pair(tmp_path)
    try:
        with _session(d, "observer") as obs:
            watcher = StateWatcher(obs, n_wires=1)
            _wait_alive(obs, "independent")
            watcher.wait_step(20, timeout_s=120)
            # the standby's own credentials and rules, unchanged: it may put on this key
            with _session(d, "controller", "independent") as standby:
                pub = standby.declare_publisher(KEY)
                deadline = time.monotonic() + 30
                while not pub.matching_status.matching:  # the twin hears its standby
                    assert time.monotonic() < deadline, "the twin never subscribed to the standby's diagnostics"
                    time.sleep(0.05)
                before, after, stepped = _muted_quietly(pub, watcher, obs)
                deadline = time.monotonic() + 30
                while not pub.matching_status.matching:  # the hold-off ends: heard again
                    assert time.monotonic() < deadline, "the standby was never heard again"
                    time.sleep(0.05)
            res = subprocess.run(cli("switch", "independent", "--secure", str(d), "--json"), capture_output=True,
                                 text=True, env=ENV, timeout=120)  # fmt: skip
            assert res.returncode == 0, res.stderr
            watcher.wait_step(watcher.last_step + 100, timeout_s=60)
            _, err = stop_twin(twin, watcher)
    finally:
        stop_all(twin, *procs)
    assert twin.returncode == 0, err
    assert after == before, f"counted {after - before} diagnostics while muted"
    assert stepped > 0, "the run stood still while the standby was muted"
    r = read_recording(rec)
    muted = [e["detail"] for e in r.events() if e["kind"] == "diagnostics_muted"]
    own = [m for m in muted if m["controller"] == "independent"]
    assert own and own[0]["key"] == KEY and own[0]["messages_at_least"] > MUTE_MESSAGES, muted
    assert "at least" in own[0]["reason"] and own[0]["muted_s"] >= 1.0
    # once active, every step it answered has its diagnostics recorded (the last perhaps after the end)
    driven = {c["step"] for c in r.commands() if c["controller"] == "independent"}
    recorded = {m["step"] for _, m in r.messages[KEY]}
    assert len(driven) >= 50 and len(driven - recorded) <= 1, (len(driven), len(driven - recorded))
    assert not [e for e in r.events() if e["kind"] in ("timeout", "safe", "controller_lost")]


def test_the_hold_off_doubles_while_the_flood_goes_on_and_starts_over_once_it_behaved():
    from twin.inbox import MUTE_FIRST_S, MUTE_MAX_S, Hearing

    h, now, holds = Hearing(), 100.0, []
    for _ in range(7):  # heard again, and at once over the budget again
        assert not any(h.count("x", 10, now) for _ in range(MUTE_MESSAGES)), "within the budget"
        assert h.count("x", 10, now), "one more is over it"
        m = h.mute("x", now)
        holds.append(m.seconds)
        assert h.muted("x", now + m.seconds / 2) and h.due(now + m.seconds / 2) == []
        now += m.seconds
        assert h.due(now) == ["x"]
        h.heard_again("x", now)
    assert holds == [min(MUTE_FIRST_S * 2**k, MUTE_MAX_S) for k in range(7)]
    assert m.messages == MUTE_MESSAGES + 1 and m.bytes == 10 * (MUTE_MESSAGES + 1)
    now += MUTE_MAX_S  # it behaved for as long as its last hold-off
    assert not h.muted("x", now)
    while not h.count("x", 1, now):
        pass
    assert h.mute("x", now).seconds == MUTE_FIRST_S
