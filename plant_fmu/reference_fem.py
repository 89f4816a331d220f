"""A second independent reference for the chip's field: finite elements of the same geometry.

Not used by the plant or the controllers; it checks ``plant_fmu.coupling`` by a method that
shares nothing with it but the geometry. The fluid above the chip is the half ball z >= 0 about the
array's centre (the plane z = 0 is a symmetry plane of coplanar conductors):

- Dirichlet on every disk of the z = 0 face (electrode j at 1 V, every other conductor at 0 V),
- the natural Neumann condition on the rest of z = 0 (no normal field off the conductors),
- the Robin condition d phi / dn + phi / R = 0 on the hemisphere, exact for a monopole far away.

With a cover at z = H the fluid is the cylinder 0 <= z <= H of radius R instead: a grounded cover
is phi = 0 on the top and (the field decays exponentially under it) on the side; an insulating one
is the natural Neumann condition on both, where the potential far away floats.

The mesh is gmsh's (the disks embedded in the flat face, sizes graded towards their rims, where
the charge density is singular), the elements scikit-fem's quadratic tetrahedra, the solver
conjugate gradients with pyamg's smoothed aggregation. The in-plane field at the wires' height is
the central difference of the interpolated potential (a step of 0.1 radius): the P2 gradient
jumps between elements, the potential does not. Lengths are in units of the electrode radius,
so the fields come out per volt per radius.

gmsh, scikit-fem and pyamg are test dependencies (``pip install '.[test]'``).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

__all__ = ["MeshSizes", "ArrayFEM"]


@dataclass(frozen=True)
class MeshSizes:
    """Element sizes in units of the radius: at the rims, on the disks, in the slab the wires use
    (z < 2) and far away, with the half ball's radius."""

    rim: float = 0.05
    disk: float = 0.1
    slab: float = 0.25
    far: float = 5.0
    ball: float = 40.0


@dataclass
class ArrayFEM:
    """The rows x cols array (and any further disks at 0 V) solved by finite elements."""

    rows: int
    cols: int
    pitch: float  # over the radius
    sizes: MeshSizes = field(default_factory=MeshSizes)
    extra: list[tuple[float, float, float]] = field(default_factory=list)  # (x, y, radius) at 0 V
    cover: tuple[str, float] | None = None  # ("grounded" | "insulating", height over the radius)
    max_tets: int = 1_500_000
    tol: float = 1e-10  # conjugate gradients' relative residual

    def __post_init__(self) -> None:
        grid = [(c * self.pitch, r * self.pitch, 1.0) for r in range(self.rows) for c in range(self.cols)]
        self.disks = np.array(grid + [tuple(map(float, d)) for d in self.extra], dtype=float)
        self.timings: dict[str, float] = {}
        self._mesh()
        self._solve()

    @property
    def n_driven(self) -> int:
        return self.rows * self.cols

    def _mesh(self) -> None:
        import gmsh

        s, cen = self.sizes, self.disks
        if self.cover is not None:  # under a cover nothing is far in z: at most half its height
            s = dataclasses.replace(s, far=min(s.far, 0.5 * self.cover[1]))
        t0 = time.perf_counter()
        gmsh.initialize(readConfigFiles=False)
        try:
            gmsh.option.setNumber("General.Terminal", 0)
            gmsh.option.setNumber("General.NumThreads", 1)
            gmsh.model.add("chip")
            occ = gmsh.model.occ
            mid = 0.5 * (cen[:, :2].min(0) + cen[:, :2].max(0))
            if self.cover is None:
                ball = occ.addSphere(mid[0], mid[1], 0.0, s.ball, -1, 0.0, np.pi / 2, 2 * np.pi)
            else:
                ball = occ.addCylinder(mid[0], mid[1], 0.0, 0.0, 0.0, self.cover[1], s.ball)
            disks = [occ.addDisk(x, y, 0.0, r, r) for x, y, r in cen]
            occ.fragment([(3, ball)], [(2, d) for d in disks])
            occ.synchronize()
            surfaces, rims = self._disk_surfaces(gmsh, occ)
            f = gmsh.model.mesh.field
            f.add("Distance", 1)
            f.setNumbers(1, "CurvesList", rims)
            f.setNumber(1, "Sampling", 600)
            _threshold(f, 2, 1, s.rim, s.slab, 0.03, 1.0)
            f.add("Distance", 3)
            f.setNumbers(3, "SurfacesList", surfaces)
            f.setNumber(3, "Sampling", 80)
            _threshold(f, 4, 3, s.disk, s.slab, 0.05, 1.0)
            lo, hi = cen[:, :2].min(0) - cen[:, 2].max() - self.pitch, cen[:, :2].max(0) + cen[:, 2].max() + self.pitch
            f.add("Box", 5)
            for key, value in (("VIn", s.slab), ("VOut", s.far), ("XMin", lo[0]), ("XMax", hi[0]), ("YMin", lo[1]),
                               ("YMax", hi[1]), ("ZMin", -1.0), ("ZMax", 2.0), ("Thickness", (s.far - s.slab) / 0.2)):
                f.setNumber(5, key, value)  # fmt: skip
            f.add("Min", 6)
            f.setNumbers(6, "FieldsList", [2, 4, 5])
            f.setAsBackgroundMesh(6)
            for option in ("Mesh.MeshSizeExtendFromBoundary", "Mesh.MeshSizeFromPoints", "Mesh.MeshSizeFromCurvature"):
                gmsh.option.setNumber(option, 0)
            gmsh.option.setNumber("Mesh.MeshSizeMax", s.far)
            gmsh.option.setNumber("Mesh.Algorithm", 6)
            gmsh.option.setNumber("Mesh.Algorithm3D", 1)
            gmsh.model.mesh.generate(3)
            tags, xyz, _ = gmsh.model.mesh.getNodes()
            tets = np.concatenate([t.reshape(-1, 4) for t in gmsh.model.mesh.getElements(3)[2]])
        finally:
            gmsh.finalize()
        if len(tets) > self.max_tets:
            raise RuntimeError(f"the mesh has {len(tets)} tetrahedra, more than max_tets = {self.max_tets}")
        index = np.full(int(tags.max()) + 1, -1, dtype=np.int64)
        index[tags] = np.arange(len(tags))
        t = index[tets]
        used = np.unique(t)
        renumber = np.full(len(tags), -1, dtype=np.int64)
        renumber[used] = np.arange(len(used))
        self._points = np.ascontiguousarray(xyz.reshape(-1, 3)[used].T)
        self._tets = np.ascontiguousarray(renumber[t].T)
        self.n_tets = self._tets.shape[1]
        self.timings["mesh"] = time.perf_counter() - t0

    def _disk_surfaces(self, gmsh, occ) -> tuple[list[int], list[int]]:
        """The disks' surface tags in the flat face and their rims' curve tags."""
        surfaces, rims = [], []
        for dim, tag in gmsh.model.getEntities(2):
            x, y, z = occ.getCenterOfMass(dim, tag)
            box = gmsh.model.getBoundingBox(dim, tag)
            flat = abs(box[2]) < 1e-6 and abs(box[5]) < 1e-6  # OCC pads its boxes by about 1e-7
            hit = np.hypot(self.disks[:, 0] - x, self.disks[:, 1] - y) < 1e-6
            if flat and abs(z) < 1e-9 and hit.any() and box[3] - box[0] < 2.5 * self.disks[hit, 2].max():
                surfaces.append(tag)
                rims += [t for _, t in gmsh.model.getBoundary([(dim, tag)], oriented=False)]
        if len(surfaces) != len(self.disks):
            raise RuntimeError(f"found {len(surfaces)} disk surfaces in the mesh, expected {len(self.disks)}")
        return surfaces, rims

    def _solve(self) -> None:
        import pyamg
        import skfem
        from skfem.helpers import dot, grad

        t0 = time.perf_counter()
        mesh = skfem.MeshTet(self._points, self._tets)
        element = skfem.ElementTetP2()
        basis = skfem.Basis(mesh, element, intorder=2)
        boundary = mesh.boundary_facets()
        sphere = boundary[mesh.p[2, mesh.facets[:, boundary]].max(axis=0) > 1e-9]  # all but the plane z = 0
        far = skfem.FacetBasis(mesh, element, facets=sphere, intorder=4)
        radius = self.sizes.ball

        @skfem.BilinearForm
        def laplace(u, v, _):
            return dot(grad(u), grad(v))

        @skfem.BilinearForm
        def robin(u, v, _):
            return u * v / radius

        A = laplace.assemble(basis)
        if self.cover is None:
            A = A + robin.assemble(far)
        A = A.tocsr()
        X = basis.doflocs
        on_plane = np.abs(X[2]) < 1e-9
        on_disk = [np.where(on_plane & (np.hypot(X[0] - x, X[1] - y) <= r * (1 + 1e-7)))[0] for x, y, r in self.disks]
        if self.cover is not None and self.cover[0] == "grounded":  # the top and the side at 0 V
            on_disk.append(np.setdiff1d(basis.get_dofs(sphere).flatten(), np.concatenate(on_disk)))
        fixed = np.concatenate(on_disk)
        free = np.setdiff1d(np.arange(basis.N), fixed)
        A_ff, A_fd = A[free][:, free].tocsr(), A[free][:, fixed].tocsr()
        self.timings["assembly"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        amg = pyamg.smoothed_aggregation_solver(A_ff, symmetry="hermitian", max_coarse=1000)
        self.timings["amg"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        self._solutions, starts = [], np.cumsum([0] + [len(d) for d in on_disk])
        self.iterations = []
        for j in range(self.n_driven):
            g = np.zeros(len(fixed))
            g[starts[j]:starts[j + 1]] = 1.0
            u = np.zeros(basis.N)
            u[fixed] = g
            residuals: list[float] = []
            u[free] = amg.solve(-(A_fd @ g), tol=self.tol, accel="cg", maxiter=300, residuals=residuals)
            self._solutions.append(u)
            self.iterations.append(len(residuals))
        self.timings["solve"] = time.perf_counter() - t0
        self._basis = basis
        self.n_dofs = basis.N

    def fields(self, x: np.ndarray, y: np.ndarray, h: float, step: float = 0.1) -> np.ndarray:
        """(M, 2, N): electrode j's in-plane field per volt at the points (x, y, h), per radius."""
        x, y = np.asarray(x, dtype=float).ravel(), np.asarray(y, dtype=float).ravel()
        shifts = [(step, 0.0), (-step, 0.0), (0.0, step), (0.0, -step)]
        points = np.hstack([np.vstack([x + dx, y + dy, np.full_like(x, h)]) for dx, dy in shifts])
        probe = _probe_matrix(self._basis, points)
        out = np.empty((self.n_driven, 2, x.size))
        for j, u in enumerate(self._solutions):
            v = (probe @ u).reshape(4, -1)
            out[j, 0] = -(v[0] - v[1]) / (2 * step)
            out[j, 1] = -(v[2] - v[3]) / (2 * step)
        return out


def _threshold(f, tag: int, source: int, size_min: float, size_max: float, d_min: float, d_max: float) -> None:
    f.add("Threshold", tag)
    f.setNumber(tag, "InField", source)
    for key, value in (("SizeMin", size_min), ("SizeMax", size_max), ("DistMin", d_min), ("DistMax", d_max),
                       ("StopAtDistMax", 1)):
        f.setNumber(tag, key, value)  # fmt: skip


def _containing_tets(mesh, points: np.ndarray, k: int = 64) -> np.ndarray:
    """The tetrahedron holding each point: a k-d tree on the centroids, then barycentric tests
    (scikit-fem's own finder for tetrahedra compares every point with every element)."""
    from scipy.spatial import cKDTree

    P, T = mesh.p, mesh.t
    tree = cKDTree(P[:, T].mean(axis=1).T)
    cells = np.full(points.shape[1], -1)
    todo = np.arange(points.shape[1])
    while todo.size and k <= 4096:
        _, candidates = tree.query(points[:, todo].T, k=min(k, T.shape[1]))
        for i, c in zip(todo, candidates):
            v0 = P[:, T[0, c]]
            M = np.stack([P[:, T[1, c]] - v0, P[:, T[2, c]] - v0, P[:, T[3, c]] - v0], axis=-1)
            lam = np.linalg.solve(M.transpose(1, 0, 2), (points[:, i:i + 1] - v0).T[:, :, None])[:, :, 0]
            inside = np.minimum(lam.min(axis=1), 1 - lam.sum(axis=1))
            best = np.argmax(inside)
            if inside[best] > -1e-10:
                cells[i] = c[best]
        todo = np.where(cells < 0)[0]
        k *= 4
    if todo.size:
        raise RuntimeError(f"{todo.size} points lie outside the mesh")
    return cells


def _probe_matrix(basis, points: np.ndarray):
    """Sparse matrix from the FE coefficients to the solution's values at the points."""
    from scipy.sparse import coo_matrix

    cells = _containing_tets(basis.mesh, points)
    local = basis.mapping.invF(points[:, :, None], tind=cells)
    values = np.array([np.asarray(basis.elem.gbasis(basis.mapping, local, k, tind=cells)[0])[:, 0]
                       for k in range(basis.Nbfun)])  # fmt: skip
    rows = np.tile(np.arange(points.shape[1]), basis.Nbfun)
    cols = basis.element_dofs[:, cells].ravel()
    return coo_matrix((values.ravel(), (rows, cols)), shape=(points.shape[1], basis.N)).tocsr()
