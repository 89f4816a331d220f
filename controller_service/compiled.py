"""An NLP solver with its functions compiled to C: built once per problem structure, cached on disk.

CasADi evaluates an NLP's functions (cost, constraints, their Jacobian and the Lagrangian's Hessian)
in its virtual machine unless they are compiled. ``compiled_nlpsols`` writes them out as C
(``Function.generate_dependencies``), compiles that with the system's C compiler into a shared
library and loads the solver from it, so every evaluation is native code. The library is kept
under the cache directory by the hash of its C source, the flags and the CasADi version: a
second run of the same structure (wire count, array, horizon, settings) loads it in
milliseconds. Everything that varies between scenarios of one structure (poses, targets, wire
parameters, gains) must therefore be a parameter of the NLP, not a constant in its expressions.

Without a C compiler, or when the build fails, ``compiled_nlpsols`` gives a CompileError with the
reason in that solver's place: the caller keeps its interpreted solver, which gives the same
answers more slowly.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca

from controller_service.compile_report import (
    COMPILE_TIMEOUT_S,
    Elapsed,
    done_line,
    on_terminal,
    started_line,
)
from plant_fmu.build import cache_dir as fmu_cache_dir
from plant_fmu.build import in_directory

__all__ = ["CompileError", "cache_dir", "compiled_functions", "compiled_nlpsols"]

FLAGS = ("-O2", "-fPIC", "-shared")
# A source this large (a function expanded to scalar expressions) is compiled at -O1: GCC's -O2 took
# 251 s on the 3.9 MB of an expanded six-wire linearisation, -O1 24 s for code 1.26 times slower
# (-O0: 8 s, 9 times slower); the usual sources are a few hundred KB.
LARGE_SOURCE_BYTES = 1_000_000


class CompileError(RuntimeError):
    """The NLP's functions could not be compiled; the message says why."""


def cache_dir() -> Path:
    return fmu_cache_dir().parent / "nlp"


def _compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def compiled_nlpsols(items: list[tuple[str, str, ca.Function, dict]]) -> list[ca.Function | CompileError]:
    """Several solvers rebuilt from compiled functions, their libraries compiled side by side
    (one compiler process each, so two problems cost the wall time of one on two cores).

    Each item is (name, plugin, solver, opts); each result the compiled solver or the
    CompileError that says why it could not be had.
    """
    def generate(item, sub: Path) -> None:
        with in_directory(sub):
            item[2].generate_dependencies("nlp.c")

    def load(item, path: Path) -> ca.Function:
        name, plugin, _solver, opts = item
        return ca.nlpsol(name, plugin, str(path), opts)

    return _compiled([item[0] for item in items], items, generate, load)


def compiled_functions(items: list[tuple[str, ca.Function]]) -> list[ca.Function | CompileError]:
    """Plain functions compiled to C and loaded back (``ca.external``), cached as the solvers are.

    Each item is (name, function); each result the compiled function or its CompileError."""
    def generate(item, sub: Path) -> None:
        with in_directory(sub):
            item[1].generate("nlp.c", {"with_header": False})

    def load(item, path: Path) -> ca.Function:
        return ca.external(item[1].name(), str(path))

    return _compiled([item[0] for item in items], items, generate, load)


def _compiled(names: list[str], items: list, generate, load) -> list:
    """Each item's C written by ``generate(item, directory)`` as nlp.c there, compiled into the
    cache (by the hash of its source) unless it is there already, and loaded by ``load(item, path)``."""
    cc = _compiler()
    if cc is None:
        return [CompileError("no C compiler found (set CC or install gcc)") for _ in items]
    results: list = [None] * len(items)
    try:
        with tempfile.TemporaryDirectory(prefix="nanowire-nlp-") as tmp:
            directory = cache_dir()
            directory.mkdir(parents=True, exist_ok=True)
            jobs = []  # (index, C source, library, flags)
            for k, item in enumerate(items):
                try:
                    sub = Path(tmp, str(k))
                    sub.mkdir()
                    generate(item, sub)
                    source = (sub / "nlp.c").read_bytes()
                    flags = _flags(source)
                    key = hashlib.sha256(source + " ".join((cc, *flags, ca.__version__)).encode()).hexdigest()
                    jobs.append((k, sub / "nlp.c", directory / f"{names[k]}-{key[:16]}.so", flags))
                except (OSError, RuntimeError) as exc:
                    results[k] = CompileError(f"the NLP could not be generated: {exc}")
            if any(not job[2].exists() for job in jobs):
                todo = [names[job[0]] for job in jobs if not job[2].exists()]
                # a first use can take a minute on a busy machine: say what is being done, and why,
                # and count the seconds on a terminal
                print(started_line(todo, cc, directory), file=sys.stderr, flush=True)
                t0 = time.monotonic()
                with Elapsed(f"compiling {', '.join(todo)}", enabled=on_terminal()), \
                        open(directory / ".lock", "w") as lock:  # fmt: skip
                    fcntl.flock(lock, fcntl.LOCK_EX)  # one build per key, whatever the processes
                    for k, error in _build_all(cc, [job for job in jobs if not job[2].exists()]):
                        results[k] = error
                print(done_line(time.monotonic() - t0), file=sys.stderr, flush=True)
            for k, _, path, _ in jobs:
                if results[k] is None:
                    try:
                        results[k] = load(items[k], path)
                    except RuntimeError as exc:
                        results[k] = CompileError(f"the compiled NLP could not be loaded: {exc}")
    except OSError as exc:  # cache not writable
        return [r if r is not None else CompileError(f"the NLP could not be compiled: {exc}") for r in results]
    return results


def _flags(source: bytes) -> tuple[str, ...]:
    """The compiler's flags for this C source: -O1 for a large one (see LARGE_SOURCE_BYTES)."""
    return ("-O1", *FLAGS[1:]) if len(source) > LARGE_SOURCE_BYTES else FLAGS


def _build_all(cc: str, jobs: list[tuple[int, Path, Path, tuple[str, ...]]]) -> list[tuple[int, CompileError]]:
    """Compile every (index, source, library, flags) at once; the failures, by index."""
    running, failed = [], []
    for k, source, path, flags in jobs:
        partial = path.with_suffix(f".{os.getpid()}.tmp")
        try:
            proc = subprocess.Popen([cc, *flags, str(source), "-o", str(partial), "-lm"],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # fmt: skip
        except OSError as exc:
            failed.append((k, CompileError(f"{cc} could not compile the NLP: {exc}")))
            continue
        running.append((k, proc, partial, path))
    for k, proc, partial, path in running:
        try:
            try:
                _, err = proc.communicate(timeout=COMPILE_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
                failed.append((k, CompileError(f"{cc} did not compile the NLP within {COMPILE_TIMEOUT_S:g} s")))
                continue
            if proc.returncode != 0:
                failed.append((k, CompileError(f"{cc} failed on the NLP ({proc.returncode}): {err.strip()[-500:]}")))
                continue
            os.replace(partial, path)  # atomic: a reader sees the whole library or none
        finally:
            partial.unlink(missing_ok=True)
    return failed
