"""`twin run` stopped by a signal leaves nothing behind: no child process, no credentials."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import time

import psutil
import pytest

from busutil import ENV, cli
from test_bus import write_scenario


def _alive(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def _workers(proc: psutil.Process) -> list[psutil.Process]:
    """The controller's supervised workers among a process's descendants."""
    found = []
    for p in proc.children(recursive=True):
        with contextlib.suppress(psutil.NoSuchProcess):
            if "spawn_main" in " ".join(p.cmdline()):
                found.append(p)
    return found


def _wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, what
        time.sleep(0.1)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_a_signal_stops_the_children_and_removes_the_credentials_within_2_s(tmp_path, sig):
    endless = write_scenario(tmp_path, "one-wire", name="endless", run={"tolerance_um": 1e-9, "noise": True})
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    run = subprocess.Popen(cli("run", str(endless), "--controller", "independent", "--max-steps", "1000000",
                               "--no-record", "--json"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           env=dict(ENV, TMPDIR=str(tmp)))  # fmt: skip
    descendants: list[int] = []
    try:
        me = psutil.Process(run.pid)
        _wait_for(lambda: run.poll() is not None or (_workers(me) and list(tmp.glob("nanowire-run-*"))), 120,
                  "the run did not start")
        assert run.poll() is None, run.communicate()
        time.sleep(1.0)  # the run under way
        descendants += [p.pid for p in me.children(recursive=True)]
        assert len(descendants) >= 3, "twin, controller and its worker"
        run.send_signal(sig)
        deadline = time.monotonic() + 2.0
        while (left := [pid for pid in [run.pid, *descendants] if _alive(pid)]) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not left, f"processes left 2 s after {sig.name}"
        assert list(tmp.iterdir()) == [], "the credentials are removed"
    finally:
        for pid in [run.pid, *descendants]:
            with contextlib.suppress(psutil.NoSuchProcess):
                psutil.Process(pid).kill()
        run.communicate()
