"""A call that can be ended whatever it does: run in a forked copy of this process, killed when it
overruns its time limit.

Some native code cannot be interrupted: a solver looping inside one iteration never returns to
Python, so neither its own limits nor SIGINT and SIGTERM reach it, and only the end of a process
ends it. ``ForkedCall(fn)`` forks a child that holds ``fn`` (and everything the parent had built,
without pickling it) and answers ``fn(argument)`` over a pipe, one call at a time. A call that
does not answer within its limit has its child killed (SIGKILL) and raises ``CallTimedOut``; a
child that dies raises ``ChildDied``; an exception inside ``fn`` raises ``CallFailed`` with its
text, and the child serves on. After a kill or a death the ``ForkedCall`` is closed: make a new
one. The child dies with its parent (``childproc.become_child``).

Fork copies the calling thread only: use it from a process whose other threads hold no lock
``fn`` needs (the controller's worker process, not the bus service).
"""

from __future__ import annotations

import os
import signal
import weakref
from multiprocessing import Pipe
from typing import Any, Callable

from controller_service.childproc import become_child

__all__ = ["CallFailed", "CallTimedOut", "ChildDied", "ForkedCall", "can_fork"]


class ChildDied(RuntimeError):
    """The child process ended (killed from outside, or crashed) before it answered."""


class CallTimedOut(TimeoutError):
    """The call did not answer within its limit; its child process was killed."""


class CallFailed(RuntimeError):
    """fn raised in the child; the message is the child's exception text."""


def can_fork() -> bool:
    return hasattr(os, "fork")


class ForkedCall:
    """``fn`` served by a forked child; ``call(argument, limit_s)`` is fn(argument) or an error.

    ``name`` says in the errors' messages what ran ("the fatrop process died")."""

    def __init__(self, fn: Callable[[Any], Any], name: str) -> None:
        self.name = name
        mine, theirs = Pipe()
        parent = os.getpid()
        pid = os.fork()
        if pid == 0:  # the child never returns into the caller's stack
            try:
                mine.close()
                _serve(fn, theirs, parent)
            finally:
                os._exit(0)
        theirs.close()
        self.pid = pid
        self._conn = mine
        self.close = weakref.finalize(self, _end_child, pid, mine)

    @property
    def alive(self) -> bool:
        """Not closed: the child was neither killed nor found dead (it may have died unseen)."""
        return self.close.alive

    def call(self, argument: Any, limit_s: float) -> Any:
        try:
            self._conn.send(argument)
            answered = self._conn.poll(limit_s)
            reply = self._conn.recv() if answered else None
        except (EOFError, OSError):
            self.close()
            raise ChildDied(f"the {self.name} process died") from None
        except BaseException:  # e.g. KeyboardInterrupt: its answer would come to the next call
            self.close()
            raise
        if reply is None:
            self.close()
            raise CallTimedOut(f"{self.name} did not return within {limit_s:g} s: its process was killed")
        ok, value = reply
        if not ok:
            raise CallFailed(value)
        return value


def _serve(fn: Callable[[Any], Any], conn, parent: int) -> None:
    """The child: answers calls until the pipe closes."""
    if not become_child(parent):
        return
    # Every descriptor the parent had but the pipe, closed: a fork's copies of the parent's
    # sockets and channels (Zenoh's, a test runner's) must never be written from here; one killed
    # in mid-write broke the channel of the process that forked it.
    keep = conn.fileno()
    os.closerange(3, keep)
    os.closerange(keep + 1, _max_fd())
    while True:
        try:
            argument = conn.recv()
        except (EOFError, OSError):
            return
        try:
            reply = (True, fn(argument))
        except Exception as exc:
            reply = (False, str(exc))
        conn.send(reply)


def _max_fd() -> int:
    try:
        return os.sysconf("SC_OPEN_MAX")
    except (ValueError, OSError):
        return 4096


def _end_child(pid: int, conn) -> None:
    conn.close()
    try:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
    except (ProcessLookupError, ChildProcessError):
        pass
