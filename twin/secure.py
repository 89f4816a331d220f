"""Secure mode: credentials and access control for the bus, with Zenoh's own mechanisms only.

``twin secure init DIR`` writes, readable by their owner only (into a DIR without credentials, or
with ``--force`` replacing all of an older init's files: new passwords lock out every old file):

- ``users.txt``: one ``user:password`` per line (random passwords), read by the twin alone;
- ``twin.json5``: the twin listens, checks every peer's user and password
  (``transport/auth/usrpwd``) and enforces access-control rules on its ingress and egress:
  user ``<name>`` may put only on ``command/<name>`` and ``diagnostics/<name>`` and hold only the
  token ``alive/controller/<name>``; only operators may query ``control/select``; everyone with
  credentials may read states, events and summary and query ``scenario`` and ``control``;
- ``controller-<name>.json5``, ``operator-<name>.json5``, ``observer-<name>.json5``: connect
  with their user and password, accept no connections (no listen endpoint, no gossip), take
  states, events, tokens and replies only from the twin (by the twin's Zenoh id over TCP, by its
  certificate's common name with ``--tls``) and say only what their role may: a controller its
  own keys, an operator selections, an observer nothing but queries of status and scenario;
- with ``--device NAME`` the listening process is that device (``device-<NAME>.json5``, key space
  ``nanowire/<NAME>``) in place of the twin, with the twin's rules and the applied command among
  what it puts; ``shadow-<name>.json5`` (``--shadow NAME``): a shadow that reads what the device
  says and itself says things only under its own ``nanowire/<name>``.

Zenoh's user/password check proves the connecting peer to the listening one, not the reverse:
over plain TCP a controller trusts the twin's id, which a peer holding a controller's password
could claim while the twin is down. For links between machines use ``--tls``: every role then
gets a certificate from a CA made here (only the twin's may serve), links are mutual TLS, and
every client binds the twin to its certificate.

A put the rules deny is dropped by Zenoh without a trace the twin could count: zenoh-python is
built without Zenoh's ``stats`` feature (its admin space's metrics hold the build's version alone,
where the feature would count drops by reason, access control among them), and Zenoh logs a
denial at TRACE level only, which would mean every message of the run logged through Python.
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path

from nanowire_core.bus import DEFAULT_TWIN_ID, Keys, new_zid
from nanowire_core.messages import check_name

USERS_FILE = "users.txt"
TWIN_USER = "twin"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
TLS_DIR = "tls"
ROLE_PATTERNS = ("twin.json5", "device-*.json5", "controller-*.json5", "operator-*.json5", "observer-*.json5",
                 "shadow-*.json5")


class SecureError(ValueError):
    """A secure directory that cannot be used; the message says why and how to fix it."""


def write_private(path: Path, data: str | bytes) -> None:
    """Write a file readable by its owner only, replacing what was there (never through a link)."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)


def credentials_in(directory: Path | str) -> list[Path]:
    """The files an init wrote into directory: users, role configurations, certificates and keys."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = [directory / USERS_FILE] if (directory / USERS_FILE).is_file() else []
    for pattern in ROLE_PATTERNS:
        found += sorted(p for p in directory.glob(pattern) if p.is_file())
    tls = directory / TLS_DIR
    if tls.is_dir():
        found += sorted(p for p in tls.iterdir() if p.is_file() and p.suffix in (".pem", ".key"))
    return found


def _clear_credentials(directory: Path, force: bool) -> None:
    """A new init makes new passwords: every file of an older one would lock its holder out, so a
    folder with credentials is replaced whole (force) or not at all."""
    old = credentials_in(directory)
    if not old:
        return
    if not force:
        names = ", ".join(str(p.relative_to(directory)) for p in old[:6]) + (", ..." if len(old) > 6 else "")
        raise SecureError(f"{directory} already holds credentials ({names}); new ones would lock out every "
                          "process that uses these files. Choose another DIR, or pass --force to replace them "
                          "(the older role files are removed)")  # fmt: skip
    for path in old:
        path.unlink()
    tls = directory / TLS_DIR
    if tls.is_dir() and not any(tls.iterdir()):
        tls.rmdir()


def _rule(rid: str, flows: list[str], messages: list[str], keys: list[str]) -> dict:
    return {"id": rid, "flows": flows, "permission": "allow", "messages": messages, "key_exprs": keys}


def _published(k: Keys, followed: bool) -> list[str]:
    """What the twin (or device) puts; the applied command too when a device or a shadow is in the init."""
    return [k.state, k.events, k.summary, *([k.command] if followed else [])]


def twin_acl(k: Keys, controllers: list[str], operators: list[str], readers: list[str],
             shadows: list[str] = (), followed: bool = False) -> dict:  # fmt: skip
    """The twin's (or a device's) rules: an allow-list by username, everything else denied. A
    shadow reads what everyone reads and says things only under its own ``nanowire/<shadow>``."""
    p = k.prefix
    said = _published(k, followed)
    rules = [
        # what the twin itself says: each kind of message on its own keys only
        _rule("twin_puts", ["egress"], ["put"], said),
        _rule("twin_answers", ["egress"], ["declare_queryable", "reply"], [k.scenario, k.control, k.select]),
        _rule("twin_listens", ["egress"], ["declare_subscriber"], [k.commands, k.all_diagnostics]),
        _rule("twin_token", ["egress"], ["liveliness_token"], [k.alive_twin]),
        _rule("twin_watches", ["egress"], ["declare_liveliness_subscriber"], [k.alive_controllers]),
        _rule("read", ["ingress"], ["declare_subscriber"], said),
        _rule("presence", ["ingress"], ["declare_liveliness_subscriber", "liveliness_query"], [f"{p}/alive/**"]),
        _rule("ask", ["ingress"], ["query"], [k.scenario, k.control]),
        _rule("select", ["ingress"], ["query"], [k.select]),
    ]
    subjects = [{"id": "everyone", "usernames": sorted(set(controllers + operators + readers + list(shadows)))}]
    twin_out = ["twin_puts", "twin_answers", "twin_listens", "twin_token", "twin_watches"]
    policies = [{"id": "everyone", "rules": [*twin_out, "read", "presence", "ask"], "subjects": ["everyone"]}]
    if operators:
        subjects.append({"id": "operators", "usernames": sorted(operators)})
        policies.append({"id": "operators", "rules": ["select"], "subjects": ["operators"]})
    for i, name in enumerate(controllers):
        rules.append(_rule(f"controller{i}", ["ingress"], ["put"], [k.command_for(name), k.diagnostics(name)]))
        rules.append(_rule(f"token{i}", ["ingress"], ["liveliness_token"], [k.alive_controller(name)]))
        subjects.append({"id": f"controller{i}", "usernames": [name]})
        policies.append({"id": f"controller{i}", "rules": [f"controller{i}", f"token{i}"], "subjects": [f"controller{i}"]})
    for i, name in enumerate(shadows):
        own = f"{Keys(name).prefix}/**"
        rules.append(_rule(f"shadow{i}", ["ingress"], ["put", "liveliness_token"], [own]))
        subjects.append({"id": f"shadow{i}", "usernames": [name]})
        policies.append({"id": f"shadow{i}", "rules": [f"shadow{i}"], "subjects": [f"shadow{i}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def client_acl(k: Keys, twin_subject: dict, name: str | None = None, may_select: bool = False,
               followed: bool = False, shadow: str | None = None) -> dict:  # fmt: skip
    """The rules of a process that connects to the twin: it hears only the twin, and says only
    what its role allows (a controller its own keys, an operator selections too, a shadow
    anything under its own ``nanowire/<shadow>``)."""
    ask = [k.scenario, k.control, *([k.select] if may_select else [])]
    heard = _published(k, followed)
    rules = [
        _rule("from_twin", ["ingress"], ["put"], heard),
        _rule("twin_token", ["ingress"], ["liveliness_token"], [k.alive_twin]),
        _rule("twin_replies", ["ingress"], ["reply"], ask),
        _rule("twin_subscribes", ["ingress"], ["declare_subscriber"], [k.commands, k.all_diagnostics]),
        _rule("twin_answers", ["ingress"], ["declare_queryable"], [k.scenario, k.control, k.select]),
        _rule("twin_watches", ["ingress"], ["declare_liveliness_subscriber"], [k.alive_controllers]),
        _rule("listen", ["egress"], ["declare_subscriber"], heard),
        _rule("watch", ["egress"], ["declare_liveliness_subscriber", "liveliness_query"], [f"{k.prefix}/alive/**"]),
        _rule("ask", ["egress"], ["query"], ask),
    ]
    if name is not None:
        rules += [
            _rule("say", ["egress"], ["put"], [k.command_for(name), k.diagnostics(name)]),
            _rule("token", ["egress"], ["liveliness_token"], [k.alive_controller(name)]),
        ]
    if shadow is not None:
        rules.append(_rule("say_own", ["egress"], ["put", "liveliness_token"], [f"{Keys(shadow).prefix}/**"]))
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": "twin", **twin_subject}],
        "policies": [{"id": "twin", "rules": [r["id"] for r in rules], "subjects": ["twin"]}],
    }


def _client(user: str, password: str, endpoint: str, tls: dict | None, acl: dict | None = None) -> dict:
    conf = {
        "mode": "peer",
        "connect": {"endpoints": [endpoint]},
        "listen": {"endpoints": []},  # a client accepts no connections: nobody can pose as the twin to it
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": user, "password": password}}},
    }
    if tls:
        conf["transport"]["link"] = {"tls": tls}
    if acl:
        conf["access_control"] = acl
    return conf


def _tls_files(directory: Path, role: str) -> dict:
    d = directory / TLS_DIR
    return {
        "root_ca_certificate": str(d / "ca.pem"),
        "listen_private_key": str(d / f"{role}.key"),
        "listen_certificate": str(d / f"{role}.pem"),
        "connect_private_key": str(d / f"{role}.key"),
        "connect_certificate": str(d / f"{role}.pem"),
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }


def init(
    directory: Path | str,
    controllers: list[str],
    operators: list[str] = (),
    observers: list[str] = ("observer",),
    *,
    twin_id: str = DEFAULT_TWIN_ID,
    listen: str | None = None,
    connect: str | None = None,
    tls: bool = False,
    hosts: list[str] = ("127.0.0.1", "localhost"),
    force: bool = False,
    device: str | None = None,
    shadows: list[str] = (),
) -> list[Path]:
    """Write credentials and one Zenoh configuration per role into directory; returns the files.
    A directory that holds credentials already is refused, or with force emptied of them first.
    With ``device`` the process that listens is that device (``device-<name>.json5``, the key
    space ``nanowire/<device>``) instead of the twin; ``shadows`` follow it (``shadow-<name>.json5``)."""
    directory = Path(directory)
    names = [*controllers, *operators, *observers, *shadows]
    if not controllers:
        raise SecureError("name at least one controller (--controller NAME)")
    for name in names + ([device] if device is not None else []):
        reason = check_name(name)
        if reason:
            raise SecureError(reason)
    server = device or TWIN_USER  # the listening role's user, and its certificate's common name
    if len(set(names)) != len(names) or TWIN_USER in names or server in names:
        raise SecureError(f"every role needs its own name, and {TWIN_USER!r} is the twin's")
    scheme = "tls" if tls else "tcp"
    listen = listen or DEFAULT_ENDPOINT.replace("tcp/", f"{scheme}/")
    connect = connect or listen.replace("0.0.0.0", "127.0.0.1")
    for ep in (listen, connect):
        if not ep.startswith(f"{scheme}/"):
            raise SecureError(f"endpoint {ep!r} must start with {scheme}/ {'(with --tls)' if tls else ''}".strip())
    _clear_credentials(directory, force)
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    directory = directory.resolve()
    if tls:
        from twin.tls import write_certificates

        write_certificates(directory / TLS_DIR, [server, *names], hosts, server=server)
    passwords = {n: secrets.token_urlsafe(24) for n in [server, *names]}
    k = Keys(device or twin_id)
    followed = device is not None or bool(shadows)  # the applied command is on the bus
    twin_zid = new_zid()
    written = []

    def write(name: str, conf: dict) -> None:
        path = directory / name
        write_private(path, json.dumps(conf, indent=2) + "\n")
        written.append(path)

    users = directory / USERS_FILE
    write_private(users, "".join(f"{u}:{p}\n" for u, p in passwords.items()))
    written.append(users)
    twin_conf = {
        "id": twin_zid,
        "mode": "peer",
        "listen": {"endpoints": [listen]},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": server, "password": passwords[server],
                                          "dictionary_file": str(users)}}},  # fmt: skip
        "access_control": twin_acl(k, list(controllers), list(operators), list(observers), list(shadows), followed),
    }
    if tls:
        twin_conf["transport"]["link"] = {"tls": _tls_files(directory, server)}
    write(f"device-{device}.json5" if device else "twin.json5", twin_conf)
    twin_subject = {"cert_common_names": [server]} if tls else {"zids": [twin_zid]}

    def tls_of(role: str) -> dict | None:
        return _tls_files(directory, role) if tls else None

    for name in controllers:
        acl = client_acl(k, twin_subject, name=name, followed=followed)
        write(f"controller-{name}.json5", _client(name, passwords[name], connect, tls_of(name), acl))
    for role, group in (("operator", operators), ("observer", observers), ("shadow", shadows)):
        for name in group:
            acl = client_acl(k, twin_subject, may_select=role == "operator", followed=followed,
                             shadow=name if role == "shadow" else None)  # fmt: skip
            write(f"{role}-{name}.json5", _client(name, passwords[name], connect, tls_of(name), acl))
    return written


def config_file(directory: Path | str, kind: str, name: str | None = None) -> Path:
    """The configuration of a role in a secure directory, with advice when it is not there."""
    directory = Path(directory)
    if not directory.is_dir():
        raise SecureError(f"{directory}: no such directory; create it with 'twin secure init {directory} "
                          f"--controller NAME'")  # fmt: skip
    if kind == "twin":
        path = directory / "twin.json5"
    elif name is not None:
        path = directory / f"{kind}-{name}.json5"
    else:
        found = sorted(directory.glob(f"{kind}-*.json5"))
        if len(found) != 1:
            have = ", ".join(p.stem for p in sorted(directory.glob("*-*.json5"))) or "none"
            raise SecureError(f"{directory}: {'no' if not found else 'more than one'} {kind} configuration "
                              f"(have: {have}); name one with --as NAME")  # fmt: skip
        path = found[0]
    if not path.is_file():
        hint = f"--{kind} {name}" if kind != "twin" else "--controller NAME"
        raise SecureError(f"{path}: no such file; add the role with 'twin secure init {directory} {hint} ...'")
    return path
