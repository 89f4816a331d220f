"""Silence what native libraries write to the process's stdout (solver banners).

qpOASES prints its licence banner to file descriptor 1 whenever a solver is built, whatever its
print level; on stdout it breaks ``--json`` output and fills a controller's log. Python-level
redirection cannot catch a C library's printf, so the descriptor itself is pointed at /dev/null
for the duration.
"""

from __future__ import annotations

import os
import sys
import threading
from contextlib import contextmanager

_LOCK = threading.Lock()  # fd 1 is the process's: one redirection at a time


@contextmanager
def native_stdout_silenced():
    """Within the block, whatever native code writes to fd 1 is discarded (Python's own too)."""
    with _LOCK:
        try:
            if sys.stdout is not None:
                sys.stdout.flush()
            saved = os.dup(1)
        except (OSError, ValueError):  # no usable stdout: nothing to protect
            saved = None
        if saved is None:
            yield
            return
        try:
            with open(os.devnull, "w") as null:
                os.dup2(null.fileno(), 1)
            yield
        finally:
            try:
                if sys.stdout is not None:
                    sys.stdout.flush()
            except (OSError, ValueError):  # writes made in the block go nowhere anyway
                pass
            os.dup2(saved, 1)
            os.close(saved)
