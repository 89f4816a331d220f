"""A run live in Foxglove: the run's channels on a Foxglove WebSocket server (the Foxglove SDK's).

The server listens on loopback unless told otherwise; Foxglove connects to ``ws://HOST:PORT``. It
sends the same channels, with the same JSON Schemas, as a recording holds. A slow or absent viewer
never holds a run up: the server keeps a bounded backlog per client and drops what does not fit.

Any web page open in the operator's browser may open a WebSocket to loopback, and the SDK's
server has no hook to refuse one (its handshake checks the subprotocol only): a gate here takes
the port instead, refuses (403) a browser's handshake from an origin not allowed (loopback pages
by default, plus the origins given), and relays the others to the SDK's server behind it. That
server serves TLS alone, with a certificate made for it and trusted by the gate alone, so that a
page that finds its port cannot complete a handshake with it either. Bad messages from viewers
are logged at most once a second.

The SDK's server speaks the WebSocket subprotocols ``foxglove.sdk.v1`` and ``foxglove.sdk.v1.1``
only, and answers any other offer with HTTP 400. ``foxglove.websocket.v1`` is the older name of
the same protocol (the ws-protocol specification; Foxglove renamed it when the SDK replaced
ws-protocol and keeps the messages identical under ``foxglove.sdk.v1``, while ``v1.1`` moves the
schemas into a table): the ``@foxglove/ws-protocol`` client, older Foxglove apps and Lichtblick
before its SDK support offer only that name. So the gate relays such a handshake to the SDK as
``foxglove.sdk.v1`` and names ``foxglove.websocket.v1`` back in the reply; the bytes after the
handshake are the same either way. A handshake that offers neither is refused here, with the
names it offered and the ones spoken, in the log and in the reply.
"""

from __future__ import annotations

import asyncio
import logging
import ssl
import threading
import time
from typing import Iterable
from urllib.parse import urlsplit

import foxglove

from nanowire_core.ratelog import RateLimitedLog
from twin.recording import MESSAGE_ENCODING, SCHEMA_ENCODING, _dumps, schema_for

DEFAULT_PORT = 8765
CLOSE_DRAIN_S = 0.5  # the server sends from its queues in its own threads: time for them to empty
LOOPBACK_HOSTS = ("localhost", "127.0.0.1", "::1")  # the pages allowed by default, on any port
MAX_HEAD_BYTES = 16 * 1024  # an HTTP upgrade request's head
HEAD_TIMEOUT_S = 5.0
MAX_VIEWERS = 32  # connections at once through the gate
SDK_SUBPROTOCOL = "foxglove.sdk.v1"  # what the SDK's server speaks (and SDK_SUBPROTOCOLS)
SDK_SUBPROTOCOLS = (SDK_SUBPROTOCOL, "foxglove.sdk.v1.1")
LEGACY_SUBPROTOCOL = "foxglove.websocket.v1"  # the same messages under their older name

log = logging.getLogger("twin.live")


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
                 topics: Iterable[str] = (), origins: Iterable[str] = ()):  # fmt: skip
        """origins: web origins allowed besides loopback pages, e.g. ``https://app.foxglove.dev``."""
        self.context = foxglove.Context()
        self._listener = _Subscribed()
        self._channels: dict[str, foxglove.Channel] = {}
        self._lock = threading.Lock()
        _rate_limit_sdk_log()
        cert, key = _self_signed()
        try:
            self.server = foxglove.start_server(name=name, host="127.0.0.1", port=0, context=self.context,
                                                server_listener=self._listener, tls_cert=cert, tls_key=key)  # fmt: skip
        except Exception as exc:  # the SDK raises its own error types; all mean the same here
            raise FoxgloveError(f"cannot start the Foxglove server ({exc})") from None
        try:
            self.gate = _OriginGate(host, int(port), int(self.server.port), cert, OriginPolicy(origins))
        except OSError as exc:
            self.server.stop()
            raise FoxgloveError(f"cannot start the Foxglove server on {host}:{port} ({exc}); "
                                "is the port in use? give another with --foxglove PORT") from None  # fmt: skip
        for topic in topics:
            self.channel(topic)

    @property
    def port(self) -> int:
        return self.gate.port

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
        self.gate.close()
        self.server.stop()

    def __enter__(self) -> "FoxgloveLive":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class OriginPolicy:
    """Which web pages may open the live view: a handshake without an Origin (not a browser), a
    loopback page (any scheme of http/https, any port), or one of the origins given."""

    def __init__(self, extra: Iterable[str] = ()) -> None:
        self.extra = {o.strip().rstrip("/").lower() for o in extra}

    def allows(self, origin: str | None) -> bool:
        if origin is None:
            return True
        origin = origin.strip().rstrip("/").lower()
        if origin in self.extra:
            return True
        try:
            parts = urlsplit(origin)
            port_ok = parts.port is None or parts.port > 0  # .port raises on one that is no number
        except ValueError:
            return False
        return (parts.scheme in ("http", "https") and parts.hostname in LOOPBACK_HOSTS and port_ok
                and parts.username is None and not parts.path)  # fmt: skip


def _header_values(head: bytes, header: bytes) -> list[str]:
    """Every value of a header in an HTTP head, in order (a header may be given more than once)."""
    values = []
    for line in head.split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == header:
            values.append(value.strip().decode("latin-1"))
    return values


def _origin_of(head: bytes) -> str | None:
    """The Origin header of an HTTP request head (None without one)."""
    values = _header_values(head, b"origin")
    return values[0] if values else None


def _offered_subprotocols(head: bytes) -> list[str]:
    """The subprotocols a WebSocket handshake offers, in its order."""
    return [p.strip() for v in _header_values(head, b"sec-websocket-protocol") for p in v.split(",") if p.strip()]


def _with_subprotocol(head: bytes, protocol: str) -> bytes:
    """The HTTP head with its Sec-WebSocket-Protocol header(s) replaced by one naming protocol."""
    lines = head.rstrip(b"\r\n").split(b"\r\n")
    kept = [lines[0]] + [ln for ln in lines[1:] if ln.partition(b":")[0].strip().lower() != b"sec-websocket-protocol"]
    return b"\r\n".join([*kept, b"Sec-WebSocket-Protocol: " + protocol.encode()]) + b"\r\n\r\n"


def _bad_request(reason: str) -> bytes:
    body = reason.encode()
    return (b"HTTP/1.1 400 Bad Request\r\nContent-Type: text/plain; charset=utf-8\r\nContent-Length: "
            + str(len(body)).encode() + b"\r\nConnection: close\r\n\r\n" + body)  # fmt: skip


class _OriginGate:
    """The live view's port: each connection's request head is read, a handshake from an origin
    not allowed is refused, the others are relayed byte for byte (over TLS) to the SDK's server."""

    def __init__(self, host: str, port: int, inner_port: int, inner_cert: bytes, policy: OriginPolicy) -> None:
        self.policy = policy
        self._inner_port = inner_port
        self._tls = ssl.create_default_context(cadata=inner_cert.decode())
        self._log = RateLimitedLog(log)
        self._slots = asyncio.Semaphore(MAX_VIEWERS)
        self._loop = asyncio.new_event_loop()
        self._server = self._loop.run_until_complete(asyncio.start_server(self._serve, host, port))
        self.port = int(self._server.sockets[0].getsockname()[1])
        self._thread = threading.Thread(target=self._loop.run_forever, name="foxglove origin gate", daemon=True)
        self._thread.start()

    def close(self) -> None:
        async def stop() -> None:
            self._server.close()
            for task in asyncio.all_tasks():
                if task is not asyncio.current_task():
                    task.cancel()

        asyncio.run_coroutine_threadsafe(stop(), self._loop).result(timeout=5)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5)
        if not self._thread.is_alive():
            self._loop.close()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._slots.locked():
            self._log.warn("full", f"refused a viewer: {MAX_VIEWERS} are connected already")
            writer.close()
            return
        async with self._slots:
            try:
                await self._relay(reader, writer)
            except (OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, asyncio.TimeoutError,
                    ssl.SSLError):  # fmt: skip
                pass  # a viewer that went, or spoke no HTTP
            finally:
                writer.close()

    async def _relay(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), HEAD_TIMEOUT_S)
        if len(head) > MAX_HEAD_BYTES:
            return
        origin = _origin_of(head)
        if not self.policy.allows(origin):
            self._log.warn("origin", f"refused a viewer from origin {origin[:200]!r}: the live view takes "
                                     "loopback pages and the origins it is given")  # fmt: skip
            writer.write(b"HTTP/1.1 403 Forbidden\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
            await writer.drain()
            return
        offered = _offered_subprotocols(head)
        speaks_sdk = not set(offered).isdisjoint(SDK_SUBPROTOCOLS)
        legacy = not speaks_sdk and LEGACY_SUBPROTOCOL in offered
        if legacy:  # the same protocol under its older name: the SDK hears its own
            head = _with_subprotocol(head, SDK_SUBPROTOCOL)
        elif not speaks_sdk:
            why = (f"the viewer offered the WebSocket subprotocols {', '.join(offered)[:200] or '(none)'}; the live "
                   f"view speaks {', '.join((*SDK_SUBPROTOCOLS, LEGACY_SUBPROTOCOL))} (Foxglove WebSocket: in "
                   "Foxglove, Open connection, Foxglove WebSocket)")  # fmt: skip
            self._log.warn("subprotocol", f"refused a viewer: {why}")
            writer.write(_bad_request(why))
            await writer.drain()
            return
        up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self._inner_port, ssl=self._tls,
                                                             server_hostname="127.0.0.1")  # fmt: skip
        try:
            up_writer.write(head)
            await up_writer.drain()
            reply = await asyncio.wait_for(up_reader.readuntil(b"\r\n\r\n"), HEAD_TIMEOUT_S)
            if legacy and reply.startswith(b"HTTP/1.1 101"):
                reply = _with_subprotocol(reply, LEGACY_SUBPROTOCOL)
            writer.write(reply)
            await writer.drain()
            await asyncio.gather(_pipe(reader, up_writer), _pipe(up_reader, writer))
        finally:
            up_writer.close()


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    try:
        while data := await reader.read(65536):
            writer.write(data)
            await writer.drain()
    finally:
        if writer.can_write_eof():
            writer.write_eof()


def _self_signed() -> tuple[bytes, bytes]:
    """A certificate (PEM) for 127.0.0.1 and its key (PKCS#8 PEM), made for one server."""
    import datetime as dt
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "nanowire-twin live view")])
    now = dt.datetime.now(dt.timezone.utc)
    cert = (
        x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=30))
        .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                       critical=False)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .sign(key, hashes.SHA256())
    )  # fmt: skip
    return (cert.public_bytes(serialization.Encoding.PEM),
            key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                              serialization.NoEncryption()))  # fmt: skip


class _RateLimited(logging.Filter):
    """Passes none of a logger's records on: each is said through a RateLimitedLog instead, so that
    a viewer's flood of bad messages cannot become a flood of log lines."""

    def __init__(self) -> None:
        super().__init__()
        self.log = RateLimitedLog(log)

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= logging.WARNING:
            self.log.warn("viewer", f"Foxglove server: {record.getMessage()[:300]}")
        return False


def _rate_limit_sdk_log() -> None:
    """The SDK logs each invalid viewer message, and each failed handshake, through these loggers."""
    for name in ("foxglove.websocket.connected_client", "foxglove.websocket.server"):
        sdk = logging.getLogger(name)
        if not any(isinstance(f, _RateLimited) for f in sdk.filters):
            sdk.addFilter(_RateLimited())
