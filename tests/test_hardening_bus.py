"""The bus's own limits, seen from real processes: the message size Zenoh lets through and the
interfaces a session listens on."""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import threading
import time

import psutil
import pytest
import zenoh

from busutil import ENV
from nanowire_core.bus import MAX_MESSAGE_BYTES, free_port, loopback_endpoint

MiB = 1024 * 1024

RECEIVER = """
import sys, time
from nanowire_core.bus import open_session
with open_session(listen=[sys.argv[1]]) as s:
    s.declare_subscriber("probe/size", lambda sample: print(len(sample.payload.to_bytes()), flush=True))
    print("ready", flush=True)
    time.sleep(120)
"""


def _lines(proc: subprocess.Popen) -> queue.SimpleQueue:
    q: queue.SimpleQueue = queue.SimpleQueue()
    threading.Thread(target=lambda: [q.put(line.strip()) for line in proc.stdout], daemon=True).start()
    return q


def _plain_zenoh_peer(endpoint: str) -> zenoh.Session:
    """A peer with Zenoh's own defaults (shared memory on), as anyone on the machine can open."""
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return zenoh.open(conf)


def test_a_message_over_the_limit_is_not_received_one_below_is():
    assert 1 * MiB < MAX_MESSAGE_BYTES < 5 * MiB
    ep = loopback_endpoint(free_port())
    rx = subprocess.Popen([sys.executable, "-c", RECEIVER, ep], stdout=subprocess.PIPE, text=True, env=ENV)
    lines = _lines(rx)
    try:
        assert lines.get(timeout=60) == "ready"
        with _plain_zenoh_peer(ep) as s:
            pub = s.declare_publisher("probe/size", congestion_control=zenoh.CongestionControl.BLOCK)
            deadline = time.monotonic() + 30
            while True:  # until the link is up and the subscription known
                pub.put(b"ping")
                try:
                    if lines.get(timeout=0.2) == "4":
                        break
                except queue.Empty:
                    assert time.monotonic() < deadline, "the receiver heard nothing"
            # twice: Zenoh's shared memory starts lazily, so a first large message may go over
            # the network (and meet the limit) where the next one would not
            for n in (5 * MiB, 1 * MiB, 5 * MiB, 3):
                pub.put(b"x" * n)
            got = []
            while "3" not in got:
                got.append(lines.get(timeout=30))
    finally:
        rx.kill()
        rx.wait()
    sizes = [int(g) for g in got if g != "4"]
    assert sizes == [1 * MiB, 3], "both 5 MiB messages are dropped, the 1 MiB one delivered"


OPENER = """
import sys, time
from nanowire_core.bus import open_session
kwargs = {"config_file": sys.argv[2]} if len(sys.argv) > 2 else {}
with open_session(connect=[sys.argv[1]], **kwargs):
    print("open", flush=True)
    time.sleep(120)
"""


@pytest.mark.parametrize("with_file", [False, True], ids=["connect", "config-file-without-listen"])
def test_a_session_listens_on_loopback_only(tmp_path, with_file):
    args = [loopback_endpoint(free_port())]
    if with_file:
        conf = tmp_path / "peer.json5"
        conf.write_text('{ mode: "peer" }\n')
        args.append(str(conf))
    proc = subprocess.Popen([sys.executable, "-c", OPENER, *args], stdout=subprocess.PIPE, text=True, env=ENV)
    try:
        assert _lines(proc).get(timeout=60) == "open"
        listening = [c.laddr for c in psutil.Process(proc.pid).net_connections(kind="inet")
                     if c.status == psutil.CONN_LISTEN]  # fmt: skip
    finally:
        proc.kill()
        proc.wait()
    assert listening, "a peer listens (other peers may connect to it over loopback)"
    assert all(addr.ip in ("127.0.0.1", "::1") for addr in listening), listening
