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
from twin.inbox import MUTE_MESSAGES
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


# Messages as a sender of the right kind writes them, then one value swapped for a hostile one:
# these reach the decoders' checks past the JSON parser, where garbage does not.
finite_u = st.floats(-U_BOUND, U_BOUND, allow_nan=False)
hostile_value = st.one_of(  # just beyond each bound a decoder holds, or anything
    st.sampled_from([10**400, -(2**53) - 1, 2**53 + 1, 1e308, 1e300, U_BOUND * 1.0001, -U_BOUND * 1.0001, 1e3, 11.0,
                     -0.5, -1e-300, "", "x" * 65, True, None, [], [[]]]), json_values)  # fmt: skip
wire = st.floats(-1e-3, 1e-3, allow_nan=False)
VALID = [  # one strategy per decoder, in the order of DECODERS
    st.fixed_dictionaries({"controller": st.sampled_from(["zero", "independent", "a.b-c_9"]),
                           "step": st.integers(0, 2**53), "u_V": st.lists(finite_u, min_size=N_EL, max_size=N_EL)},
                          optional={"ac_scale": st.floats(0.0, 10.0)}),
    st.fixed_dictionaries({"step": st.integers(0, 2**53), "t_s": st.floats(0, 1e6), "x_m": st.lists(wire, min_size=1,
                           max_size=1), "y_m": st.lists(wire, min_size=1, max_size=1), "theta_rad": st.lists(
                           st.floats(-7, 7), min_size=1, max_size=1), "field_V_per_m": st.lists(st.tuples(
                           st.floats(-1e6, 1e6), st.floats(-1e6, 1e6)), min_size=1, max_size=1)}),
    st.fixed_dictionaries({"kind": st.sampled_from(["switch", "finish", "timeout"]), "step": st.integers(-2**53, 2**53),
                           "t_s": st.floats(0, 1e6), "detail": st.fixed_dictionaries({}, optional={
                           "active": st.text(max_size=8), "controller": st.text(max_size=8)})}),
    st.fixed_dictionaries({"controller": st.sampled_from(["zero", "mpc"]), "step": st.integers(-2**53, 2**53),
                           "solve_time_s": st.floats(0, 1e3)}, optional={"cost": st.floats(-1e9, 1e9) | st.none(),
                           "status": st.text(max_size=20), "fallback": st.booleans()}),
    st.fixed_dictionaries({"select": st.sampled_from(["zero", "mpc", "two-stage"])}),
]  # fmt: skip
valid_messages = st.one_of(*(s.map(lambda m, k=k: (k, m)) for k, s in enumerate(VALID)))


@st.composite
def near_valid(draw) -> dict:
    """A valid message with one field, or one element of a list field, replaced."""
    _, msg = draw(valid_messages)
    key = draw(st.sampled_from(sorted(msg)))
    if isinstance(msg[key], list) and msg[key] and draw(st.booleans()):
        msg[key][draw(st.integers(0, len(msg[key]) - 1))] = draw(hostile_value)
    else:
        msg[key] = draw(hostile_value)
    return msg


def _numbers(value):
    """Every number a decoded message holds, however deep (lists, tuples, arrays, fields)."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return
    if isinstance(value, (int, float)):
        yield value
    elif hasattr(value, "tolist"):
        yield from _numbers(value.tolist())
    elif isinstance(value, (list, tuple)):
        for v in value:
            yield from _numbers(v)
    elif hasattr(value, "__dataclass_fields__"):
        for name in value.__dataclass_fields__:
            yield from _numbers(getattr(value, name))


def _check_valid(kind: int, msg) -> None:
    """What a decoder lets through is what the schema promises, down to each element."""
    for v in _numbers(msg):
        assert math.isfinite(v) and abs(v) <= (2**53 if isinstance(v, int) else 1.8e308), (kind, msg)
    if kind == 0:  # a command checked against this device
        assert len(msg.u_V) == N_EL and all(abs(u) <= U_BOUND for u in msg.u_V), msg
        assert 0.0 <= msg.ac_scale <= 10.0 and 0 <= msg.step <= 2**53, msg
        assert isinstance(msg.controller, str) and 1 <= len(msg.controller) <= 64, msg
    elif kind == 1:  # a State of one wire
        assert msg.x_m.shape == msg.y_m.shape == msg.theta_rad.shape == (1,) and msg.step >= 0, msg
    elif kind in (3, 4):
        name = msg if kind == 4 else msg.controller
        assert isinstance(name, str) and 1 <= len(name) <= 64, msg
        if kind == 3:
            assert msg.solve_time_s >= 0, msg


def _decode_all(payload: bytes) -> int:
    """Decode payload with every decoder; the count that accepted it."""
    accepted = 0
    for kind, decode in enumerate(DECODERS):
        try:
            msg = decode(payload)
        except MessageRejected as exc:
            assert str(exc)
            continue
        _check_valid(kind, msg)
        accepted += 1
    return accepted


@settings(max_examples=400, deadline=None)
@given(payloads)
def test_decoders_reject_or_return_valid_messages(payload):
    _decode_all(payload)


@settings(max_examples=400, deadline=None)
@given(near_valid())
def test_a_valid_message_with_one_value_gone_wrong_is_refused_or_still_valid(msg):
    _decode_all(_json(msg))


@settings(max_examples=200, deadline=None)
@given(valid_messages)
def test_every_valid_message_is_accepted_by_its_decoder(kind_and_msg):
    """The half above that lets messages through: a sender's valid message decodes, to what was sent."""
    kind, sent = kind_and_msg
    _decode_all(_json(sent))
    got = DECODERS[kind](_json(sent))
    if kind == 4:
        assert got == sent["select"]
        return
    assert got.step == sent["step"]
    if kind == 0:
        assert (got.controller, got.u_V, got.ac_scale) == (sent["controller"], sent["u_V"], sent.get("ac_scale", 1.0))
    elif kind == 1:
        assert got.x_m.tolist() == sent["x_m"] and got.theta_rad.tolist() == sent["theta_rad"]
    elif kind == 2:
        assert got.kind == sent["kind"] and got.active == sent["detail"].get("active")
    else:
        assert (got.controller, got.solve_time_s) == (sent["controller"], sent["solve_time_s"])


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
    # the twin answers between its steps: at a load of 20 on two cores that took over 2 s
    for reply in session.get("nanowire/twin0/control", timeout=30.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return None


def test_hostile_traffic_changes_nothing_and_ends_nothing(tmp_path):
    scenario = str(_write_scenario(tmp_path))
    rec = tmp_path / "attacked.mcap"
    twin, ep = start_twin(scenario, "--controller", "independent", "--max-steps", "10000000", record=rec)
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
                n_diag = ROUNDS * sum(1 for k, _ in batch if k.startswith("diagnostics/"))
                n_cmd = n - n_diag
                expected = before["rejected"] + before["dropped"] + n
                step = watcher.last_step
                deadline = time.monotonic() + 30

                def uncounted(st: dict) -> int:
                    """What may go uncounted: sent while its kind's keys were muted, it never reached the twin."""
                    diag = st["mutes"] > before["mutes"] or bool(before["muted"]) or bool(st["muted"])
                    cmd = st["command_mutes"] > before["command_mutes"] or bool(before["commands_muted"]) \
                        or bool(st["commands_muted"])  # fmt: skip
                    return n_diag * diag + n_cmd * cmd

                while True:  # every payload that reached the twin is counted: rejected, or dropped
                    after = _status(session)
                    assert after is not None, "the twin answers status"
                    counted = after["rejected"] + after["dropped"]
                    if counted >= expected:
                        break
                    if uncounted(after) and counted >= expected - uncounted(after) and watcher.last_step >= step + 3:
                        break
                    assert time.monotonic() < deadline, f"counted {after}, expected {expected}"
                    time.sleep(0.02)
                # every payload is counted, but those of a muted kind
                assert expected - uncounted(after) <= counted <= expected, after
                sent_to_twin[0] += counted - before["rejected"] - before["dropped"]  # (all n, unless muted)
                # only what a standby may send beyond its own rate (diagnostics by name) is dropped
                assert after["dropped"] == before["dropped"] or any(k == "diagnostics/intruder" for k, _ in batch)
                assert twin.poll() is None and ctrl.poll() is None, "no process ended"
                watcher.wait_step(step + 3, timeout_s=60)  # and the run goes on (3 steps took over 10 s at a load of 20)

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
    overload = [e["detail"]["dropped"] for e in attacked.events() if e["kind"] == "overload"]
    assert _refusals_accounted(attacked) + sum(overload) == sent_to_twin[0]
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
    twin, ep = start_twin("one-wire", "--controller", "zero", "--max-steps", "10000000")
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
                                 env=ENV, timeout=120)  # fmt: skip
            st_ = json.loads(res.stdout)
            assert st_["active"] == "zero" and st_["phase"] == "running"
            watcher.close()
    finally:
        stop_all(twin, ctrl)


def _refusals_accounted(r) -> int:
    """Refused payloads in a recording: those recorded whole and those only counted per key."""
    counted = [e["detail"].get("unrecorded", {}) for e in r.events() if e["kind"] == "rejections_suppressed"]
    return len(r.rejected()) + sum(n for per_key in counted for n in per_key.values())


def test_a_flood_of_foreign_commands_neither_stalls_the_run_nor_fills_the_recording(tmp_path):
    rec = tmp_path / "flood.mcap"
    twin, ep = start_twin("one-wire", "--controller", "zero", "--max-steps", "10000000", record=rec)
    ctrl = start_controller("zero", ep)
    n = 20_000
    payload = _cmd(controller="intruder", step=0, u=[0.0] * N_EL) + b" " * 1000
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session, n_wires=1)
            watcher.wait_step(50, timeout_s=60)
            # BLOCK: every payload reaches the twin (Zenoh would otherwise drop some at the sender)
            pub = session.declare_publisher("nanowire/twin0/command/intruder",
                                            congestion_control=zenoh.CongestionControl.BLOCK)
            s0 = watcher.last_step
            for _ in range(n):
                pub.put(payload)
            # what reached the twin is all counted, once the counts stand still (past the budget
            # the twin stops hearing the key, and what is sent then reaches nobody)
            deadline, last = time.monotonic() + 60, -1
            while True:
                st = _status(session)
                counted = st["rejected"] + st["dropped"]
                if counted == last and counted > 0:
                    break
                assert time.monotonic() < deadline, st
                last = counted
                time.sleep(0.5)
            during = watcher.last_step - s0
            step = watcher.last_step
            watcher.wait_step(step + 100, timeout_s=30)
            stop_twin(twin, watcher)
    finally:
        stop_all(twin, ctrl)
    print(f"flood: {n} payloads; {during} steps while the twin took them; rejected {st['rejected']}, "
          f"dropped {st['dropped']}")
    # muted past its budget: the status says so, and the event at least how many came
    assert st["command_mutes"] >= 1, st
    muted = [e["detail"] for e in read_recording(rec).events() if e["kind"] == "commands_muted"]
    assert muted and muted[0]["controller"] is None and muted[0]["messages_at_least"] > MUTE_MESSAGES, muted
    # the active controller's diagnostics share the lane of the flood: some of them are dropped too
    assert MUTE_MESSAGES < st["rejected"] + st["dropped"] <= n + watcher.last_step, st
    # the run went on while the flood was taken (a twin that served the flood first would stand still)
    assert during >= 20, f"{during} steps while {n} payloads were taken"
    r = read_recording(rec)
    assert _refusals_accounted(r) == st["rejected"], "every refusal recorded whole or counted"
    assert rec.stat().st_size < 40e6, "1,000-byte payloads are recorded bounded, the dropped not at all"
    overload = [e for e in r.events() if e["kind"] == "overload"]
    total = overload[-1]["detail"]["dropped_total"] if overload else 0
    assert sum(e["detail"]["dropped"] for e in overload) == total >= st["dropped"], (overload, st)
    # rejection events: at most 100 in a second, then one rejections_suppressed a second with the count
    events = r.events()
    times = [t / 1e9 for t, m in r.messages["nanowire/twin0/events"] if m["kind"] == "rejection"]
    announced = len(times)
    suppressed = [e["detail"] for e in events if e["kind"] == "rejections_suppressed"]
    assert announced >= 100 and all(d["per_s"] == 100 for d in suppressed)
    assert announced + sum(d["count"] for d in suppressed) == st["rejected"]
    # windows of at least a second hold at most 100 each: any 201 in a row span a whole window
    assert all(b - a >= 0.99 for a, b in zip(times, times[200:])), "more than 100 rejection events a second"
