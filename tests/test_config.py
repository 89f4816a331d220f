"""A twin built from its one typed configuration: written as JSON, read back unchanged, refused
when it holds what a configuration cannot, and served by 'twin serve --config FILE'."""

from __future__ import annotations

import subprocess

import pytest

from busutil import ENV, cli, finish, start_controller, stop_all, summary_of, wait_listening
from nanowire_core.bus import free_port, loopback_endpoint
from twin.cli import build_parser
from twin.config import TwinConfig, UsageError
from twin.recording import read_recording


def test_the_flags_of_serve_make_the_configuration_and_it_survives_its_file(tmp_path):
    args = build_parser().parse_args(["serve", "one-wire", "--controller", "zero", "--controller", "mpc", "--failover",
                                      "--max-steps", "7", "--twin-id", "t1", "--no-record", "--json"])
    config = TwinConfig.from_args(args)
    assert config.controllers == ("zero", "mpc") and config.failover and config.max_steps == 7
    assert config.twin_id == "t1" and config.no_record and config.json and config.scenario == "one-wire"
    assert TwinConfig.read(config.write(tmp_path / "c.json")) == config


def test_a_configuration_file_with_an_unknown_key_or_a_wrong_type_is_refused_with_its_path(tmp_path):
    for text, message in (('{"scenario": "one-wire", "speed": 3}', "speed"),
                          ('{"max_steps": "many"}', "max_steps"), ("{", "not a twin configuration")):
        p = tmp_path / "bad.json"
        p.write_text(text)
        with pytest.raises(UsageError, match=message) as exc:
            TwinConfig.read(p)
        assert str(p) in str(exc.value)


def test_serve_runs_the_twin_of_a_configuration_file(tmp_path):
    port = free_port()
    rec = tmp_path / "run.mcap"
    config = TwinConfig(scenario="one-wire", controllers=("zero",), max_steps=12, record=str(rec),
                        listen=(loopback_endpoint(port),), json=True)
    twin = subprocess.Popen(cli("serve", "--config", str(config.write(tmp_path / "twin.json"))),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    ctrl = None
    try:
        wait_listening(port, twin)
        ctrl = start_controller("zero", loopback_endpoint(port))
        out, err = finish(twin, timeout_s=120)
        assert twin.returncode == 0, err
    finally:
        stop_all(*[p for p in (twin, ctrl) if p is not None])
    summary = summary_of(out)
    assert summary["steps"] == 12 and summary["recording"] == str(rec)
    assert len(read_recording(rec).commands()) == 12
