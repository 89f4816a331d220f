"""How the suite shares a machine: tests run side by side on pytest-xdist workers (pyproject's
addopts); what must not be split or doubled is kept together here.

Tests are safe side by side by construction: every twin listens on a free loopback port with
multicast scouting off (its own Zenoh network, so ids like twin0 never meet), every file goes
under tmp_path, and the FMU and compiled-NLP caches are shared, built under a file lock and
written by atomic rename. What remains is cost:

- a module-scoped fixture is made again on each worker that runs a test using it: the tests of
  the costly ones (a run of the twin each) share one worker;
- the modules of the longest tests (a minute or more of CPU each, measured with --durations) go
  first, so that none of them starts last and holds the suite up alone.
"""

from __future__ import annotations

import pytest

SHARED_FIXTURES = {("test_plot.py", "recording"), ("test_bus.py", "paced_recording"),
                   ("test_foxglove.py", "derived"), ("test_two_stage.py", "run_of")}  # fmt: skip
LONGEST_FIRST = ("test_estimation.py", "test_mpc_fast.py", "test_field_fem.py", "test_mpc.py", "test_field_models.py")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    items.sort(key=lambda item: item.path.name not in LONGEST_FIRST)  # stable: the rest keep their order
    for item in items:
        shared = sorted(name for name in getattr(item, "fixturenames", ()) if (item.path.name, name) in SHARED_FIXTURES)
        if shared:
            item.add_marker(pytest.mark.xdist_group(f"{item.path.stem}-{shared[0]}"))
