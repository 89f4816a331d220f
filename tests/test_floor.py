"""The joint floor of an array moved by one field: its gains in the headings, its most a step can
add for given weights (exact, against every voltage corner and a grid of headings), and that it is a
floor no controller beats."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

from nanowire_core.scenario import load_scenario
from twin.floor import JointBound, joint_floor, physical_floor


def _two_wires():
    four = load_scenario("paper-mpc-4")
    return four.with_changes(wires=[dataclasses.asdict(w) for w in four.wires[:2]])


def test_the_gains_are_a_mean_and_one_harmonic_of_twice_the_heading():
    bound = JointBound(load_scenario("paper-mpc-4"))
    rng = np.random.default_rng(3)
    for _ in range(5):
        theta = rng.uniform(-np.pi, np.pi, bound.n)
        c2, s2 = np.cos(2 * theta), np.sin(2 * theta)
        rows = np.concatenate([c2, c2])[:, None], np.concatenate([s2, s2])[:, None]
        J = bound.A + bound.B * rows[0] + bound.G * rows[1]
        assert np.allclose(J, bound.gains(theta), rtol=1e-9, atol=1e-12 * np.abs(J).max())


def test_the_most_a_step_adds_is_reached_over_the_corners_and_headings_and_never_passed():
    bound = JointBound(_two_wires())
    m = bound.signs.shape[1]
    corners = np.array(list(itertools.product((-1.0, 1.0), repeat=m)))  # (2^m, m), in u_bound
    grid = np.linspace(-np.pi / 2, np.pi / 2, 91)  # the gains repeat every half turn
    rng = np.random.default_rng(5)
    for _ in range(3):
        c = rng.normal(size=(bound.n, 2))
        most = bound.most_per_step(c)
        seen = 0.0
        for t0, t1 in itertools.product(grid, grid):
            J = bound.gains(np.array([t0, t1]))
            v = corners @ J.T  # (2^m, 2n): every corner's velocities
            seen = max(seen, float(np.max(v[:, :2] @ c[:, 0] + v[:, 2:] @ c[:, 1])) * bound.step)
        assert seen <= most * (1 + 1e-9), (seen, most)
        assert seen >= most * 0.999, (seen, most)  # a heading grid of 2 degrees comes this close


def test_the_joint_floor_is_a_floor_and_tighter_than_each_wire_alone():
    s = load_scenario("paper-mpc-4")
    floor = joint_floor(s)
    assert floor > physical_floor(s)  # one field for four wires: slower than each alone
    bound = JointBound(s)
    rng = np.random.default_rng(9)
    # any weights give a floor; the solved ones are the best of them
    assert all(bound.steps(rng.normal(size=(bound.n, 2))) <= floor * (1 + 1e-6) for _ in range(200))
