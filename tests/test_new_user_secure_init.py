"""`twin secure init` on a folder that already holds credentials: refused unless --force, and with
--force no role file of the older init is left behind with a password that no longer works."""

from __future__ import annotations

import subprocess

from busutil import ENV, cli


def _init(directory, *args):
    return subprocess.run(cli("secure", "init", str(directory), *args), capture_output=True, text=True, env=ENV,
                          timeout=60)  # fmt: skip


def _users(directory) -> dict:
    return dict(line.split(":", 1) for line in (directory / "users.txt").read_text().split())


def test_a_folder_with_credentials_is_refused_and_left_as_it_was(tmp_path):
    d = tmp_path / "secure"
    first = _init(d, "--controller", "mpc", "--operator", "alice")
    assert first.returncode == 0, first.stderr
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    again = _init(d, "--controller", "mpc")
    assert again.returncode == 2, again.stdout
    assert "already holds credentials" in again.stderr and "--force" in again.stderr
    assert "Traceback" not in again.stderr
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before, "nothing was changed"


def test_force_replaces_them_and_removes_the_older_role_files(tmp_path):
    d = tmp_path / "secure"
    assert _init(d, "--controller", "mpc", "--operator", "alice", "--tls").returncode == 0
    (d / "notes.txt").write_text("mine")
    old = _users(d)
    res = _init(d, "--controller", "mpc", "--force")
    assert res.returncode == 0, res.stderr
    names = sorted(p.name for p in d.iterdir())
    assert names == ["controller-mpc.json5", "notes.txt", "observer-observer.json5", "twin.json5", "users.txt"]
    assert "operator-alice.json5" in res.stdout and "removed" in res.stdout
    new = _users(d)
    assert sorted(new) == ["mpc", "observer", "twin"]
    assert new["mpc"] != old["mpc"], "new passwords"


def test_an_empty_folder_is_used_as_before(tmp_path):
    d = tmp_path / "empty"
    d.mkdir()
    res = _init(d, "--controller", "zero")
    assert res.returncode == 0, res.stderr
    assert "replaced" not in res.stdout
