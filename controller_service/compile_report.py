"""What a controller says while it compiles on first use, in one place: the line that names what is
compiled and why, the line that says how long it took, and a line that counts the seconds between.

A controller's first compile of a structure can take a minute on a busy machine. Wherever the
controller runs, its user sees these lines: on the terminal of `twin controller` (the counting
line too, when that is a terminal), and through `twin run`, which reads them from its controller
processes' stderr by their first words (``STARTED``, ``DONE``) and shows them with a counting line
of its own. Nothing here loads CasADi, so `twin run` can import it.
"""

from __future__ import annotations

import sys
import threading
from typing import TextIO

from tqdm import tqdm

STARTED = "compiling "  # the first word of the line that says what is compiled, and why
DONE = "compiled in "  # the first words of the line that ends it
TICK_S = 0.5  # how often the counting line is redrawn
COMPILE_TIMEOUT_S = 600.0  # the longest one compiler process may take


def started_line(names: list[str], compiler: str, directory) -> str:
    return (f"{STARTED}{', '.join(names)} to C with {compiler} (first use of this structure; cached in {directory}, "
            "later runs load it at once) ...")  # fmt: skip


def done_line(seconds: float) -> str:
    return f"{DONE}{seconds:.1f} s"


class Elapsed:
    """A line on a terminal that counts the seconds while something slow runs (``desc: 12 s``),
    gone when it ends; nothing when not enabled. A context manager; ``close`` is idempotent."""

    def __init__(self, desc: str, enabled: bool = True, file: TextIO | None = None, tick_s: float = TICK_S) -> None:
        if not hasattr(tqdm, "_lock"):
            # tqdm's own first lock is a multiprocessing semaphore, which a controller's worker
            # process, stopped from outside, leaves behind (with a warning at exit); the bars of one
            # process are drawn by its threads alone
            tqdm.set_lock(threading.RLock())
        self._bar = tqdm(total=None, desc=desc, bar_format="{desc}: {elapsed}", disable=not enabled,
                         file=file if file is not None else sys.stderr, leave=False)  # fmt: skip
        self._done = threading.Event()
        self._thread = None
        if enabled:
            self._thread = threading.Thread(target=self._tick, args=(tick_s,), name="elapsed", daemon=True)
            self._thread.start()

    def _tick(self, tick_s: float) -> None:
        while not self._done.wait(tick_s):
            self._bar.refresh()

    def close(self) -> None:
        if self._done.is_set():
            return
        self._done.set()
        if self._thread is not None:
            self._thread.join()
        self._bar.close()

    def __enter__(self) -> Elapsed:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def on_terminal() -> bool:
    """Whether this process's stderr is a terminal (a counting line there, not in a log)."""
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # replaced or closed
        return False
