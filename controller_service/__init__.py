"""Ensemble controllers behind one interface, and the service that runs them on the bus."""

import os

# The solvers' BLAS (OpenBLAS, loaded with IPOPT and qpOASES) works on small blocks where threads
# only contend, worst with several runs on one machine: two 4 x 4 MPC runs side by side had a solve
# p95 of 97-100 ms with its default threads, 58-65 ms with one. Set before any solver plugin loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
