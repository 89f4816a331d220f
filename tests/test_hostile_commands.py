"""A live twin receives malformed and hostile commands: none is applied, all are recorded as
rejected with a reason, and the twin keeps stepping (property-based, real processes)."""

from __future__ import annotations

import json
import math
import time

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from busutil import StateWatcher, client_session, finish, start_controller, start_twin, stop_all
from twin.recording import read_recording

N_EL = 6
U_BOUND = 200.0
BAD_STEP = 10**9  # never the current step

finite = st.floats(-U_BOUND, U_BOUND, allow_nan=False)
good_u = st.lists(finite, min_size=N_EL, max_size=N_EL)


def _cmd(controller="zero", step=BAD_STEP, u=None, **extra):
    d = {"controller": controller, "step": step, "u_V": u if u is not None else [0.0] * N_EL, "ac_scale": 1.0}
    d.update(extra)
    return json.dumps(d, allow_nan=True).encode()


hostile = st.one_of(
    st.binary(max_size=64).filter(lambda b: not b.strip().startswith(b"{")),  # not JSON objects
    st.text(max_size=40).map(str.encode),
    st.just(b'{"controller": "zero", "step": 1, "u_V": [0, 0'),  # truncated JSON
    st.builds(lambda u: _cmd(u=u), st.lists(finite, max_size=N_EL - 1)),  # too few voltages
    st.builds(lambda u: _cmd(u=u), st.lists(finite, min_size=N_EL + 1, max_size=12)),  # too many
    st.builds(lambda u, i, v: _cmd(u=u[:i] + [v] + u[i + 1:]), good_u, st.integers(0, N_EL - 1),
              st.sampled_from([math.nan, math.inf, -math.inf])),  # non-finite  # fmt: skip
    st.builds(lambda u, i, v: _cmd(u=u[:i] + [v] + u[i + 1:]), good_u, st.integers(0, N_EL - 1),
              st.floats(U_BOUND * 1.0001, 1e9) | st.floats(-1e9, -U_BOUND * 1.0001)),  # beyond bound  # fmt: skip
    st.builds(lambda u, name: _cmd(controller=name, step=0, u=u), good_u,
              st.text(min_size=1, max_size=12).filter(lambda n: n != "zero")),  # not the active controller
    st.builds(lambda u, k: _cmd(step=k, u=u), good_u, st.integers(BAD_STEP, 2 * BAD_STEP)),  # wrong step
    st.builds(lambda u, s: _cmd(step=s, u=u), good_u, st.sampled_from([-1, 1.5, "3", None, True])),  # bad step type
    st.builds(lambda u: _cmd(u=u, extra_key=1), good_u),  # wrong schema
    st.builds(lambda u, a: _cmd(u=u, ac_scale=a), good_u, st.sampled_from([math.nan, -1.0, 1e6, "x"])),
    st.just(b"[]"), st.just(b"null"), st.just(b'{"u_V": "zeros"}'),
)  # fmt: skip


def test_hostile_commands_are_rejected_recorded_and_the_twin_keeps_stepping(tmp_path):
    rec = tmp_path / "hostile.mcap"
    twin, ep = start_twin("one-wire", "--controller", "zero", "--max-steps", "100000000", record=rec)
    ctrl = start_controller("zero", ep)
    sent: list[bytes] = []
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session)
            watcher.wait_step(10)
            pub = session.declare_publisher("nanowire/twin0/command")

            @settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck), database=None)
            @given(hostile)
            def send(payload: bytes) -> None:
                pub.put(payload)
                sent.append(payload)

            send()
            step_after_sending = watcher.last_step
            watcher.wait_step(step_after_sending + 200)  # still stepping
            time.sleep(0.5)
            twin.terminate()  # SIGTERM finishes the recording cleanly
            out, err = finish(twin)
            watcher.close()
    finally:
        stop_all(twin, ctrl)
    assert twin.returncode == 0, err
    r = read_recording(rec)
    assert r.complete
    rejected = r.rejected()
    assert len(rejected) == len(sent), f"{len(sent)} hostile commands sent, {len(rejected)} recorded as rejected"
    assert all(isinstance(x["reason"], str) and x["reason"] for x in rejected)
    assert {c["controller"] for c in r.commands()} == {"zero"}, "only the active controller's commands applied"
    assert all(c["u_V"] == [0.0] * N_EL for c in r.commands())
    steps = [s["step"] for s in r.states()]
    assert steps == list(range(len(steps))) and steps[-1] > step_after_sending
    assert sum(1 for e in r.events() if e["kind"] == "rejection") == len(sent)
