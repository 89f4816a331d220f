"""The live view admits viewers by their page's Origin, and a viewer's bad messages cannot flood the
twin's log."""

from __future__ import annotations

import json
import time

import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from busutil import start_twin, stop_all, stop_twin
from nanowire_core.bus import free_port
from twin.live import OriginPolicy

SUBPROTOCOL = "foxglove.sdk.v1"


def _viewer(port: int, origin: str | None):
    headers = {"Origin": origin} if origin else {}
    return connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], additional_headers=headers, open_timeout=10)


def _server_info(ws) -> dict:
    return json.loads(ws.recv(timeout=10))


def test_a_foreign_origin_is_refused_a_loopback_one_is_served():
    port = free_port()
    twin, _ = start_twin("one-wire", "--foxglove", str(port), "--max-steps", "1000")
    try:
        deadline = time.monotonic() + 60
        while True:  # until the live view listens
            try:
                with _viewer(port, "http://127.0.0.1") as ws:
                    assert _server_info(ws)["op"] == "serverInfo"
                    channels = json.loads(ws.recv(timeout=10))
                    assert channels["op"] == "advertise" and channels["channels"]
                break
            except (ConnectionRefusedError, OSError):
                assert time.monotonic() < deadline, "the live view did not listen"
                time.sleep(0.2)
        with pytest.raises(InvalidStatus) as refused:
            with _viewer(port, "http://evil.example") as ws:
                ws.recv(timeout=10)
        assert refused.value.response.status_code == 403
        for origin in ("http://localhost:3000", "https://[::1]:8443", None):
            with _viewer(port, origin) as ws:
                assert _server_info(ws)["op"] == "serverInfo"
        with _viewer(port, "http://localhost") as ws:
            _server_info(ws)
            for _ in range(300):
                ws.send("not a Foxglove message")
            time.sleep(1.0)
    finally:
        _, err = stop_twin(twin)
        stop_all(twin)
    lines = [line for line in err.splitlines() if "Invalid message" in line]
    assert 1 <= len(lines) <= 3, f"{len(lines)} lines for 300 bad messages"
    assert sum("refused a viewer from origin 'http://evil.example'" in line for line in err.splitlines()) == 1


@pytest.mark.parametrize("origin, allowed", [
    ("http://127.0.0.1", True), ("http://127.0.0.1:8080", True), ("https://localhost", True),
    ("http://[::1]:3000", True), ("http://LOCALHOST:1", True), (None, True),
    ("http://evil.example", False), ("null", False), ("http://127.0.0.1.evil.example", False),
    ("http://localhost.evil.example:80", False), ("file://", False), ("ftp://localhost", False),
    ("http://localhost:notaport", False), ("https://app.foxglove.dev", False), ("http://me@localhost", False),
])  # fmt: skip
def test_the_default_policy_takes_loopback_pages_only(origin, allowed):
    assert OriginPolicy().allows(origin) is allowed


def test_origins_can_be_added():
    policy = OriginPolicy(["https://app.foxglove.dev/"])
    assert policy.allows("https://app.foxglove.dev") and not policy.allows("https://app.foxglove.dev.evil.example")
