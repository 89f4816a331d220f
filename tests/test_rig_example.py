"""The plain-Zenoh rig of docs/device.md (examples/rig_bridge.py) and `twin rig` speak the same
protocol: an unchanged controller drives either, sees its States and finds its commands applied."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import pytest
from busutil import ENV, cli, client_session, wait_listening

from nanowire_core.bus import free_port, loopback_endpoint
from nanowire_core.messages import decode_command, decode_state
from nanowire_core.scenario import SCENARIO_DIR

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "rig_bridge.py"
STEPS = 20


def _device(kind: str, endpoint: str, tmp_path: Path) -> list[str]:
    if kind == "example":
        return [sys.executable, str(EXAMPLE), str(SCENARIO_DIR / "one-wire.toml"), "--controller", "zero",
                "--listen", endpoint, "--steps", str(STEPS)]  # fmt: skip
    truth = tmp_path / "truth.toml"
    truth.write_text("[[wires]]\nepsilon = 1.2\n")
    return cli("rig", "one-wire", "--truth", str(truth), "--device-id", "lab0", "--controller", "zero",
               "--listen", endpoint, "--max-steps", str(STEPS))  # fmt: skip


@pytest.mark.parametrize("kind", ["example", "twin rig"])
def test_an_unchanged_controller_drives_the_device(tmp_path, kind):
    endpoint = loopback_endpoint(free_port())
    device = subprocess.Popen(_device(kind, endpoint, tmp_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=ENV)  # fmt: skip
    wait_listening(int(endpoint.rsplit(":", 1)[1]), device)
    states, applied, lock = [], [], threading.Lock()

    def keep(into, decode):
        def callback(sample) -> None:
            with lock:
                into.append(decode(sample.payload.to_bytes()))

        return callback

    with client_session(endpoint) as session:
        # the example's plain JSON, decoded by the project's own decoders
        subs = [session.declare_subscriber("nanowire/lab0/state", keep(states, decode_state)),
                session.declare_subscriber("nanowire/lab0/command", keep(applied, decode_command))]  # fmt: skip
        controller = subprocess.Popen(cli("controller", "--controller", "zero", "--twin-id", "lab0", "--connect",
                                          endpoint, "--once"), stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
        _, err = device.communicate(timeout=120)
        assert device.returncode == 0, err
        # the controller saw the finish and left by itself: the device's events and status say so
        assert controller.wait(timeout=30) == 0, controller.stderr.read()
        for sub in subs:
            sub.undeclare()
    assert [s.step for s in states][-1] == STEPS
    assert len(applied) == STEPS and [c.step for c in applied] == list(range(STEPS))
    assert sum(c.controller == "zero" for c in applied) >= STEPS // 2
