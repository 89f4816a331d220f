"""A flood on the active controller's command key costs the twin no Python thread beside its run
thread: the commands wait in Zenoh's channel and the run thread refuses them itself, so they do
not contend with the run for the interpreter (with a callback per message, a second Python thread
took the interpreter 20,000 times a second and the run fell to half its quiet rate). Measured as
CPU time of the twin's threads, which a loaded machine does not inflate."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
from busutil import (
    StateWatcher,
    client_session,
    start_controller,
    start_twin,
    stop_all,
    stop_twin,
)

from nanowire_core.messages import encode_command
from twin.recording import read_recording

TICK = os.sysconf("SC_CLK_TCK")


def _python_threads_cpu_s(pid: int) -> tuple[float, float]:
    """CPU seconds so far of the process's main thread and of its other Python threads (Zenoh's
    own threads carry names of their own: rx-0, tx-0, ...; Python's keep the process's)."""
    main = others = 0.0
    comm = Path(f"/proc/{pid}/comm").read_text().strip()
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
        except OSError:  # the thread ended meanwhile
            continue
        name = stat[stat.index("(") + 1 : stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2 :].split()
        cpu = (int(fields[11]) + int(fields[12])) / TICK
        if int(tid) == pid:
            main += cpu
        elif name == comm:
            others += cpu
    return main, others


def test_a_wrong_step_flood_on_the_active_key_is_taken_by_the_run_thread_alone(
    tmp_path,
):
    rec = tmp_path / "run.mcap"
    twin, endpoint = start_twin(
        "one-wire", "--max-steps", "10000000", "--controller", "zero", record=rec
    )
    ctrl = start_controller("zero", endpoint)
    n = 20_000
    try:
        with client_session(endpoint) as s:
            w = StateWatcher(s, n_wires=1)
            w.wait_step(20, timeout_s=120)
            pub = s.declare_publisher("nanowire/twin0/command/zero")
            payloads = [
                encode_command("zero", 10**9 + i, np.zeros(6)) for i in range(n)
            ]
            main0, others0 = _python_threads_cpu_s(twin.pid)
            step0 = w.last_step
            for p in payloads:
                pub.put(p)
            time.sleep(0.5)  # what Zenoh still holds reaches the twin
            main1, others1 = _python_threads_cpu_s(twin.pid)
            w.wait_step(
                w.last_step + 50, timeout_s=30
            )  # the run goes on after the flood
            stepped = w.last_step - step0
            _, err = stop_twin(twin, w)
    finally:
        stop_all(twin, ctrl)
    assert twin.returncode == 0, err
    busy_main, busy_others = main1 - main0, others1 - others0
    # a callback per message cost its thread 0.1-0.3 s for these 20,000; the clock thread wakes 10 times a second
    assert busy_others < 0.05, (
        f"Python threads beside the run thread used {busy_others:.2f} s (run thread {busy_main:.2f} s)"
    )
    assert stepped > 50
    r = read_recording(rec)
    assert not [e for e in r.events() if e["kind"] in ("timeout", "safe")], (
        "the current command was never lost"
    )
    rejected = r.messages["nanowire/twin0/command/rejected"]
    assert rejected and all(
        m["key"] == "nanowire/twin0/command/zero" for _, m in rejected
    )
    # recorded whole at most 100 a second for the key (a one-second window spans two of the clock's)
    per_second: dict[int, int] = {}
    for t, _ in rejected:
        per_second[t // 10**9] = per_second.get(t // 10**9, 0) + 1
    assert max(per_second.values()) <= 200, per_second
    assert len(rejected) < n / 10
    assert all(c["controller"] == "zero" for c in r.commands())
