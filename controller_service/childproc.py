"""What every helper process of a controller does first: leave Ctrl-C to its parent, and die
with it (Linux), even while stuck in native code."""

from __future__ import annotations

import ctypes
import os
import signal


def become_child(parent_pid: int) -> bool:
    """Ignore SIGINT (it reaches the whole process group; the parent decides), take the default
    SIGTERM, ask the kernel for SIGKILL when the parent dies. False if the parent is gone already."""
    for sig, how in ((signal.SIGINT, signal.SIG_IGN), (signal.SIGTERM, signal.SIG_DFL)):
        try:
            signal.signal(sig, how)
        except ValueError:  # not the main thread
            pass
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    return os.getppid() == parent_pid
