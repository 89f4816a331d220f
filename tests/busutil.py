"""Helpers for tests that start real twin and controller processes on loopback."""

from __future__ import annotations

import json
import os
import queue
import socket
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from nanowire_core.bus import free_port, loopback_endpoint
from nanowire_core.messages import MessageRejected, decode_state
from twin.recording import PART_SUFFIX


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "twin.cli", *args]


ENV = dict(os.environ, PYTHONUNBUFFERED="1")


def wait_listening(port: int, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    """Until the twin accepts TCP connections on port, so clients need not retry."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the twin exited with {proc.returncode}: {proc.stderr.read()}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.05)
    raise AssertionError(f"the twin did not listen on port {port} within {timeout_s} s")


PORT_TRIES = 3  # a free port can be taken before the twin binds it (by another test's session)


def start_twin(scenario: str, *args: str, record: Path | None = None) -> tuple[subprocess.Popen, str]:
    for attempt in range(PORT_TRIES):
        port = free_port()
        endpoint = loopback_endpoint(port)
        cmd = cli("serve", scenario, "--listen", endpoint, "--json", *args)
        cmd += ["--record", str(record)] if record else ["--no-record"]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
        try:
            wait_listening(port, proc)
            return proc, endpoint
        except AssertionError as exc:  # only a port another process took is tried again
            if "Address already in use" not in str(exc) or attempt == PORT_TRIES - 1:
                raise
            if record is not None:  # what the attempt began to record is no run's
                for leftover in (record, record.with_name(record.name + PART_SUFFIX)):
                    leftover.unlink(missing_ok=True)
    raise AssertionError("unreachable")


def start_controller(name: str, endpoint: str) -> subprocess.Popen:
    return subprocess.Popen(cli("controller", "--controller", name, "--connect", endpoint),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip


def client_session(endpoint: str) -> zenoh.Session:
    from nanowire_core.bus import open_session

    return open_session(connect=[endpoint])


class StateWatcher:
    """Subscribes to a twin's states; remembers (step, arrival time)."""

    def __init__(self, session: zenoh.Session, twin: str = "twin0", n_wires: int | None = None) -> None:
        self.n_wires = n_wires
        self.seen: list[tuple[int, float]] = []
        self.events: list[dict] = []
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._subs = [
            session.declare_subscriber(f"nanowire/{twin}/state", self._on_state),
            session.declare_subscriber(f"nanowire/{twin}/events", self._on_event),
        ]

    def _on_state(self, sample) -> None:
        try:  # tests that attack the bus put garbage on these keys too
            step = decode_state(sample.payload.to_bytes(), self.n_wires).step
        except MessageRejected:
            return
        self.seen.append((step, time.monotonic()))

    def _on_event(self, sample) -> None:
        try:
            self.events.append(json.loads(sample.payload.to_bytes()))
        except (ValueError, RecursionError):
            pass

    @property
    def last_step(self) -> int:
        return self.seen[-1][0] if self.seen else -1

    def wait_step(self, step: int, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self.last_step < step:
            if time.monotonic() > deadline:
                raise TimeoutError(f"twin did not reach step {step} (last {self.last_step})")
            time.sleep(0.01)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def wait_on_disk(part: Path, step: int, timeout_s: float = 10.0) -> int:
    """Until the recording being written to part holds the State of step (or a later one): what a
    crash would leave. Returns the last step on disk."""
    from twin.recording import read_recording

    deadline = time.monotonic() + timeout_s
    last = -1
    while time.monotonic() < deadline:
        try:
            states = read_recording(part).states()
        except Exception:  # the file may be empty or in the middle of its first chunk
            states = []
        last = states[-1]["step"] if states else -1
        if last >= step:
            return last
        time.sleep(0.1)
    raise AssertionError(f"{part} did not hold step {step} within {timeout_s} s (last on disk: {last})")


def finish(proc: subprocess.Popen, timeout_s: float = 60.0) -> tuple[str, str]:
    try:
        return proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"process did not end in {timeout_s} s; stderr:\n{err}") from None


def stop_twin(twin: subprocess.Popen, watcher: StateWatcher | None = None) -> tuple[str, str]:
    """SIGTERM the twin (it finishes its recording cleanly) and collect its output."""
    twin.terminate()
    out, err = finish(twin)
    if watcher is not None:
        watcher.close()
    return out, err


def summary_of(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


def stop_all(*procs: subprocess.Popen) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
