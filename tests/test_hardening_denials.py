"""What a process can see of the puts its access rules deny: nothing, with the Zenoh the project
uses (twin/secure.py says why). This test trips when Zenoh starts to count them, so that the
twin's status can report them."""

from __future__ import annotations

import gzip
import json
import time

import zenoh

from nanowire_core.bus import free_port, loopback_endpoint, make_config, open_session

DENY_PUTS = {"enabled": True, "default_permission": "allow",
             "rules": [{"id": "no_puts", "flows": ["ingress"], "permission": "deny", "messages": ["put"],
                        "key_exprs": ["probe/**"]}],
             "subjects": [{"id": "all", "interfaces": ["lo"]}],
             "policies": [{"id": "p", "rules": ["no_puts"], "subjects": ["all"]}]}  # fmt: skip


def test_denied_puts_leave_no_count_in_the_admin_space():
    ep = loopback_endpoint(free_port())
    conf = make_config(listen=[ep])
    conf.insert_json5("access_control", json.dumps(DENY_PUTS))
    conf.insert_json5("adminspace", '{"enabled": true, "permissions": {"read": true, "write": false}}')
    got = []
    with zenoh.open(conf) as guarded, open_session(connect=[ep]) as peer:
        guarded.declare_subscriber("**", lambda s: got.append(str(s.key_expr)))
        time.sleep(1.0)
        for _ in range(20):
            peer.put("probe/x", b"denied")
        peer.put("allowed/x", b"allowed")
        time.sleep(0.5)
        zid = str(guarded.info.zid())
        replies = [r.ok for r in guarded.get(f"@/{zid}/**", timeout=5) if r.ok is not None]
    assert got == ["allowed/x"], "the rules denied every put on probe/**, and only those"
    texts = []
    for sample in replies:
        raw = sample.payload.to_bytes()
        texts.append(gzip.decompress(raw).decode() if raw[:2] == b"\x1f\x8b" else raw.decode(errors="replace"))
    assert any("zenoh_build_info" in t for t in texts), "the admin space answers, with its metrics"
    assert not any("access-control" in t or "access_control" in t for t in texts), (
        "Zenoh now counts denied puts: report them in twin status (twin/secure.py)")
