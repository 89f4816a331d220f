"""Hostile input: no payload ends a process, none is obeyed, and a run under attack is the run
without it.

The decoders are pure functions (property-tested here directly); the live test publishes
hypothesis-made payloads to a running twin and controller, real processes on loopback.
"""

from __future__ import annotations

import json
import math
import subprocess
import time

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from busutil import (
    ENV, cli, client_session, finish, start_controller, start_twin, StateWatcher, stop_all, stop_twin,
)  # fmt: skip
from nanowire_core.messages import (
    MessageRejected, bounded_payload, decode_diagnostics, decode_event, decode_select, decode_state,
    parse_command,
)  # fmt: skip
from twin.recording import read_recording

N_EL = 6
U_BOUND = 200.0
BAD_STEP = 10**9  # never the current step of a run here

DECODERS = [
    lambda b: parse_command(b, N_EL, U_BOUND),
    lambda b: decode_state(b, 1),
    decode_event,
    decode_diagnostics,
    decode_select,
]


def _json(d) -> bytes:
    return json.dumps(d, allow_nan=True).encode()


def _cmd(controller="independent", step=BAD_STEP, u=None, **extra) -> bytes:
    d = {"controller": controller, "step": step, "u_V": u if u is not None else [0.0] * N_EL, "ac_scale": 1.0}
    d.update(extra)
    return _json(d)


# The crash classes seen on the bus before the decoders were strict, each by name.
CRASHERS = {
    "brackets": b"[" * 100_000,
    "braces": b'{"a":' * 50_000,
    "5000-digit step": b'{"controller": "zero", "step": ' + b"9" * 5000 + b', "u_V": [0,0,0,0,0,0]}',
    "u_V 10**400": _cmd(u=[10**400] + [0] * 5, step=1),
    "ac_scale 10**400": _cmd(step=1, ac_scale=10**400),
    "u_V 1e400": b'{"controller": "zero", "step": 1, "u_V": [1e400,0,0,0,0,0]}',
    "u_V nested 500 deep": b'{"controller": "zero", "step": 1, "u_V": ' + b"[" * 500 + b"]" * 500 + b"}",
    "NaN": b'{"controller": "zero", "step": 1, "u_V": [NaN,0,0,0,0,0]}',
    "step 2**53 + 1": _cmd(step=2**53 + 1),
    "not UTF-8": b'{"controller": "\xff\xfe", "step": 1, "u_V": []}',
    "empty": b"",
    "huge": b'{"controller": "zero", "step": 1, "u_V": [' + b"0," * 200_000 + b"0]}",
}


@pytest.mark.parametrize("name", sorted(CRASHERS))
def test_each_crash_class_is_a_rejection_with_a_reason(name):
    for decode in DECODERS:
        with pytest.raises(MessageRejected) as exc:
            decode(CRASHERS[name])
        assert str(exc.value), "a rejection says why"


def test_reasons_name_the_problem():
    def reason(payload: bytes) -> str:
        with pytest.raises(MessageRejected) as exc:
            parse_command(payload, N_EL, U_BOUND)
        return str(exc.value)

    assert "over the limit of 65536 bytes" in reason(CRASHERS["huge"])
    assert "beyond float64" in reason(CRASHERS["u_V 1e400"])
    assert "out of range" in reason(CRASHERS["5000-digit step"])
    assert "not valid UTF-8 JSON" in reason(CRASHERS["NaN"])
    assert "beyond the bound of 200 V" in reason(_cmd(u=[250.0] + [0.0] * 5))
    assert "6 values" in reason(_cmd(u=[0.0] * 5))
    assert "unknown field" in reason(_cmd(extra=1))
    assert "ac_scale" in reason(_cmd(ac_scale=11.0))


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5),
    max_leaves=30,
)
command_like = st.fixed_dictionaries(
    {"controller": st.text(max_size=10) | st.integers(), "step": json_values, "u_V": json_values},
    optional={"ac_scale": json_values, "extra": json_values},
)
payloads = st.one_of(
    st.binary(max_size=200),
    json_values.map(_json),
    command_like.map(_json),
    st.builds(lambda head, n: head * n, st.sampled_from([b"[", b"{", b'{"a":', b"-", b"9"]), st.integers(0, 5000)),
)


@settings(max_examples=400, deadline=None)
@given(payloads)
def test_decoders_reject_or_return_valid_messages(payload):
    for decode in DECODERS:
        try:
            msg = decode(payload)
        except MessageRejected as exc:
            assert str(exc)
            continue
        # what a decoder lets through is what the schema promises
        for v in vars(msg).values() if hasattr(msg, "__dict__") else ():
            if isinstance(v, float):
                assert math.isfinite(v)
            if isinstance(v, int) and not isinstance(v, bool):
                assert abs(v) <= 2**53


@given(st.binary(max_size=5000))
def test_bounded_payload_keeps_a_kib_and_a_digest(raw):
    b = bounded_payload(raw)
    assert b["bytes"] == len(raw) and len(b["sha256"]) == 64
    assert len(b["head"].encode("utf-8", "surrogateescape")) <= 4 * 1024


# ---- live: a twin and a controller under attack ----


def _is_state(payload: bytes) -> bool:
    """A State of the one wire of these runs (any other wire count the controller must ignore)."""
    try:
        decode_state(payload, 1)
        return True
    except MessageRejected:
        return False


def _is_diagnostics(payload: bytes) -> bool:
    try:
        decode_diagnostics(payload)
        return True
    except MessageRejected:
        return False


def _is_applicable_command(payload: bytes, current_max_step: int) -> bool:
    try:
        return parse_command(payload, N_EL, U_BOUND).step <= current_max_step
    except MessageRejected:
        return False


finite = st.floats(-U_BOUND, U_BOUND, allow_nan=False)
good_u = st.lists(finite, min_size=N_EL, max_size=N_EL)
hostile_command = st.one_of(
    payloads,
    st.sampled_from(sorted(CRASHERS.values())),
    st.builds(lambda u: _cmd(u=u), good_u),  # a future step
    st.builds(lambda u, k: _cmd(u=u, step=k), good_u, st.integers(BAD_STEP, 2**53)),
    st.builds(lambda u, i, v: _cmd(step=0, u=u[:i] + [v] + u[i + 1:]), good_u, st.integers(0, N_EL - 1),
              st.floats(U_BOUND * 1.0001, 1e300) | st.sampled_from([math.nan, math.inf])),  # fmt: skip
    st.builds(lambda name: _cmd(controller=name, step=0), st.text(min_size=1, max_size=12)),  # name != key
)
# (key suffix, payload): everything the twin or the controller listens to
attack = st.one_of(
    st.tuples(st.just("command/independent"), hostile_command.filter(lambda p: not _is_applicable_command(p, 10**8))),
    st.tuples(st.sampled_from(["command/intruder", "command/rejected", "command/zero"]), hostile_command),
    st.tuples(st.sampled_from(["diagnostics/independent", "diagnostics/intruder"]),
              payloads.filter(lambda p: not _is_diagnostics(p))),
    st.tuples(st.just("state"), (payloads | hostile_command).filter(lambda p: not _is_state(p))),
    st.tuples(st.just("events"), payloads),
    st.tuples(st.just("control/select"), payloads),
    st.tuples(st.just("control"), payloads),
)


ROUNDS = 4


def _reaches_twin(key: str) -> bool:
    return key.startswith("command/") or key.startswith("diagnostics/")


def _write_scenario(tmp_path):
    """one-wire with noise (seeded) and a tolerance no run reaches: it goes on until stopped, the same every time."""
    from test_bus import write_scenario

    return write_scenario(tmp_path, "one-wire", name="endless-one-wire", run={"tolerance_um": 1e-9, "noise": True})


def _status(session) -> dict | None:
    for reply in session.get("nanowire/twin0/control", timeout=2.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return None


def test_hostile_traffic_changes_nothing_and_ends_nothing(tmp_path):
    scenario = str(_write_scenario(tmp_path))
    rec = tmp_path / "attacked.mcap"
    twin, ep = start_twin(scenario, "--controller", "independent", "--max-steps", "100000000", record=rec)
    ctrl = start_controller("independent", ep)
    sent_to_twin = [0]
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session, n_wires=1)
            watcher.wait_step(5, timeout_s=120)
            pubs: dict[str, object] = {}

            @settings(max_examples=60, deadline=None, database=None)
            @given(st.lists(attack, min_size=1, max_size=8))
            def attack_once(batch):
                before = _status(session)
                assert before is not None
                for _ in range(ROUNDS):  # spread over a few steps, so it lands between states and commands
                    for key, payload in batch:
                        full = f"nanowire/twin0/{key}"
                        if key.startswith("control"):
                            for _ in session.get(full, payload=payload, timeout=2.0):
                                pass
                            continue
                        pub = pubs.get(full) or pubs.setdefault(full, session.declare_publisher(full))
                        pub.put(payload)
                    time.sleep(0.002)
                n = ROUNDS * sum(1 for k, _ in batch if _reaches_twin(k))
                expected = before["rejected"] + n
                sent_to_twin[0] += n
                step = watcher.last_step
                deadline = time.monotonic() + 10
                while True:  # every payload that reached the twin is counted as rejected, none dropped
                    after = _status(session)
                    assert after is not None, "the twin answers status"
                    if after["rejected"] >= expected:
                        break
                    assert time.monotonic() < deadline, f"rejected {after['rejected']}, expected {expected}"
                    time.sleep(0.02)
                assert after["rejected"] == expected and after["dropped"] == 0
                assert twin.poll() is None and ctrl.poll() is None, "no process ended"
                watcher.wait_step(step + 3, timeout_s=10)  # and the run goes on

            attack_once()
            last = watcher.last_step
            watcher.wait_step(last + 20)
            out, err = stop_twin(twin, watcher)
    finally:
        stop_all(twin, ctrl)
    assert twin.returncode == 0, err
    attacked = read_recording(rec)
    assert attacked.complete
    steps = len(attacked.states()) - 1
    assert steps > 100
    assert len(attacked.rejected()) == sent_to_twin[0]
    assert {c["controller"] for c in attacked.commands()} == {"independent"}, "only the controller drove it"
    assert not [e for e in attacked.events() if e["kind"] in ("timeout", "safe", "controller_lost", "error")]

    # the same scenario and seed without the attack: the same states, bit for bit
    clean_rec = tmp_path / "clean.mcap"
    twin, ep = start_twin(scenario, "--controller", "independent", "--max-steps", str(steps), record=clean_rec)
    ctrl = start_controller("independent", ep)
    try:
        out, err = finish(twin, timeout_s=300)
    finally:
        stop_all(twin, ctrl)
    assert twin.returncode == 0, err
    clean = read_recording(clean_rec)
    assert clean.states() == attacked.states()
    assert [c["u_V"] for c in clean.commands()] == [c["u_V"] for c in attacked.commands()]


def test_forged_events_and_garbage_states_do_not_steer_a_controller(tmp_path):
    """Open mode: a forged finish or controller_lost, or a State that is not one, changes nothing."""
    twin, ep = start_twin("one-wire", "--controller", "zero", "--max-steps", "100000000")
    ctrl = start_controller("zero", ep)
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session, n_wires=1)
            watcher.wait_step(5, timeout_s=60)
            ev = session.declare_publisher("nanowire/twin0/events")
            state = session.declare_publisher("nanowire/twin0/state")
            for kind, detail in (("finish", {"success": True}), ("controller_lost", {"controller": "zero"}),
                                 ("switch", {"active": "intruder"})):  # fmt: skip
                ev.put(json.dumps({"kind": kind, "step": 0, "t_s": 0.0, "detail": detail}))
            for junk in (b"not json", b"[" * 100_000, b'{"step": 1}', _cmd()):
                state.put(junk)
            step = watcher.last_step
            watcher.wait_step(step + 200, timeout_s=30)
            assert ctrl.poll() is None, "the controller is still serving"
            res = subprocess.run(cli("status", "--connect", ep, "--json"), capture_output=True, text=True,
                                 env=ENV, timeout=30)  # fmt: skip
            st_ = json.loads(res.stdout)
            assert st_["active"] == "zero" and st_["phase"] == "running"
            watcher.close()
    finally:
        stop_all(twin, ctrl)


def test_a_flood_of_foreign_commands_neither_stalls_the_run_nor_fills_the_recording(tmp_path):
    rec = tmp_path / "flood.mcap"
    twin, ep = start_twin("one-wire", "--controller", "zero", "--max-steps", "100000000", record=rec)
    ctrl = start_controller("zero", ep)
    n = 20_000
    payload = _cmd(controller="intruder", step=0, u=[0.0] * N_EL) + b" " * 1000
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session, n_wires=1)
            watcher.wait_step(50, timeout_s=60)
            t0, s0 = time.monotonic(), watcher.last_step
            time.sleep(1.0)
            quiet_rate = (watcher.last_step - s0) / (time.monotonic() - t0)
            # BLOCK: every payload reaches the twin (Zenoh would otherwise drop some at the sender)
            pub = session.declare_publisher("nanowire/twin0/command/intruder",
                                            congestion_control=zenoh.CongestionControl.BLOCK)
            t0, s0 = time.monotonic(), watcher.last_step
            for _ in range(n):
                pub.put(payload)
            flood_s = time.monotonic() - t0
            time.sleep(max(0.0, 2.0 - flood_s))
            window_rate = (watcher.last_step - s0) / (time.monotonic() - t0)  # the flood and what follows
            deadline = time.monotonic() + 60
            while True:
                st = _status(session)
                if st["rejected"] + st["dropped"] >= n:  # every payload is accounted for
                    break
                assert time.monotonic() < deadline, st
                time.sleep(0.1)
            step = watcher.last_step
            watcher.wait_step(step + 100, timeout_s=10)
            stop_twin(twin, watcher)
    finally:
        stop_all(twin, ctrl)
    print(f"flood: {n} in {flood_s:.2f} s; {window_rate:.0f} steps/s over 2 s from its start, {quiet_rate:.0f} "
          f"without; rejected {st['rejected']}, dropped {st['dropped']}")
    # the active controller's diagnostics share the lane of the flood: some of them are dropped too
    assert n <= st["rejected"] + st["dropped"] <= n + watcher.last_step, st
    assert window_rate >= 0.5 * quiet_rate, f"{window_rate:.0f} steps/s with the flood, {quiet_rate:.0f} without"
    r = read_recording(rec)
    assert len(r.rejected()) == st["rejected"], {x["reason"] for x in r.rejected() if x["controller"] != "intruder"}
    assert rec.stat().st_size < 40e6, "1,000-byte payloads are recorded bounded, the dropped not at all"
    overload = [e for e in r.events() if e["kind"] == "overload"]
    assert sum(e["detail"]["dropped"] for e in overload) == overload[-1]["detail"]["dropped_total"] >= st["dropped"]
