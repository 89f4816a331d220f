"""``twin run`` over the bus: the twin and one process per controller, on loopback."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from contextlib import contextmanager
from pathlib import Path

from tqdm import tqdm

from controller_service.compile_report import COMPILE_TIMEOUT_S, DONE, STARTED, Elapsed
from twin import secure
from nanowire_core.bus import Keys, free_port, loopback_endpoint, open_session
from nanowire_core.messages import MessageRejected, decode_state
from twin.config import TwinConfig
from twin.progress import RunProgress
from twin.summary import RunSummary


STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)
STOP_WAIT_S = 1.5  # after SIGTERM or SIGHUP, the children's time to end before they are killed
# The twin's wait for its first controller: long enough for a first compile on a busy machine
# (a controller that fails ends the run at once, _await_twin).
START_TIMEOUT_S = COMPILE_TIMEOUT_S + 60.0
LOG_KEEP_CHARS = 4000  # of each controller's stderr, for the report of a run it could not serve


class _Stopped(Exception):
    """`twin run` got SIGTERM or SIGHUP (the signal's number): its children are stopped, its
    credentials removed."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "twin.cli", *args]


@contextmanager
def _stop_signals():
    """SIGTERM and SIGHUP raise _Stopped (once: the cleanup that follows runs to its end)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    raised = []

    def handler(signum, frame):
        if not raised:
            raised.append(signum)
            raise _Stopped(signum)

    before = {sig: signal.signal(sig, handler) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, old in before.items():
            signal.signal(sig, old)


def run_over_bus(
    scenario,
    scenario_arg: str,
    controllers: list[str],
    *,
    record: str | None,
    no_record: bool,
    failover: bool,
    max_steps: int | None = None,
    progress: bool = True,
    twin_id: str = "twin0",
    foxglove: int | None = None,
    foxglove_host: str = "127.0.0.1",
    mode: str | None = None,
    wait_viewer_s: float | None = None,
) -> tuple[RunSummary | None, int, str]:
    """Start twin and controllers as separate processes; returns (summary, exit code, stderr of the twin)."""
    from plant_fmu.build import cached_fmu

    cached_fmu(scenario.structure)  # build once here, not in the twin while controllers wait
    endpoint = loopback_endpoint(free_port())
    with _stop_signals():
        creds = None
        try:
            # Fresh credentials for this run alone: no other process on the machine can drive it.
            creds = Path(tempfile.mkdtemp(prefix="nanowire-run-"))
            secure.init(creds, controllers=list(dict.fromkeys(controllers)), twin_id=twin_id, listen=endpoint)
            config = TwinConfig(scenario=scenario_arg, controllers=tuple(controllers), failover=failover,
                                max_steps=max_steps, mode=mode, record=record, force=True, no_record=no_record,
                                foxglove=foxglove, foxglove_host=foxglove_host, secure=str(creds), twin_id=twin_id,
                                wait_viewer_s=wait_viewer_s, start_timeout_s=START_TIMEOUT_S,
                                json=True)  # twin run has checked the record path itself  # fmt: skip
            return _run(scenario, config, creds, progress=progress)
        except _Stopped as stop:  # before the twin could say how its run ended
            return None, 128 + stop.signum, ""
        finally:
            if creds is not None:
                shutil.rmtree(creds, ignore_errors=True)


def _run(scenario, config: TwinConfig, creds: Path, *, progress: bool) -> tuple[RunSummary | None, int, str]:
    serve = ["serve", "--config", str(config.write(creds / "twin-config.json"))]
    controllers, twin_id, max_steps = config.controllers, config.twin_id, config.max_steps
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    children: list[subprocess.Popen] = []  # each one stopped on the way out, however the way goes
    logs: list[ControllerLog] = []
    try:
        twin = _start(children, _cli(*serve), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        procs = []
        for name in controllers:
            procs.append(_start(children, _cli("controller", "--controller", name, "--secure", str(creds), "--twin-id",
                                               twin_id, "--once"),
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env))  # fmt: skip
            logs.append(ControllerLog(name, procs[-1].stderr, count=progress))
        return _watch(scenario, twin, procs, logs, creds, twin_id, max_steps, progress)
    finally:
        _stop(children)
        for log in logs:
            log.close()


class ControllerLog:
    """A controller process's stderr, read as it comes: its end kept (LOG_KEEP_CHARS), for the
    report of a run it could not serve, and what it says of a first compile shown on the terminal at
    once, with a line counting the seconds (count) until the compile ends, the controller's output
    ends or the run's steps begin (their bar is the progress then)."""

    def __init__(self, name: str, stream, *, count: bool, terminal=None) -> None:
        self.name = name
        self._stream = stream
        self._count = count
        self._terminal = terminal
        self._kept: deque[str] = deque()
        self._size = 0
        self._lock = threading.Lock()
        self._elapsed: Elapsed | None = None
        self._stepping = False
        self._thread = threading.Thread(target=self._read, name=f"controller {name} log", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            for line in self._stream:
                self._keep(line)
                self._note(line.rstrip("\n"))
        except (OSError, ValueError):  # the pipe closed under the reader
            pass
        finally:
            self._quiet()

    def _keep(self, line: str) -> None:
        with self._lock:
            self._kept.append(line)
            self._size += len(line)
            while self._size > LOG_KEEP_CHARS and len(self._kept) > 1:
                self._size -= len(self._kept.popleft())

    def _note(self, line: str) -> None:
        if line.startswith(STARTED):
            self._say(line)
            with self._lock:
                if self._count and not self._stepping and self._elapsed is None:
                    self._elapsed = Elapsed(f"controller {self.name}: compiling", file=self._terminal)
        elif line.startswith(DONE):
            self._quiet()
            self._say(line)

    def _say(self, line: str) -> None:
        tqdm.write(f"controller {self.name}: {line}", file=self._terminal or sys.stderr)  # beside any bar

    def _quiet(self) -> None:
        with self._lock:
            elapsed, self._elapsed = self._elapsed, None
        if elapsed is not None:
            elapsed.close()

    def stepping(self) -> None:
        """The run's steps have begun: no counting line from here on."""
        with self._lock:
            self._stepping = True
        self._quiet()

    def text(self, wait_s: float = 2.0) -> str:
        """What is kept of the controller's output (all of its end, once the process has ended)."""
        self._thread.join(wait_s)
        with self._lock:
            return "".join(self._kept)

    def close(self) -> None:
        """No counting line from here on. The reader is not waited for: a controller's worker,
        stopped after it, may hold the pipe open a moment longer."""
        self.stepping()


def _start(children: list[subprocess.Popen], cmd: list[str], **kwargs) -> subprocess.Popen:
    children.append(subprocess.Popen(cmd, **kwargs))
    return children[-1]


def _watch(scenario, twin, procs, logs, creds: Path, twin_id: str, max_steps, progress: bool,
           ) -> tuple[RunSummary | None, int, str]:  # fmt: skip
    """Show the run's progress until the twin ends; its summary, exit code and stderr."""
    limit = max_steps if max_steps is not None else scenario.run.max_steps
    bar = RunProgress(scenario, limit, progress)
    keys = Keys(twin_id)
    last = [0]
    stepping = threading.Event()

    def on_state(sample) -> None:
        try:
            st = decode_state(sample.payload.to_bytes(), scenario.n_wires)
        except MessageRejected:
            return
        if not stepping.is_set():
            stepping.set()
            for log in logs:
                log.stepping()
        if st.step > last[0]:
            last[0] = st.step
            bar.update(st.step, st.x_m, st.y_m)

    try:
        with open_session(config_file=secure.config_file(creds, "observer")) as session:
            sub = session.declare_subscriber(keys.state, on_state) if progress else None
            out, err, failed = _await_twin(twin, procs, logs)
            if sub is not None:
                sub.undeclare()
    except KeyboardInterrupt:
        twin.send_signal(signal.SIGINT)
        out, err = twin.communicate()
        failed = False
    except _Stopped:  # the twin ends its run and recording on SIGTERM, within STOP_WAIT_S
        out, err = _stop([twin, *procs])
        failed = False
    finally:
        bar.close(last[0])
        for p in procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.terminate()
                try:
                    p.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    p.kill()
    summary = None
    for line in [] if failed else reversed(out.strip().splitlines()):
        try:
            d = json.loads(line)
        except ValueError:
            continue
        summary = RunSummary(**d)
        break
    return summary, 1 if failed else twin.returncode, err


def _stop(children: list[subprocess.Popen]) -> tuple[str, str]:
    """SIGTERM to every child still running, all at once; what has not ended within STOP_WAIT_S
    is killed. The output of the first child (the twin), if it had pipes."""
    running = [p for p in children if p.poll() is None]
    for p in running:
        p.terminate()
    deadline = time.monotonic() + STOP_WAIT_S
    out = err = ""
    for i, p in enumerate(children):
        try:
            if i == 0 and p.stdout is not None:
                out, err = p.communicate(timeout=max(0.0, deadline - time.monotonic()))
            else:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except (subprocess.TimeoutExpired, ValueError):  # ValueError: its pipes were read already
            p.kill()
            p.wait()
    return out, err


def _await_twin(twin: subprocess.Popen, procs: list[subprocess.Popen], logs) -> tuple[str, str, bool]:
    """The twin's output once it ends; if every controller has ended with an error first, the run
    cannot go on: the twin is stopped and the controllers' errors are reported."""
    while True:
        try:
            return (*twin.communicate(timeout=0.5), False)
        except subprocess.TimeoutExpired:
            if procs and all(p.poll() not in (None, 0) for p in procs):
                twin.terminate()
                out, err = twin.communicate()
                for log in logs:
                    err += log.text()
                return out, err + "every controller ended with an error; the twin was stopped\n", True


def wait_until(predicate, timeout_s: float, interval_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return False


def scenario_argument(name_or_path: str | None) -> str:
    """What to pass to child processes: a bundled name as is, a file as an absolute path."""
    from nanowire_core.scenario import DEFAULT_SCENARIO

    arg = name_or_path or DEFAULT_SCENARIO
    p = Path(arg)
    return str(p.resolve()) if p.exists() else arg
