"""An NLP solver with its functions compiled to C: built once per problem structure, cached on disk.

CasADi evaluates an NLP's functions (cost, constraints, their Jacobian and the Lagrangian's Hessian)
in its virtual machine unless they are compiled. ``compiled_nlpsol`` writes them out as C
(``Function.generate_dependencies``), compiles that with the system's C compiler into a shared
library and loads the solver from it, so every evaluation is native code. The library is kept
under the cache directory by the hash of its C source, the flags and the CasADi version: a
second run of the same structure (wire count, array, horizon, settings) loads it in
milliseconds. Everything that varies between scenarios of one structure (poses, targets, wire
parameters, gains) must therefore be a parameter of the NLP, not a constant in its expressions.

Without a C compiler, or when the build fails, ``compiled_nlpsol`` raises CompileError with the
reason: the caller keeps its interpreted solver, which gives the same answers more slowly.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

from plant_fmu.build import cache_dir as fmu_cache_dir
from plant_fmu.build import in_directory

__all__ = ["CompileError", "cache_dir", "compiled_nlpsol"]

FLAGS = ("-O2", "-fPIC", "-shared")
COMPILE_TIMEOUT_S = 600.0


class CompileError(RuntimeError):
    """The NLP's functions could not be compiled; the message says why."""


def cache_dir() -> Path:
    return fmu_cache_dir().parent / "nlp"


def _compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def compiled_nlpsol(name: str, plugin: str, solver: ca.Function, opts: dict) -> ca.Function:
    """``solver`` (an nlpsol built with ``plugin`` and ``opts``) rebuilt from compiled functions.

    Raises CompileError when there is no compiler or the build fails.
    """
    cc = _compiler()
    if cc is None:
        raise CompileError("no C compiler found (set CC or install gcc)")
    try:
        with tempfile.TemporaryDirectory(prefix="nanowire-nlp-") as tmp:
            with in_directory(tmp):
                solver.generate_dependencies("nlp.c")
            source = Path(tmp, "nlp.c").read_bytes()
            key = hashlib.sha256(source + " ".join((cc, *FLAGS, ca.__version__)).encode()).hexdigest()
            directory = cache_dir()
            directory.mkdir(parents=True, exist_ok=True)
            path = directory / f"{name}-{key[:16]}.so"
            if not path.exists():
                with open(directory / ".lock", "w") as lock:
                    fcntl.flock(lock, fcntl.LOCK_EX)  # one build per key, whatever the processes
                    if not path.exists():
                        _build(cc, Path(tmp, "nlp.c"), path)
        return ca.nlpsol(name, plugin, str(path), opts)
    except (OSError, RuntimeError) as exc:  # cache not writable, generation or loading failed
        if isinstance(exc, CompileError):
            raise
        raise CompileError(f"the NLP could not be compiled or loaded: {exc}") from None


def _build(cc: str, source: Path, path: Path) -> None:
    partial = path.with_suffix(f".{os.getpid()}.tmp")
    try:
        try:
            r = subprocess.run([cc, *FLAGS, str(source), "-o", str(partial), "-lm"],
                               capture_output=True, text=True, timeout=COMPILE_TIMEOUT_S)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise CompileError(f"{cc} could not compile the NLP: {exc}") from None
        if r.returncode != 0:
            raise CompileError(f"{cc} failed on the NLP ({r.returncode}): {r.stderr.strip()[-500:]}")
        os.replace(partial, path)  # atomic: a reader sees the whole library or none
    finally:
        partial.unlink(missing_ok=True)
