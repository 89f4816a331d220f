"""Ensemble controllers behind one interface, and the service that runs them on the bus."""

import os

# The solvers' BLAS (OpenBLAS, loaded with IPOPT and qpOASES) works on small blocks where threads
# only contend, worst with several runs on one machine: two 4 x 4 MPC runs side by side had a solve
# p95 of 97-100 ms with its default threads, 58-65 ms with one. Set before any solver plugin loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _numpy_blas_single_threaded() -> None:
    """numpy loaded before this package (a bench, a test run) has its own OpenBLAS running with a
    thread per core, deaf to the variable above: tell it. A small numpy.linalg.eigh took 32 ms
    instead of 0.5 ms on the loaded 2-core machine with two threads."""
    import ctypes
    import glob
    import sys

    np = sys.modules.get("numpy")
    try:
        threads = int(os.environ["OPENBLAS_NUM_THREADS"])
    except ValueError:
        return
    if np is None:
        return  # numpy will load after the variable is set
    for path in glob.glob(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "*openblas*")):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads", "openblas_set_num_threads"):
            if hasattr(lib, name):
                getattr(lib, name)(threads)
                break


_numpy_blas_single_threaded()
