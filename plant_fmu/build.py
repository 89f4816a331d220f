"""Generate the plant FMU's sources from the physics and build it with FMPy's CMake build.

The FMU is a source FMU that also carries its Linux binary. Builds are cached by a hash of every
input (generated C, hand-written C layer, variable table, FMI version), so the first use of a
configuration builds it and later uses load it.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import re
import shutil
import subprocess
import tempfile
import threading
from contextlib import contextmanager
from pathlib import Path

import casadi as ca

from plant_fmu import variables
from plant_fmu.model import MAX_SUBSTEPS, STIFF_H_RATE, PlantModel, Structure

C_DIR = Path(__file__).parent / "c"
COMMON_SOURCES = ("plant.c", "physics_gen.c")
LAYER = {3: "fmi3_layer.c", 2: "fmi2_layer.c"}
HEADERS = ("plant.h",)


# Only the FMI functions are exported: with one plant FMU loaded globally, a second of another
# size must not bind to the first one's internal functions.
CMAKE_OPTIONS = {"CMAKE_C_STANDARD_LIBRARIES:STRING": "-lm", "CMAKE_C_FLAGS:STRING": "-fvisibility=hidden"}


class BuildError(RuntimeError):
    """The FMU could not be generated or compiled; the message says what and how to fix it."""


def cache_dir() -> Path:
    root = os.environ.get("NANOWIRE_TWIN_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "nanowire-twin"
    )
    return Path(root) / "fmu"


_CWD_LOCK = threading.Lock()


@contextmanager
def in_directory(path):
    """Run the block in path: CasADi's code generators write only to the working directory,
    which is the process's, so one block at a time."""
    with _CWD_LOCK:
        cwd = os.getcwd()
        os.chdir(path)
        try:
            yield
        finally:
            os.chdir(cwd)


IDENTIFIER_PREFIX = "NanowirePlant_"


def model_identifier(s: Structure) -> str:
    return IDENTIFIER_PREFIX + s.tag


def structure_of(identifier: str) -> Structure:
    """The structure an FMU was built for, from its model identifier; ValueError if it is not a plant's."""
    if not identifier.startswith(IDENTIFIER_PREFIX):
        raise ValueError(f"{identifier!r} is not a nanowire plant FMU's model identifier ({IDENTIFIER_PREFIX}<tag>)")
    return Structure.from_tag(identifier[len(IDENTIFIER_PREFIX):])


def generate_physics_c(s: Structure, out_dir: Path) -> None:
    """physics_gen.c / .h: the CasADi functions of PlantModel as plain C."""
    cg = ca.CodeGenerator("physics_gen.c", {"with_header": True, "casadi_real": "double", "casadi_int": "long long"})
    for f in PlantModel(s).functions():
        cg.add(f)
    with in_directory(out_dir):
        cg.generate()


def _sources(fmi: int) -> list[str]:
    return [LAYER[fmi], *COMMON_SOURCES]


def write_sources(s: Structure, fmi: int, sources_dir: Path) -> str:
    """Write every source of the FMU into sources_dir; returns the content key (hex digest)."""
    if fmi not in LAYER:
        raise BuildError(f"FMI version must be 3 or 2, got {fmi!r}")
    sources_dir.mkdir(parents=True, exist_ok=True)
    generate_physics_c(s, sources_dir)
    for name in (LAYER[fmi], "plant.c", *HEADERS):
        shutil.copyfile(C_DIR / name, sources_dir / name)
    digest = hashlib.sha256()
    # everything config.h is made of, besides the token that is made from this key
    digest.update(f"fmi{fmi}|{s}|{variables.VARIABLES}|{variables.default_start_values(s)}|"
                  f"{STIFF_H_RATE}|{MAX_SUBSTEPS}|{CMAKE_OPTIONS}".encode())  # fmt: skip
    # the model description as built, but for the token (made from this key) and the build's time
    if fmi == 3:
        description = variables.model_description_fmi3(s, "", model_identifier(s))
    else:
        description = variables.model_description_fmi2(s, "", model_identifier(s), _sources(2))
    digest.update(re.sub(r'generationDateAndTime="[^"]*"', "", description).encode())
    for name in sorted(os.listdir(sources_dir)):
        digest.update(name.encode())
        digest.update((sources_dir / name).read_bytes())
    key = digest.hexdigest()
    (sources_dir / "config.h").write_text(variables.config_header(s, _token(key)))
    return key


def _token(key: str) -> str:
    return "{" + f"{key[:8]}-{key[8:12]}-{key[12:16]}-{key[16:20]}-{key[20:32]}" + "}"


def _zip_dir(src: Path, dest: Path) -> None:
    import zipfile

    tmp = dest.with_suffix(dest.suffix + ".tmp")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(src.rglob("*")):
            if path.is_file():
                zf.write(path, path.relative_to(src).as_posix())
    os.replace(tmp, dest)


def build_fmu(s: Structure, output: Path, fmi: int = 3, quiet: bool = True) -> Path:
    """Generate, compile and pack the FMU for structure s to output (an .fmu path)."""
    from fmpy.build import build_platform_binary

    if shutil.which("cmake") is None:
        raise BuildError("cmake was not found on PATH: install CMake (e.g. 'apt-get install cmake') and a C compiler")
    identifier = model_identifier(s)
    output = Path(output)
    with tempfile.TemporaryDirectory(prefix="nanowire-fmu-") as tmp:
        root = Path(tmp) / "fmu"
        key = write_sources(s, fmi, root / "sources")
        token = _token(key)
        if fmi == 3:
            (root / "modelDescription.xml").write_text(variables.model_description_fmi3(s, token, identifier))
            (root / "sources" / "buildDescription.xml").write_text(
                variables.build_description_fmi3(identifier, _sources(3))
            )
        else:
            (root / "modelDescription.xml").write_text(
                variables.model_description_fmi2(s, token, identifier, _sources(2))
            )
        build_dir = Path(tmp) / "build"
        build_dir.mkdir()
        try:
            _run_quiet(
                lambda: build_platform_binary(
                    root,
                    build_dir,
                    cmake_options=CMAKE_OPTIONS,
                ),
                quiet,
            )
        except subprocess.CalledProcessError as exc:
            raise BuildError(
                f"compiling the {identifier} FMU failed ({exc}); run 'twin build-fmu --verbose' to see the compiler output"
            ) from exc
        output.parent.mkdir(parents=True, exist_ok=True)
        _zip_dir(root, output)
    return output


def _run_quiet(fn, quiet: bool) -> None:
    """Run fn with the child processes' stdout/stderr sent to a log unless something fails."""
    if not quiet:
        fn()
        return
    with tempfile.TemporaryFile(mode="w+") as log:
        saved = os.dup(1), os.dup(2)
        try:
            os.dup2(log.fileno(), 1)
            os.dup2(log.fileno(), 2)
            fn()
        except subprocess.CalledProcessError:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            log.seek(0)
            print(log.read()[-4000:])
            raise
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])


def cached_fmu(s: Structure, fmi: int = 3) -> Path:
    """The FMU for structure s, built on first use and cached by the hash of its inputs."""
    with tempfile.TemporaryDirectory(prefix="nanowire-key-") as tmp:
        key = write_sources(s, fmi, Path(tmp))
    directory = cache_dir()
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{model_identifier(s)}-fmi{fmi}-{key[:16]}.fmu"
    if path.exists():
        return path
    with open(directory / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # one build per key even with several processes
        if not path.exists():
            build_fmu(s, path, fmi)
    return path
