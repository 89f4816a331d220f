"""The array's field against finite elements of the same geometry (plant_fmu.reference_fem), at
a coarse mesh that fits the test suite; the fine comparison is bench/array_field_fem.py."""

from __future__ import annotations

import numpy as np
import pytest

from plant_fmu.field_errors import field_errors, model_fields
from plant_fmu.reference_fem import ArrayFEM, MeshSizes

ROWS, COLS, PITCH, HEIGHT = 2, 3, 4.0, 4.0 / 3.0  # radii: 300 um pitch and 100 um height at 75 um
COARSE = MeshSizes(rim=0.08, disk=0.16, slab=0.4, ball=20.0)
# Conjugate gradients to 1e-4: the field moves by 0.03 % against 1e-6, the mesh's own error is 1 %.


@pytest.fixture(scope="module")
def points():
    rng = np.random.default_rng(11)
    return rng.uniform(-PITCH, COLS * PITCH, 300), rng.uniform(-PITCH, ROWS * PITCH, 300)


def test_the_moment_method_agrees_with_finite_elements_and_superposition_does_not(points):
    x, y = points
    fem = ArrayFEM(ROWS, COLS, PITCH, COARSE, tol=1e-4)
    reference = fem.fields(x, y, HEIGHT)
    moment = field_errors(model_fields("moment, 3 modes", ROWS, COLS, PITCH, HEIGHT, x, y), reference)
    superposed = field_errors(model_fields("superposition", ROWS, COLS, PITCH, HEIGHT, x, y), reference)
    # The coarse mesh's own error is about 1 % (its single disk against the closed form, below).
    assert moment[0] < 0.02 and moment[1] < 0.04, moment
    assert superposed[0] > 0.15, superposed
    assert moment[0] < superposed[0] / 10, (moment, superposed)


def test_the_finite_elements_reproduce_the_isolated_disk(points):
    """The reference itself: one disk, whose field is known in closed form."""
    x, y = (v[:100] / 3 for v in points)
    fem = ArrayFEM(1, 1, PITCH, COARSE, tol=1e-4)
    exact = model_fields("superposition", 1, 1, PITCH, HEIGHT, x, y)
    median, p90 = field_errors(fem.fields(x, y, HEIGHT), exact)
    assert median < 0.015 and p90 < 0.03, (median, p90)


def test_under_a_grounded_cover_the_images_agree_with_finite_elements(points):
    """The fluid as a cylinder under a grounded cover 4 radii up: the moment method with the
    cover's images against finite elements, and how far the field without the cover is."""
    x, y = points
    cover = ("grounded", 4.0)
    fem = ArrayFEM(ROWS, COLS, PITCH, COARSE, cover=cover, tol=1e-4)
    reference = fem.fields(x, y, HEIGHT)
    covered = field_errors(model_fields("moment, 3 modes", ROWS, COLS, PITCH, HEIGHT, x, y, cover=cover), reference)
    open_top = field_errors(model_fields("moment, 3 modes", ROWS, COLS, PITCH, HEIGHT, x, y), reference)
    assert covered[0] < 0.02 and covered[1] < 0.04, covered
    assert open_top[0] > 0.05 and covered[0] < open_top[0] / 4, (covered, open_top)
