"""What a client says when no twin answers: against a real secure twin without credentials (the
twin may be in secure mode), as an observer trying to switch (the role may not select), and with
nothing listening at all (no twin is running there)."""

from __future__ import annotations

import subprocess

from busutil import ENV, cli, stop_all, wait_listening
from nanowire_core.bus import free_port, loopback_endpoint
from twin.secure import init


def _twin(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(cli(*args), capture_output=True, text=True, env=ENV, timeout=60)


def test_a_client_without_credentials_or_role_is_told_what_may_be_wrong(tmp_path):
    port = free_port()
    d = tmp_path / "secure"
    init(d, controllers=["zero"], operators=["alice"], listen=f"tcp/127.0.0.1:{port}")
    twin = subprocess.Popen(cli("serve", "one-wire", "--secure", str(d), "--no-record", "--max-steps", "10000000"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
    try:
        wait_listening(port, twin)
        res = _twin("status", "--secure", str(d), "--timeout", "10")
        assert res.returncode == 0 and "twin twin0" in res.stdout, "with credentials the twin answers"
        res = _twin("status", "--connect", loopback_endpoint(port), "--timeout", "2")
        assert res.returncode == 1
        assert "no twin 'twin0' answered" in res.stderr and "What may be wrong" in res.stderr
        assert "secure mode" in res.stderr and "--secure DIR" in res.stderr, res.stderr
        assert "nothing listens" not in res.stderr, "the twin does listen"
        res = _twin("switch", "zero", "--zenoh-config", str(d / "observer-observer.json5"), "--timeout", "2")
        assert res.returncode == 1
        assert "may not select" in res.stderr and "--as OPERATOR" in res.stderr, res.stderr
    finally:
        stop_all(twin)


def test_with_nothing_listening_it_says_no_twin_is_running_there():
    ep = loopback_endpoint(free_port())
    res = _twin("status", "--connect", ep, "--timeout", "1")
    assert res.returncode == 1 and "Traceback" not in res.stderr
    assert f"nothing listens on {ep}" in res.stderr and "--connect ENDPOINT" in res.stderr, res.stderr
    assert "secure mode" not in res.stderr
