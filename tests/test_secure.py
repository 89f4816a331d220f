"""Secure mode over real Zenoh sessions: users and passwords, access rules on every process's
ingress, mutual TLS. Intruders, controllers on another's key, observers selecting themselves and
peers forging events and States have no effect; the recording holds only the legitimate commands."""

from __future__ import annotations

import json
import stat
import subprocess
import time

import zenoh

from busutil import ENV, cli, finish, StateWatcher, stop_all, stop_twin, summary_of, wait_listening
from nanowire_core.bus import free_port, loopback_endpoint, open_session
from twin.recording import read_recording
from twin.secure import config_file, init


def _secure_dir(tmp_path, **kw):
    port = free_port()
    d = tmp_path / "secure"
    scheme = "tls" if kw.get("tls") else "tcp"
    init(d, controllers=["zero", "independent"], operators=["alice"], listen=f"{scheme}/127.0.0.1:{port}", **kw)
    return d, port


def _serve(d, port, *args, record=None):
    cmd = cli("serve", "one-wire", "--secure", str(d), "--json", *args)
    cmd += ["--record", str(record)] if record else ["--no-record"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    wait_listening(port, proc)
    return proc


def _controller(d, name, *args):
    return subprocess.Popen(cli("controller", "--controller", name, "--secure", str(d), *args),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip


def _session(d, kind, name=None):
    return open_session(config_file=config_file(d, kind, name))


def _status(session):
    for reply in session.get("nanowire/twin0/control", timeout=3.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return None


def _wait_alive(session, name: str, timeout_s: float = 120.0) -> None:
    """Until the twin's status counts the controller name among the live ones."""
    deadline = time.monotonic() + timeout_s
    while name not in (_status(session) or {}).get("alive", []):
        assert time.monotonic() < deadline, f"{name} never came alive"
        time.sleep(0.2)


def _answer(session, key: str, payload: str | None = None, within_s: float = 5.0) -> dict | None:
    """The first answer to a query asked again until one comes or within_s has passed."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        for reply in session.get(key, payload=payload, timeout=1.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        time.sleep(0.1)
    return None


def _attacker(tmp_path, d, kind, name=None, *, credentials=True, scheme=None):
    """A role's configuration as someone who holds it may change it: without its own access rules
    (they only bind an honest process), without its credentials, or on another scheme. With
    everything kept but the rules, the same session is the control that could connect."""
    conf = json.loads(config_file(d, kind, name).read_text())
    conf.pop("access_control")
    if not credentials:
        conf["transport"].pop("auth")
    if scheme is not None:
        conf["connect"]["endpoints"] = [f"{scheme}/{ep.split('/', 1)[1]}" for ep in conf["connect"]["endpoints"]]
        conf["transport"].pop("link", None)
    path = tmp_path / f"attacker-{kind}-{name}-{credentials}-{scheme}.json5"
    path.write_text(json.dumps(conf))
    return open_session(config_file=path)


def test_init_writes_owner_only_files_for_every_role(tmp_path):
    d, _ = _secure_dir(tmp_path)
    names = sorted(p.name for p in d.iterdir())
    assert names == ["controller-independent.json5", "controller-zero.json5", "observer-observer.json5",
                     "operator-alice.json5", "twin.json5", "users.txt"]  # fmt: skip
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    for p in d.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
    users = dict(line.split(":", 1) for line in (d / "users.txt").read_text().split())
    assert sorted(users) == ["alice", "independent", "observer", "twin", "zero"]
    assert len(set(users.values())) == 5 and all(len(p) >= 24 for p in users.values())
    for p in d.glob("*.json5"):
        zenoh.Config.from_file(str(p))  # Zenoh itself accepts every file


def test_init_refuses_bad_names_with_a_reason(tmp_path):
    res = subprocess.run(cli("secure", "init", str(tmp_path / "s"), "--controller", "a/b"), capture_output=True,
                         text=True, env=ENV, timeout=120)  # fmt: skip
    assert res.returncode == 2 and "controller name 'a/b'" in res.stderr
    res = subprocess.run(cli("secure", "init", str(tmp_path / "s"), "--controller", "twin"), capture_output=True,
                         text=True, env=ENV, timeout=120)  # fmt: skip
    assert res.returncode == 2 and "reserved" in res.stderr


def test_intruders_and_impostors_have_no_effect(tmp_path):
    d, port = _secure_dir(tmp_path)
    rec = tmp_path / "secure.mcap"
    twin = _serve(d, port, "--controller", "zero", "--controller", "independent", "--max-steps", "10000000",
                  record=rec)  # fmt: skip
    ctrl = _controller(d, "zero")
    ep = loopback_endpoint(port)
    try:
        with _session(d, "observer") as obs:
            watcher = StateWatcher(obs, n_wires=1)
            watcher.wait_step(20, timeout_s=120)
            good = json.dumps({"controller": "zero", "step": watcher.last_step + 1, "u_V": [200.0] * 6})
            # 1. no credentials at all; the same session with an observer's credentials is answered
            with _attacker(tmp_path, d, "observer") as control:
                assert _answer(control, "nanowire/twin0/control") is not None, "the control connects"
            with _attacker(tmp_path, d, "observer", credentials=False) as intruder:
                assert _answer(intruder, "nanowire/twin0/control") is None, "an intruder gets no answer"
                for k in range(50):
                    intruder.put("nanowire/twin0/command/zero", good)
                    intruder.put("nanowire/twin0/events", json.dumps({"kind": "finish", "step": 0, "t_s": 0,
                                                                       "detail": {}}))  # fmt: skip
            # 2. a controller with its own credentials, on another's key; forging States and events
            with _attacker(tmp_path, d, "controller", "independent") as impostor:
                scenario = _answer(impostor, "nanowire/twin0/scenario")
                assert scenario is not None and scenario["name"] == "one-wire", "the impostor is connected"
                token = impostor.liveliness().declare_token("nanowire/twin0/alive/controller/zero")
                for k in range(50):
                    step = watcher.last_step
                    impostor.put("nanowire/twin0/command/zero", json.dumps(
                        {"controller": "zero", "step": step, "u_V": [200.0] * 6}))  # fmt: skip
                    impostor.put("nanowire/twin0/state", json.dumps({"step": step + 3, "t_s": 0.0, "x_m": [0.0],
                                 "y_m": [0.0], "theta_rad": [0.0], "field_V_per_m": [[0.0, 0.0]]}))  # fmt: skip
                    impostor.put("nanowire/twin0/events", json.dumps(
                        {"kind": "controller_lost", "step": 0, "t_s": 0, "detail": {"controller": "zero"}}))  # fmt: skip
                    time.sleep(0.002)
                assert _answer(impostor, "nanowire/twin0/control/select", '{"select": "independent"}', 3.0) is None
                token.undeclare()
            # 3. an observer selecting, and declaring itself a controller
            with _session(d, "observer") as nosy:
                time.sleep(0.5)
                assert _status(nosy)["active"] == "zero", "an observer may read the status"
                assert [r for r in nosy.get("nanowire/twin0/control/select", payload='{"select": "observer"}',
                                           timeout=2.0) if r.ok is not None] == []  # fmt: skip
                nosy.liveliness().declare_token("nanowire/twin0/alive/controller/observer")
                time.sleep(0.5)
                st = _status(nosy)
            assert st["alive"] == ["zero"] and st["active"] == "zero" and st["rejected"] == 0, st
            # 4. an operator may select: only a live controller
            with _session(d, "operator", "alice") as op:
                time.sleep(0.5)
                replies = [json.loads(r.ok.payload.to_bytes()) for r in
                           op.get("nanowire/twin0/control/select", payload='{"select": "independent"}', timeout=3.0)
                           if r.ok is not None]  # fmt: skip
            assert replies and replies[0]["ok"] is False and "not alive" in replies[0]["error"]
            step = watcher.last_step
            watcher.wait_step(step + 100, timeout_s=30)
            assert ctrl.poll() is None, "the real controller is still serving"
            out, err = stop_twin(twin, watcher)
    finally:
        stop_all(twin, ctrl)
    assert twin.returncode == 0, err
    r = read_recording(rec)
    assert {c["controller"] for c in r.commands()} == {"zero"}
    assert all(c["u_V"] == [0.0] * 6 for c in r.commands()), "no impostor's voltages were applied"
    assert r.rejected() == [], "nothing from an impostor even reached the twin"
    assert not [e for e in r.events() if e["kind"] in ("timeout", "safe", "controller_lost")]


def test_secure_switch_by_an_operator(tmp_path):
    d, port = _secure_dir(tmp_path)
    twin = _serve(d, port, "--controller", "zero", "--controller", "independent", "--max-steps", "10000000")
    procs = [_controller(d, "zero"), _controller(d, "independent")]
    try:
        with _session(d, "observer") as obs:
            watcher = StateWatcher(obs, n_wires=1)
            _wait_alive(obs, "independent")
            watcher.wait_step(20, timeout_s=120)
            res = subprocess.run(cli("switch", "independent", "--secure", str(d), "--json"), capture_output=True,
                                 text=True, env=ENV, timeout=120)  # fmt: skip
            assert res.returncode == 0, res.stderr
            assert json.loads(res.stdout)["active"] == "independent"
            res = subprocess.run(cli("switch", "zero", "--secure", str(d), "--as", "observer"), capture_output=True,
                                 text=True, env=ENV, timeout=120)  # fmt: skip
            assert res.returncode == 2 and "operator-observer.json5: no such file" in res.stderr
            out, err = finish(twin, timeout_s=120)
            watcher.close()
    finally:
        stop_all(twin, *procs)
    assert twin.returncode == 0, err
    s = summary_of(out)
    assert s["success"] is True and s["controller"] == "independent"


def test_mutual_tls_run_and_a_plain_tcp_peer_is_refused(tmp_path):
    d, port = _secure_dir(tmp_path, tls=True)
    twin = _serve(d, port, "--controller", "independent")
    ctrl = None
    try:
        with _attacker(tmp_path, d, "observer") as control:
            assert _answer(control, "nanowire/twin0/control") is not None, "the control connects"
        with _attacker(tmp_path, d, "observer", scheme="tcp") as plain:
            assert _answer(plain, "nanowire/twin0/control") is None, "the same peer over plain TCP is refused"
        ctrl = _controller(d, "independent", "--once")  # the run starts when it comes alive
        out, err = finish(twin, timeout_s=120)
        finish(ctrl, timeout_s=30)
    finally:
        stop_all(*(p for p in (twin, ctrl) if p is not None))
    assert twin.returncode == 0, err
    assert summary_of(out)["success"] is True
    assert ctrl.returncode == 0


def test_open_mode_refuses_to_listen_beyond_loopback(tmp_path):
    res = subprocess.run(cli("serve", "one-wire", "--listen", "tcp/0.0.0.0:7447", "--no-record"), capture_output=True,
                         text=True, env=ENV, timeout=60, cwd=tmp_path)  # fmt: skip
    assert res.returncode == 2 and "open mode listens on loopback only" in res.stderr and "--secure" in res.stderr
