"""CasADi functions evaluated into numpy arrays written in place, for the calls made every step."""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["Buffer"]


class Buffer:
    """A CasADi function evaluated into numpy arrays it writes in place: called the usual way, its
    DM results' conversion to numpy took 2 ms for six wires, the evaluation itself microseconds.
    Every input and output must be dense (the linearisation's, the trial's and the QP's are). It
    holds its arrays: one caller at a time."""

    def __init__(self, f: ca.Function) -> None:
        self.buffer, self.evaluate = f.buffer()
        self.index_in = {name: i for i, name in enumerate(f.name_in())}
        self.index_out = {name: i for i, name in enumerate(f.name_out())}
        # CasADi is column-major: a C-ordered (columns, rows) array holds the matrix transposed
        self.args = [np.zeros((f.size2_in(i), f.size1_in(i))) for i in range(f.n_in())]
        self.res = [np.zeros((f.size2_out(i), f.size1_out(i))) for i in range(f.n_out())]
        for i, a in enumerate(self.args):
            self.buffer.set_arg(i, memoryview(a))
        for i, a in enumerate(self.res):
            self.buffer.set_res(i, memoryview(a))
        if not all(f.sparsity_in(i).is_dense() for i in range(f.n_in())) or not all(
            f.sparsity_out(i).is_dense() for i in range(f.n_out())
        ):
            raise ValueError(f"{f.name()}: every input and output must be dense")

    def __call__(self, *args) -> list[np.ndarray]:
        for a, v in zip(self.args, args):
            a.T[...] = np.asarray(v, dtype=float).reshape(a.T.shape, order="F")
        self.evaluate()
        return [a.T.copy() for a in self.res]

    def put(self, name: str, v: np.ndarray) -> Buffer:
        """The input of that name set to v (its shape, or flat), for ``run``."""
        a = self.args[self.index_in[name]]
        a.T[...] = np.asarray(v, dtype=float).reshape(a.T.shape, order="F")
        return self

    def run(self, *outputs: str) -> list[np.ndarray]:
        """Evaluate with the inputs as ``put``; the outputs of those names, flat copies."""
        self.evaluate()
        return [self.res[self.index_out[name]].ravel().copy() for name in outputs]
