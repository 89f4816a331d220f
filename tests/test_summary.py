"""Per-run statistics in bounded memory (pure logic)."""

from __future__ import annotations

import numpy as np

from twin.summary import SolveTimes, solve_stats_ms


def test_solve_times_are_exact_until_the_capacity_then_bounded():
    st = SolveTimes(capacity=1000)
    values = np.random.default_rng(3).exponential(0.01, 1000)
    for v in values:
        st.add(float(v))
    exact = solve_stats_ms(list(values))
    assert solve_stats_ms(st) == exact
    # then 100,000 slow solves and 100,000 fast ones: a uniform sample of everything holds about
    # half slow ones; a sample that froze at its capacity, or kept only the latest, holds none
    rng = np.random.default_rng(4)
    for v in np.concatenate([rng.exponential(0.1, 100_000), rng.exponential(0.001, 100_000)]):
        st.add(float(v))
    st.add(5.0)  # the maximum is always exact, sampled or not
    assert st.count == 201_001 and st.values().size == 1000, "memory does not grow with the steps"
    slow = np.mean(st.values() > 0.02)  # P(> 20 ms): 0.82 for the slow ones, 0 for the fast
    assert 0.41 - 0.06 < slow < 0.41 + 0.06, slow
    stats = solve_stats_ms(st)
    assert stats["max"] == 5000.0
    assert stats["p95"] > 100.0, stats  # from the slow half


def test_equal_runs_report_equally():
    a, b = SolveTimes(capacity=50), SolveTimes(capacity=50)
    for v in np.linspace(0, 1, 5000):
        a.add(float(v))
        b.add(float(v))
    assert solve_stats_ms(a) == solve_stats_ms(b)


def test_progress_expects_the_end_from_the_worst_wires_rate_of_approach():
    from collections import deque

    from twin.progress import expected_end

    falling = deque([(100, 60.0), (200, 40.0)])  # 0.2 um a step, 35 um from a 5 um tolerance
    assert expected_end(falling, 5.0, 10_000) == 375
    assert expected_end(falling, 5.0, 300) == 300, "never beyond max_steps"
    assert expected_end(deque([(100, 40.0), (200, 40.0)]), 5.0, 10_000) == 10_000, "not falling: max_steps"
    assert expected_end(deque([(100, 20.0), (200, 41.0)]), 5.0, 10_000) == 10_000
    assert expected_end(deque([(150, 9.0), (250, 4.0)]), 5.0, 10_000) == 250, "arrived: now"
    assert expected_end(deque([(7, 30.0)]), 5.0, 10_000) == 10_000, "one point: no rate yet"
    assert expected_end(deque([(199, 5.01), (200, 5.0)]), 5.0, 10_000) == 200
