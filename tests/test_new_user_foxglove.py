"""A new user's Foxglove: a client that speaks the protocol under its older name,
`foxglove.websocket.v1`, is served as one that says `foxglove.sdk.v1`; one that offers neither is
told which names are spoken."""

from __future__ import annotations

import json
import logging
import struct

import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from twin.live import FoxgloveLive

TOPIC = "nanowire/twin0/state"


@pytest.fixture
def live():
    with FoxgloveLive(port=0, topics=[TOPIC]) as server:
        yield server


@pytest.mark.parametrize("offered", [["foxglove.websocket.v1"], ["foxglove.sdk.v1"],
                                     ["foxglove.websocket.v1", "foxglove.sdk.v1"]])  # fmt: skip
def test_either_name_of_the_protocol_is_served(live, offered):
    with connect(live.url, subprotocols=offered, open_timeout=10) as ws:
        # the name chosen is one the client offered: the old name for a client that knows no other
        assert ws.subprotocol == ("foxglove.websocket.v1" if offered == ["foxglove.websocket.v1"] else "foxglove.sdk.v1")
        assert json.loads(ws.recv(timeout=10))["op"] == "serverInfo"
        advertised = json.loads(ws.recv(timeout=10))
        assert advertised["op"] == "advertise"
        (channel,) = [c for c in advertised["channels"] if c["topic"] == TOPIC]
        assert channel["encoding"] == "json" and channel["schemaName"] and channel["schema"]
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel["id"]}]}))
        assert live.wait_for_viewer(10)
        payload = json.dumps({"step": 3}).encode()
        frame = None
        for _ in range(50):  # the subscription reaches the channel's sinks a moment after the listener
            live.write_raw(TOPIC, payload, log_time_ns=42)
            try:
                frame = ws.recv(timeout=0.2)
                break
            except TimeoutError:
                continue
        assert isinstance(frame, bytes), frame
        opcode, sid, t_ns = struct.unpack_from("<BIQ", frame)
        assert (opcode, sid, t_ns, frame[13:]) == (1, 7, 42, payload)  # the spec's Message Data


def test_a_client_offering_neither_name_is_told_which_are_spoken(live, caplog):
    with caplog.at_level(logging.WARNING, logger="twin.live"):
        with pytest.raises(InvalidStatus) as refused:
            with connect(live.url, subprotocols=["foxglove.websocket.v2"], open_timeout=10):
                pass
    body = bytes(refused.value.response.body).decode()
    assert refused.value.response.status_code == 400
    for text in (body, caplog.text):
        assert "foxglove.websocket.v2" in text and "foxglove.sdk.v1" in text and "foxglove.websocket.v1" in text
