"""A new user's live view: `twin run --foxglove --wait-viewer` does not step until a viewer has
subscribed, so the viewer sees the run from its first step; without a viewer it waits only so long."""

from __future__ import annotations

import json
import subprocess
import time

from busutil import ENV, cli, finish, stop_all
from test_foxglove import FoxgloveClient

from nanowire_core.bus import Keys, free_port

KEYS = Keys("twin0")


def test_a_run_waits_for_its_viewer_and_the_viewer_sees_it_from_the_first_step():
    port = free_port()
    run = subprocess.Popen(cli("run", "one-wire", "--controller", "zero", "--max-steps", "40", "--no-record", "--json",
                               "--foxglove", str(port), "--wait-viewer", "120"),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
    try:
        with FoxgloveClient(port) as client:
            client.advertised({KEYS.state})
            # a lockstep run of 40 zero-volt steps is over in well under a second once it starts
            time.sleep(3.0)
            assert run.poll() is None, "the run did not wait for its viewer"
            client.subscribe({KEYS.state})
            got = client.messages(lambda g: any(m["step"] == 40 for _, _, m in g))
        out, err = finish(run, 120)
    finally:
        stop_all(run)
    assert run.returncode == 0, err
    steps = [m["step"] for _, _, m in got]
    assert steps[0] == 0 and steps == list(range(41)), steps[:5]
    assert json.loads(out.strip().splitlines()[-1])["steps"] == 40
    assert f"waiting up to 120 s for a Foxglove viewer: open ws://127.0.0.1:{port}" in err


def test_without_a_viewer_the_run_starts_after_the_wait_and_the_flag_needs_foxglove():
    t0 = time.monotonic()
    res = subprocess.run(cli("run", "one-wire", "--controller", "zero", "--max-steps", "5", "--no-record", "--json",
                             "--foxglove", "0", "--wait-viewer", "2"),
                         capture_output=True, text=True, env=ENV, timeout=120)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout.strip().splitlines()[-1])["steps"] == 5
    assert time.monotonic() - t0 >= 2.0
    assert "waiting up to 2 s for a Foxglove viewer: open ws://127.0.0.1:" in res.stderr
    res = subprocess.run(cli("run", "one-wire", "--controller", "zero", "--wait-viewer"), capture_output=True,
                         text=True, env=ENV, timeout=60)  # fmt: skip
    assert res.returncode == 2 and "give --foxglove" in res.stderr and "Traceback" not in res.stderr
