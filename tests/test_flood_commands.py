"""Floods of commands on the run's command keys.

The active controller flooding its own key with commands for steps the run is not at, in secure
mode with its own credentials (only it may put there): failed over to the standby, its key not
heard for a hold-off (Zenoh then sends the flood nowhere, seen from its own publisher), the run
driven on by the standby, and the twin's counts still. With nobody to take over, the flooding
controller is kept and the run goes on (slower), said in an event. And the channel that hears the
keys, on a real Zenoh session: every key, or the active controller's alone while any is muted."""

from __future__ import annotations

import signal
import time

import numpy as np

from busutil import StateWatcher, client_session, start_controller, start_twin, stop_all, stop_twin
from test_bus import write_scenario
from test_flood_mute import secure_pair
from test_secure import _session, _status, _wait_alive

from controller_service.service import RING
from nanowire_core.bus import Keys, free_port, loopback_endpoint, open_session
from nanowire_core.messages import encode_command, encode_json
from twin.client import ask
from twin.command_channel import CommandChannel
from twin.inbox import MUTE_MESSAGES
from twin.recording import read_recording

KEY = "nanowire/twin0/command/zero"


def _wrong_step(i: int) -> bytes:
    return encode_command("zero", 10**9 + i, np.zeros(6))  # a step no run reaches


def _muted_quietly(pub, watcher: StateWatcher, obs, within_s: float = 30.0) -> tuple[dict, dict, int, int]:
    """Flood until the publisher has nobody to send to; then, unheard throughout, the status after
    what was heard before is taken (0.3 s), and again 0.3 s later: the two statuses, the step at
    the first, and how many were sent unheard. Measured again if a hold-off ended meanwhile."""
    deadline, i = time.monotonic() + within_s, 0
    while time.monotonic() < deadline:
        pub.put(_wrong_step(i))
        i += 1
        if pub.matching_status.matching:
            continue
        sent_unheard, marks = 0, []
        for _ in range(2):
            end = time.monotonic() + 0.3
            while time.monotonic() < end and not pub.matching_status.matching:
                pub.put(_wrong_step(i))
                i, sent_unheard = i + 1, sent_unheard + 1
            marks.append((_status(obs), watcher.last_step))
        if not pub.matching_status.matching:  # (else the hold-off ended meanwhile)
            (before, step), (after, _) = marks
            return before, after, step, sent_unheard
    raise AssertionError(f"the twin kept hearing the flood: {i} commands sent, still matched")


def test_an_active_controller_flooding_its_key_is_failed_over_and_not_heard(tmp_path):
    d, twin, procs, rec = secure_pair(tmp_path, "--failover")
    try:
        with _session(d, "observer") as obs:
            watcher = StateWatcher(obs, n_wires=1)
            _wait_alive(obs, "independent")
            watcher.wait_step(20, timeout_s=120)
            # the active controller's own credentials: nobody else may put on its key
            with _session(d, "controller", "zero") as own:
                before, after, step, sent_unheard = _muted_quietly(own.declare_publisher(KEY), watcher, obs)
            watcher.wait_step(watcher.last_step + 100, timeout_s=60)  # the standby drives on
            _, err = stop_twin(twin, watcher)
    finally:
        stop_all(twin, *procs)
    assert twin.returncode == 0, err
    assert sent_unheard > 100, sent_unheard
    assert after["rejected"] == before["rejected"], "refusals counted while the key was not heard"
    assert after["command_mutes"] >= 1 and "zero" in after["commands_muted"], after
    assert after["active"] == "independent" and watcher.last_step > step, (after, step)
    r = read_recording(rec)
    events = r.events()
    muted = [e["detail"] for e in events if e["kind"] == "commands_muted" and e["detail"]["controller"] == "zero"]
    assert muted and muted[0]["key"] == KEY and muted[0]["messages_at_least"] > MUTE_MESSAGES, muted
    lost = [e["detail"] for e in events if e["kind"] == "controller_lost"]
    assert lost and lost[0]["controller"] == "zero" and "flooded its command key" in lost[0]["reason"], lost
    assert [e["detail"]["active"] for e in events if e["kind"] == "failover"] == ["independent"]
    assert any(c["controller"] == "independent" for c in r.commands()), "the standby never drove the run"


def test_an_active_controller_nobody_can_take_over_from_is_kept_and_said(tmp_path):
    rec = tmp_path / "run.mcap"
    twin, endpoint = start_twin("one-wire", "--max-steps", "10000000", "--controller", "zero", record=rec)
    ctrl = start_controller("zero", endpoint)
    try:
        with client_session(endpoint) as s:
            watcher = StateWatcher(s, n_wires=1)
            watcher.wait_step(20, timeout_s=120)
            pub, step = s.declare_publisher(KEY), watcher.last_step
            end, i = time.monotonic() + 1.5, 0
            while time.monotonic() < end:
                pub.put(_wrong_step(i))
                i += 1
            still_heard = pub.matching_status.matching
            watcher.wait_step(watcher.last_step + 50, timeout_s=60)
            _, err = stop_twin(twin, watcher)
    finally:
        stop_all(twin, ctrl)
    assert twin.returncode == 0, err
    assert still_heard and watcher.last_step > step + 50
    events = read_recording(rec).events()
    told = [e["detail"] for e in events if e["kind"] == "commands_flooded"]
    assert len(told) == 1 and told[0]["controller"] == "zero" and "--failover" in told[0]["reason"], told
    assert not [e for e in events if e["kind"] in ("controller_lost", "commands_muted", "timeout")]


def _samples(channel: CommandChannel, within_s: float = 2.0) -> list[str]:
    """The keys of what the channel brings until it has been quiet for a while."""
    keys, quiet_until = [], time.monotonic() + within_s
    while time.monotonic() < quiet_until:
        sample = channel.try_recv()
        if sample is None:
            time.sleep(0.01)
            continue
        keys.append(str(sample.key_expr).rsplit("/", 1)[-1])
        quiet_until = time.monotonic() + 0.5
    return keys


def test_the_channel_hears_every_key_or_the_active_ones_alone_while_any_is_muted():
    keys = Keys("channel-test")
    endpoint = loopback_endpoint(free_port())
    with open_session(listen=[endpoint]) as twin_side, open_session(connect=[endpoint]) as peer:
        channel = CommandChannel(twin_side, keys, 64)
        channel.open()
        put = lambda name: peer.put(keys.command_for(name), b"x")  # noqa: E731
        pubs = {name: peer.declare_publisher(keys.command_for(name)) for name in ("a", "b")}

        def heard(*names: str) -> None:  # until the peer knows the channel's subscriber (a declaration travels)
            deadline = time.monotonic() + 10
            while not all(pubs[n].matching_status.matching for n in names):
                assert time.monotonic() < deadline, f"the channel never subscribed to {names}"
                time.sleep(0.02)

        heard("a", "b")
        put("a"), put("b")
        assert _samples(channel) == ["a", "b"]
        now = time.monotonic()
        while not channel.count("*", 10, now):
            pass
        m = channel.mute("*", now)
        put("a")  # waiting in the old subscriber when the channel changes: taken first
        time.sleep(0.3)
        channel.follow("a")
        assert channel.exclusive and channel.wake_key == keys.command_for("a")
        heard("a")
        put("b"), put("a")
        assert _samples(channel) == ["a", "a"], "only the active controller's key while one is muted"
        channel.follow("b")  # another became active: its key alone
        heard("b")
        put("a"), put("b")
        assert _samples(channel) == ["b"]
        assert channel.hear_again(now + m.seconds / 2, "b") == [] and channel.exclusive
        assert channel.hear_again(now + m.seconds, "b") == ["*"] and not channel.exclusive
        assert channel.wake_key == keys.command_for("twin")
        heard("a", "b")
        put("a"), put("b")
        assert _samples(channel) == ["a", "b"], "every key once none is muted"
        channel.close()


def test_a_standby_whose_switch_event_is_lost_in_a_flood_of_events_still_takes_over(tmp_path):
    """A controller keeps only the newest few events: a flood of others (forged here, in open mode;
    the twin's own rejections under a command flood) can push a switch's event out before it is
    read. Made certain here: the standby is stopped while the switch's event and more events than
    it keeps after it arrive. It then learns it is active from the State the twin shows again."""
    rec = tmp_path / "run.mcap"
    endless = write_scenario(tmp_path, "one-wire", name="endless-one-wire", run={"tolerance_um": 1e-9, "noise": True})
    twin, endpoint = start_twin(str(endless), "--max-steps", "10000000", "--controller", "zero", record=rec)
    procs = [start_controller("zero", endpoint), start_controller("independent", endpoint)]
    noise = encode_json({"kind": "rejection", "step": 0, "t_s": 0.0, "detail": {"reason": "forged"}})
    try:
        with client_session(endpoint) as s:
            watcher = StateWatcher(s, n_wires=1)
            _wait_alive(s, "independent")
            watcher.wait_step(20, timeout_s=120)
            events = s.declare_publisher("nanowire/twin0/events")
            procs[1].send_signal(signal.SIGSTOP)
            try:
                reply = ask(s, Keys("twin0").select, '{"select": "independent"}', 10.0)
                assert reply.get("ok"), reply
                time.sleep(0.2)  # the switch's event on its way, then more than the controller keeps
                for _ in range(4 * RING):
                    events.put(noise)
                time.sleep(0.3)
            finally:
                procs[1].send_signal(signal.SIGCONT)
            switched_at = watcher.last_step
            watcher.wait_step(switched_at + 50, timeout_s=8)  # within the watchdog's 10 s
            _, err = stop_twin(twin, watcher)
    finally:
        stop_all(twin, *procs)
    assert twin.returncode == 0, err
    r = read_recording(rec)
    assert not [e for e in r.events() if e["kind"] in ("timeout", "safe", "controller_lost")]
    assert sum(c["controller"] == "independent" for c in r.commands()) >= 50


def test_a_copy_of_the_command_applied_last_is_no_refusal_but_another_for_that_step_is(tmp_path):
    """A controller sends its answer again when it sees its State shown again; a copy that arrives
    after the first was applied is no fault, and is neither recorded nor counted as refused. Any
    other command for that step still is."""
    twin, endpoint = start_twin("one-wire", "--max-steps", "10000000", "--controller", "zero")
    ctrl = start_controller("zero", endpoint)
    try:
        with client_session(endpoint) as s:
            watcher = StateWatcher(s, n_wires=1)
            watcher.wait_step(20, timeout_s=120)
            ctrl.send_signal(signal.SIGSTOP)  # the twin waits at a step, the one before it applied
            try:
                time.sleep(0.5)
                waiting = _status(s)["step"]  # the twin's own word: the watcher may lag behind it
                # what `zero` sent for the step before, byte for byte (the same encoder, zero volts)
                last = encode_command("zero", waiting - 1, np.zeros(6))
                before = _status(s)["rejected"]
                pub = s.declare_publisher(KEY)
                pub.put(last)
                time.sleep(0.5)
                copied = _status(s)["rejected"]
                pub.put(last.replace(b'"u_V":[0.0', b'"u_V":[1.0', 1))
                time.sleep(0.5)
                other = _status(s)["rejected"]
            finally:
                ctrl.send_signal(signal.SIGCONT)
            watcher.wait_step(waiting + 20, timeout_s=60)
            stop_twin(twin, watcher)
    finally:
        stop_all(twin, ctrl)
    assert copied == before, "a copy of the command applied last was refused"
    assert other == before + 1, "another command for the step applied last was not refused"
