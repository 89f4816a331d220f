"""A run live in Foxglove: the run's channels on a Foxglove WebSocket server (the Foxglove SDK's).

The server listens on loopback unless told otherwise; Foxglove connects to ``ws://HOST:PORT``. It
sends the same channels, with the same JSON Schemas, as a recording holds. A slow or absent viewer
never holds a run up: the server keeps a bounded backlog per client and drops what does not fit.
"""

from __future__ import annotations

import threading
import time
from typing import Iterable

import foxglove

from twin.recording import MESSAGE_ENCODING, SCHEMA_ENCODING, _dumps, schema_for

DEFAULT_PORT = 8765
CLOSE_DRAIN_S = 0.5  # the server sends from its queues in its own threads: time for them to empty


class FoxgloveError(RuntimeError):
    """The live view could not start; the message says why and what to do."""


class _Subscribed(foxglove.ServerListener):
    """Server listener that notes when a client first subscribes to a channel."""

    def __init__(self) -> None:
        self.event = threading.Event()

    def on_subscribe(self, client, channel) -> None:
        self.event.set()


class FoxgloveLive:
    """A Foxglove WebSocket server with one channel per topic; ``write_raw`` sends a JSON message.

    A context manager; ``port`` is the port it listens on (useful with port 0, a free one).
    """

    def __init__(self, port: int = DEFAULT_PORT, host: str = "127.0.0.1", name: str = "nanowire-twin",
                 topics: Iterable[str] = ()):  # fmt: skip
        self.context = foxglove.Context()
        self._listener = _Subscribed()
        self._channels: dict[str, foxglove.Channel] = {}
        self._lock = threading.Lock()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=int(port), context=self.context,
                                                server_listener=self._listener)  # fmt: skip
        except Exception as exc:  # the SDK raises its own error types; all mean the same here
            raise FoxgloveError(f"cannot start the Foxglove server on {host}:{port} ({exc}); "
                                "is the port in use? give another with --foxglove PORT") from None  # fmt: skip
        for topic in topics:
            self.channel(topic)

    @property
    def port(self) -> int:
        return int(self.server.port)

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def channel(self, topic: str) -> foxglove.Channel:
        """The channel of a topic, advertised to viewers on first use."""
        with self._lock:
            ch = self._channels.get(topic)
            if ch is None:
                name, schema = schema_for(topic)
                ch = self._channels[topic] = foxglove.Channel(
                    topic, message_encoding=MESSAGE_ENCODING, context=self.context,
                    schema=foxglove.Schema(name=name, encoding=SCHEMA_ENCODING, data=_dumps(schema).encode()))  # fmt: skip
            return ch

    def write_raw(self, topic: str, payload: bytes, log_time_ns: int | None = None,
                  publish_time_ns: int | None = None) -> None:  # fmt: skip
        self.channel(topic).log(bytes(payload), log_time=log_time_ns)

    def wait_for_viewer(self, timeout_s: float) -> bool:
        """Wait until a viewer subscribes to a channel; False if none did within timeout_s."""
        return self._listener.event.wait(timeout_s)

    def close(self) -> None:
        """Stop the server; with a viewer, after CLOSE_DRAIN_S, so that the messages it still
        queues (the end of a run or a replay) reach the viewer before the connection closes."""
        if self._listener.event.is_set():
            time.sleep(CLOSE_DRAIN_S)
        self.server.stop()

    def __enter__(self) -> "FoxgloveLive":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
