"""The packages depend one way: nanowire_core on neither of the others, controller_service on
nanowire_core and plant_fmu only, twin on all three."""

from __future__ import annotations

import pkgutil
import subprocess
import sys

import pytest

import controller_service
import nanowire_core


def _imported_by(modules: list[str]) -> set[str]:
    code = ("import importlib, sys\n"
            f"for m in {modules!r}: importlib.import_module(m)\n"
            "print('\\n'.join(sorted(sys.modules)))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return {m.split(".")[0] for m in out.stdout.split()}


@pytest.mark.parametrize("package, forbidden", [(nanowire_core, {"twin", "controller_service"}),
                                                (controller_service, {"twin"})])  # fmt: skip
def test_no_package_imports_one_that_depends_on_it(package, forbidden):
    modules = [m.name for m in pkgutil.walk_packages(package.__path__, package.__name__ + ".")]
    assert modules
    assert not (_imported_by(modules) & forbidden)
