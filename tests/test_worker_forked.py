"""The forked, killable call: answers, errors, a call deaf to signals ended at its limit, a child
killed from outside, and no child left behind."""

from __future__ import annotations

import gc
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from controller_service.forked import CallFailed, CallTimedOut, ForkedCall


def _gone(pid: int, timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            done, _ = os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:  # reaped already
            return True
        if done:
            return True
        time.sleep(0.02)
    return False


def _work(arg):
    if arg == "fail":
        raise ValueError("no good")
    if arg == "hang":  # as deaf as a solver looping in native code
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        while True:
            pass
    return arg * 2


def test_answers_and_errors_and_serves_on():
    call = ForkedCall(_work, "worker")
    try:
        assert call.call(21, 5.0) == 42
        with pytest.raises(CallFailed, match="no good"):
            call.call("fail", 5.0)
        assert call.alive and call.call([1], 5.0) == [1, 1], "the child serves on after an error"
        assert call.pid != os.getpid()
    finally:
        call.close()


def test_a_call_deaf_to_signals_is_ended_at_its_limit():
    call = ForkedCall(_work, "the solver")
    t = time.monotonic()
    with pytest.raises(CallTimedOut, match="the solver did not return within 0.3 s"):
        call.call("hang", 0.3)
    # it waited its limit, and returned (a call that waited for the child would never return)
    assert 0.3 <= time.monotonic() - t < 30
    assert not call.alive and _gone(call.pid)


KILLED_FROM_OUTSIDE = """
import os, signal, sys, time
from controller_service.forked import ChildDied, ForkedCall

call = ForkedCall(lambda arg: arg * 2, "fatrop")
assert call.call(1, 5.0) == 2
os.kill(call.pid, signal.SIGKILL)
time.sleep(0.2)
try:
    call.call(1, 5.0)
except ChildDied as exc:
    assert "the fatrop process died" in str(exc), exc
    assert not call.alive
    print("reported dead")
    sys.exit(0)
sys.exit("the dead child was not reported")
"""


def test_a_child_killed_from_outside_is_reported_dead():
    # In an interpreter of its own: a child forked from a test worker, killed from outside, took
    # the worker down with it in some runs of the parallel suite.
    res = subprocess.run([sys.executable, "-c", KILLED_FROM_OUTSIDE], capture_output=True, text=True, timeout=60,
                         cwd=Path(__file__).resolve().parent.parent)  # fmt: skip
    assert res.returncode == 0 and "reported dead" in res.stdout, res.stdout + res.stderr


def test_a_dropped_call_ends_its_child():
    call = ForkedCall(_work, "worker")
    pid = call.pid
    del call
    gc.collect()
    assert _gone(pid)
