"""A replay on a live twin's keys is told apart from the live traffic: every replayed message
carries the replay's attachment."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from busutil import ENV, cli
from nanowire_core.bus import free_port, is_replayed, loopback_endpoint, open_session

RECORDING = Path(__file__).parent / "data" / "recording_before_the_field_model.mcap"


def test_every_replayed_message_is_marked_as_replayed():
    ep = loopback_endpoint(free_port())
    got: list[tuple[str, bytes | None, bool]] = []

    def on_sample(sample) -> None:
        att = sample.attachment
        got.append((str(sample.key_expr), None if att is None else att.to_bytes(), is_replayed(sample)))

    with open_session(listen=[ep]) as session:  # where a live twin would listen
        sub = session.declare_subscriber("nanowire/twin0/**", on_sample)
        res = subprocess.run(cli("replay", str(RECORDING), "--connect", ep, "--wait", "1", "--rate", "100"),
                             capture_output=True, text=True, env=ENV, timeout=120)  # fmt: skip
        sub.undeclare()
    assert res.returncode == 0, res.stderr
    keys = {key for key, _, _ in got}
    assert {"nanowire/twin0/state", "nanowire/twin0/diagnostics/mpc", "nanowire/twin0/command"} <= keys
    assert all(marked for _, _, marked in got), [g for g in got if not g[2]][:3]
    assert all(json.loads(att) == {"replay": True} for _, att, _ in got), "the attachment says so in JSON"
