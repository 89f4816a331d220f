"""How the suite shares a machine: tests run side by side on pytest-xdist workers (pyproject's
addopts); what must not be split or doubled is kept together here.

Tests are safe side by side by construction: every twin listens on a free loopback port with
multicast scouting off (its own Zenoh network, so ids like twin0 never meet), every file goes
under tmp_path, and the FMU and compiled-NLP caches are shared, built under a file lock and
written by atomic rename. What remains is cost: a module-scoped fixture is made again on each
worker that runs a test using it, so the tests of the costly ones (a run of the twin each) share
one worker.

The order stays the files' own: the CPU-bound tests (the finite elements, the NLP compilations,
the closed-loop campaigns) then run beside tests that wait on the bus, which use the cores they
leave; sent first, they fought each other for the two cores while the waiting tests came after.
"""

from __future__ import annotations

import pytest

SHARED_FIXTURES = {("test_plot.py", "recording"), ("test_bus.py", "paced_recording"),
                   ("test_foxglove.py", "derived"), ("test_two_stage.py", "run_of")}  # fmt: skip


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        shared = sorted(name for name in getattr(item, "fixturenames", ()) if (item.path.name, name) in SHARED_FIXTURES)
        if shared:
            item.add_marker(pytest.mark.xdist_group(f"{item.path.stem}-{shared[0]}"))
