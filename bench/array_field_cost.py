"""What the array's coupled field would cost the plant: one wire's motion (velocity, rotation, the
field) compiled to C, with the field of superposed isolated disks (today's plant) and with the
moment method's modes, one per disk and three, side by side.

The moment method enters as the mode amplitudes alpha = X u, computed once per step for all
wires (outside the per-wire loop), so the per-wire function takes alpha (M K values) where
today's takes u (M values). Each function is mapped serially over 2,000 wires, generated as C,
compiled as the MPC's functions are (the system's compiler, -O2) and timed; medians of interleaved repeats.
Usage: python bench/array_field_cost.py [--repeats N]
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from controller_service.compiled import FLAGS, _compiler  # noqa: E402
from plant_fmu import physics  # noqa: E402
from plant_fmu.coupling import si_coupling  # noqa: E402

A, P, H = 75e-6, 300e-6, 100e-6
WIRES = 2000


def wire_function(rows: int, cols: int, modes: int | None) -> ca.Function:
    """(pose, parameters, drive) -> (vx, vy, omega, Ex, Ey): drive is u (modes None) or alpha."""
    x = ca.SX.sym("x", 3)
    wp = ca.SX.sym("wp", 4)
    m = rows * cols
    if modes is None:
        drive = ca.SX.sym("u", m)
        e = ca.mtimes(physics.field_gain(x[0], x[1], rows, cols, P, A, H), drive)
        ex, ey = e[0], e[1]
    else:
        drive = ca.SX.sym("alpha", m * modes)
        ex = ey = 0
        for k, (cx, cy) in enumerate(physics.electrode_centres(rows, cols, P)):
            for j, (fx, fy) in enumerate(physics.disk_mode_fields(x[0] - cx, x[1] - cy, H, A)[:modes]):
                ex = ex + fx * drive[k * modes + j]
                ey = ey + fy * drive[k * modes + j]
    eps, mu = physics.permittivity(2.17), 0.217
    vx, vy = physics.velocity(x[2], ex, ey, wp[0], wp[1], eps, mu)
    om = physics.rotation_rate(x[2], ex, ey, wp[2], wp[3], 1.0, 1.0, eps, mu)
    f = ca.Function("wire", [x, wp, drive], [ca.vertcat(vx, vy, om, ex, ey)], {"cse": True})
    return f.map("wires", "serial", WIRES, [2], [])


def compiled(f: ca.Function, directory: Path) -> ca.Function:
    """f generated as C and compiled as the MPC's functions are (its compiler and flags)."""
    src = f.generate(f"{f.name()}_{id(f)}.c", {"with_header": False})
    so = directory / (Path(src).stem + ".so")
    subprocess.run([_compiler(), *FLAGS, src, "-o", str(so), "-lm"], check=True)
    Path(src).unlink()
    return ca.external(f.name(), str(so))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    a = ap.parse_args()
    print(f"{platform.processor() or platform.machine()}, Python {platform.python_version()}, CasADi {ca.__version__}")
    print("| array | superposition, ns per wire | 1 mode | 3 modes |")
    print("|---|---|---|---|")
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        for rows, cols in ((2, 3), (3, 3), (5, 5)):
            m = rows * cols
            X = rng.uniform(-P, cols * P, (3, WIRES))
            X[2] = rng.uniform(0, np.pi, WIRES)
            wp = np.tile([[0.2], [0.12], [1.0], [1.0]], WIRES)
            u = rng.uniform(-200, 200, m)
            variants = {"superposition": (None, u)}
            for K in (1, 3):
                variants[K] = (K, si_coupling(rows, cols, P, A, K) @ u)
            funcs = {k: compiled(wire_function(rows, cols, K), Path(tmp)) for k, (K, _) in variants.items()}
            times = {k: [] for k in funcs}
            out = {}
            for _ in range(a.repeats):
                for k, f in funcs.items():
                    drive = variants[k][1]
                    t0 = time.perf_counter()
                    out[k] = np.asarray(f(X, wp, drive))
                    times[k].append(time.perf_counter() - t0)
            ns = {k: 1e9 * float(np.median(v)) / WIRES for k, v in times.items()}
            base = ns["superposition"]
            print(f"| {rows} x {cols} | {base:.0f} | {ns[1]:.0f} ({ns[1] / base:.2f} x) | {ns[3]:.0f} ({ns[3] / base:.2f} x) |")


if __name__ == "__main__":
    main()
