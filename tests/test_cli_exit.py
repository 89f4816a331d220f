"""The command's exit skips the interpreter's finalisation (twin.cli.entry) yet keeps what it
would have done: the exit code, the output flushed, exit handlers run, other threads joined."""

import os
import subprocess
import sys
import textwrap

ENV = dict(os.environ, PYTHONUNBUFFERED="0")  # buffered output, so that a missing flush shows


def _run(*args: str, code: str | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-c", code] if code else [sys.executable, "-m", "twin.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=120)


def test_exit_codes_and_output_survive_the_fast_exit():
    ok = _run("scenarios")
    assert ok.returncode == 0 and "paper-mpc-4" in ok.stdout
    assert _run("--help").returncode == 0
    bad = _run("no-such-command")
    assert bad.returncode == 2 and "invalid choice" in bad.stderr
    missing = _run("info", "no-such-recording.mcap")
    assert missing.returncode == 2 and "no such recording" in missing.stderr


def test_exit_handlers_threads_and_an_unexpected_error_as_the_interpreter_would():
    code = textwrap.dedent("""
        import atexit, sys, threading, time
        import twin.cli
        atexit.register(lambda: print("handler ran"))
        def late():
            time.sleep(0.3)
            print("thread finished")
        threading.Thread(target=late).start()
        def boom(argv=None):
            print("partial output", end="")
            raise RuntimeError("unexpected")
        twin.cli.main = boom
        twin.cli.entry()
    """)
    r = _run(code=code)
    assert r.returncode == 1
    assert "partial output" in r.stdout and "thread finished" in r.stdout and "handler ran" in r.stdout
    assert "RuntimeError: unexpected" in r.stderr
