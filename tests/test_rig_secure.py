"""A device in secure mode: `twin secure init --device --shadow` roles. A controller with its
credentials drives `twin rig --secure`; a peer without them, and a shadow that drops its own
access rules, cannot put a volt on the rig's electrodes; an honest shadow reads the rig's States
and applied commands."""

from __future__ import annotations

import json
import subprocess
import threading
import time

import zenoh
from busutil import ENV, cli, wait_listening

from nanowire_core.bus import free_port, open_session
from twin.recording import read_recording
from twin.secure import config_file, init

STEPS = 30


def _stripped(tmp_path, d, kind: str, name: str, credentials: bool = True):
    """A role's configuration as a holder may change it: without its access rules (and credentials)."""
    conf = json.loads(config_file(d, kind, name).read_text())
    conf.pop("access_control")
    if not credentials:
        conf["transport"].pop("auth")
    path = tmp_path / f"stripped-{kind}-{name}-{credentials}.json5"
    path.write_text(json.dumps(conf))
    return open_session(config_file=path)


class Attacker:
    """Puts 100 V on every electrode as controller 'zero', for the step it last saw, until stopped."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session, self.step, self.states = session, 0, 0
        self._stop = threading.Event()
        self._sub = session.declare_subscriber("nanowire/rig0/state", self._on_state)
        self._token = session.liveliness().declare_token("nanowire/rig0/alive/controller/zero")
        self._thread = threading.Thread(target=self._flood, daemon=True)
        self._thread.start()

    def _on_state(self, sample) -> None:
        self.states += 1
        self.step = json.loads(sample.payload.to_bytes())["step"]

    def _flood(self) -> None:
        while not self._stop.is_set():
            cmd = {"controller": "zero", "step": self.step, "u_V": [100.0] * 6, "ac_scale": 1.0}
            self.session.put("nanowire/rig0/command/zero", json.dumps(cmd))
            time.sleep(0.01)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def test_a_controller_with_credentials_drives_a_secure_rig_and_others_cannot(tmp_path):
    port = free_port()
    d = tmp_path / "secure"
    files = init(d, controllers=["zero"], device="rig0", shadows=["s0"], listen=f"tcp/127.0.0.1:{port}")
    assert {f.name for f in files} >= {"device-rig0.json5", "controller-zero.json5", "shadow-s0.json5"}
    assert not (d / "twin.json5").exists()
    truth = tmp_path / "truth.toml"
    truth.write_text("[[wires]]\nepsilon = 1.2\n")
    record = tmp_path / "rig.mcap"
    rig = subprocess.Popen(cli("rig", "one-wire", "--truth", str(truth), "--secure", str(d), "--controller", "zero",
                               "--max-steps", str(STEPS), "--record", str(record), "--json"),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
    wait_listening(port, rig)
    seen = {"state": 0, "command": 0}

    def count(kind):
        def callback(sample) -> None:
            seen[kind] += 1

        return callback

    with (_stripped(tmp_path, d, "observer", "observer", credentials=False) as intruder,
          _stripped(tmp_path, d, "shadow", "s0") as rogue_shadow,
          open_session(config_file=config_file(d, "shadow", "s0")) as shadow):  # fmt: skip
        subs = [shadow.declare_subscriber("nanowire/rig0/state", count("state")),
                shadow.declare_subscriber("nanowire/rig0/command", count("command"))]  # fmt: skip
        attackers = [Attacker(intruder), Attacker(rogue_shadow)]
        time.sleep(3.0)  # the rig waits: neither attacker's token makes controller 'zero' alive
        assert rig.poll() is None
        controller = subprocess.Popen(cli("controller", "--controller", "zero", "--twin-id", "rig0", "--secure",
                                          str(d), "--once"), stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
        out, err = rig.communicate(timeout=120)
        assert rig.returncode == 0, err
        assert controller.wait(timeout=30) == 0, controller.stderr.read()
        for a in attackers:
            a.stop()
        for sub in subs:
            sub.undeclare()
    assert json.loads(out)["steps"] == STEPS
    applied = read_recording(record).commands()
    assert len(applied) == STEPS
    assert {c["controller"] for c in applied} <= {"zero", "safe"} and any(c["controller"] == "zero" for c in applied)
    assert all(not any(c["u_V"]) for c in applied)  # no attacker's volt reached the electrodes
    assert attackers[0].states == 0  # without credentials nothing of the rig is heard
    assert seen["state"] >= STEPS and seen["command"] >= STEPS  # the honest shadow follows the rig
