"""MCAP recording: schemas, metadata, attachments, crash safety, recovery, info."""

from __future__ import annotations

import datetime
import hashlib
import json
import math
import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import jsonschema
from nanowire_core.messages import bounded_payload
import pytest
from mcap.reader import make_reader

from twin.recording import (
    ATTACHMENT_MEDIA_TYPE_FMU,
    SCHEMA_NAMES,
    SCHEMAS,
    Recorder,
    default_path,
    format_info,
    info,
    read_recording,
    recover,
    schema_key,
)

REPO = Path(__file__).resolve().parents[1]
T = "nanowire/twin0"
SCENARIO = {"name": "rec-test", "device": {"rows": 2, "cols": 2}, "run": {"dt_s": 0.1},
            "controller": {"name": "mpc", "horizon": 5}, "wires": [{"x_um": 1.5}]}


def state(k: int, n: int = 2) -> dict:
    return {"step": k, "t_s": 0.1 * k, "x_m": [1e-6 * k] * n, "y_m": [2e-6] * n,
            "theta_rad": [0.25] * n, "field_V_per_m": [[1.0, -2.0]] * n}


def command(k: int, controller: str = "mpc") -> dict:
    return {"controller": controller, "step": k, "u_V": [0.5, -0.5, 1.0, 0.0], "ac_scale": 1.0}


def one_of_each() -> list[tuple[str, dict]]:
    """A small run touching every topic of the key space, plus two outside it."""
    return [
        (f"{T}/events", {"kind": "start", "step": 0, "t_s": 0.0, "detail": {"controller": "mpc"}}),
        (f"{T}/state", state(0)),
        (f"{T}/command", command(0)),
        (f"{T}/diagnostics/mpc", {"controller": "mpc", "step": 0, "solve_time_s": 0.012,
                                  "cost": 3.5, "status": "Solve_Succeeded"}),
        (f"{T}/command/rejected", {"reason": "wrong length", "received": bounded_payload(b'{"u_V": [1, 2]}'),
                                   "key": f"{T}/command/zero", "controller": "zero", "step": 0}),
        (f"{T}/state", state(1)),
        (f"{T}/events", {"kind": "switch", "step": 1, "t_s": 0.1,
                         "detail": {"from": "mpc", "to": "zero"}}),
        (f"{T}/command", command(1, "zero")),
        (f"{T}/diagnostics/zero", {"controller": "zero", "step": 1, "solve_time_s": 1e-6,
                                   "cost": None, "status": "ok"}),
        (f"{T}/state", state(2)),
        (f"{T}/events", {"kind": "finish", "step": 2, "t_s": 0.2, "detail": {}}),
        (f"{T}/summary", {"scenario": "rec-test", "controller": "zero", "steps": 2,
                          "success": True, "final_error_um": [1.0, 2.5],
                          "max_final_error_um": 2.5, "sim_time_s": 0.2, "wall_s": 0.05,
                          "solve_ms": {"median": 0.5, "p95": 11.0, "max": 12.0}}),
        (f"{T}/custom/thing", {"anything": [1, "two"]}),
        ("elsewhere/topic", {"x": 1}),
    ]


def write_run(path: Path, fmu: Path | None = None, **kw) -> list[tuple[str, dict]]:
    msgs = one_of_each()
    with Recorder(path, SCENARIO, metadata={"host": "bench", "twin": "twin0"}, fmu_path=fmu,
                  **kw) as rec:
        for i, (topic, m) in enumerate(msgs):
            rec.write(topic, m, log_time_ns=1_000_000_000 + i * 1_000_000)
    return msgs


@pytest.fixture
def fmu(tmp_path: Path) -> Path:
    p = tmp_path / "plant.fmu"
    p.write_bytes(b"PK\x03\x04" + bytes(range(256)) * 8)
    return p


def test_schema_key_from_topic():
    assert schema_key("nanowire/twin0/state") == "state"
    assert schema_key("nanowire/twin7/command") == "command"
    assert schema_key("nanowire/twin0/command/rejected") == "command/rejected"
    assert schema_key("nanowire/twin0/diagnostics/mpc") == "diagnostics"
    assert schema_key("nanowire/twin0/diagnostics") == "diagnostics"
    assert schema_key("nanowire/twin0/summary") == "summary"
    assert schema_key("nanowire/twin0/alive/twin") is None
    assert schema_key("other/twin0/state") is None


@pytest.mark.parametrize("key", sorted(SCHEMAS))
def test_schemas_are_valid_json_schemas(key):
    jsonschema.Draft202012Validator.check_schema(SCHEMAS[key])
    json.dumps(SCHEMAS[key], allow_nan=False)


def test_schemas_reject_malformed_messages():
    v = jsonschema.Draft202012Validator(SCHEMAS["state"])
    assert v.is_valid(state(3))
    assert not v.is_valid({**state(3), "step": "3"})
    assert not v.is_valid({**state(3), "field_V_per_m": [[1.0, 2.0, 3.0]]})
    assert not v.is_valid({k: v_ for k, v_ in state(3).items() if k != "theta_rad"})
    assert not jsonschema.Draft202012Validator(SCHEMAS["command"]).is_valid(
        {**command(0), "u_V": ["1"]})


def test_round_trip_all_topics(tmp_path):
    path = tmp_path / "run.mcap"
    msgs = write_run(path)
    assert path.exists() and not Path(str(path) + ".part").exists()

    rec = read_recording(path)
    assert rec.complete
    expected: dict[str, list[dict]] = {}
    for topic, m in msgs:
        expected.setdefault(topic, []).append(m)
    assert {t: [m for _, m in ms] for t, ms in rec.messages.items()} == expected
    assert rec.topics() == {t: len(ms) for t, ms in expected.items()}
    assert [s["step"] for s in rec.states()] == [0, 1, 2]
    assert [e["kind"] for e in rec.events()] == ["start", "switch", "finish"]
    assert [c["controller"] for c in rec.commands()] == ["mpc", "zero"]
    assert [d["controller"] for d in rec.diagnostics()] == ["mpc", "zero"]
    assert rec.summary == msgs[-3][1]
    assert rec.duration_s == pytest.approx((len(msgs) - 1) * 1e-3)
    assert rec.schema_names[f"{T}/state"] == SCHEMA_NAMES["state"]

    # the same file through mcap's own (seeking) reader
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == len(msgs)
        seen = []
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            assert channel.message_encoding == "json"
            assert schema is not None and schema.encoding == "jsonschema"
            js = json.loads(schema.data)
            key = schema_key(channel.topic)
            assert js == (SCHEMAS[key] if key else {})
            decoded = json.loads(message.data.decode("utf-8"))
            jsonschema.validate(decoded, js, cls=jsonschema.Draft202012Validator)
            seen.append((channel.topic, decoded))
    assert seen == msgs
    # one schema record per message type, shared by both diagnostics channels
    names = sorted(s.name for s in summary.schemas.values())
    assert names == sorted(set(names))
    assert len(summary.channels) == len(expected)


def test_metadata_and_fmu_attachment(tmp_path, fmu):
    path = tmp_path / "run.mcap"
    write_run(path, fmu=fmu)
    rec = read_recording(path)
    assert rec.scenario == SCENARIO
    assert rec.run == {"host": "bench", "twin": "twin0"}
    assert set(rec.versions) == {"python", "numpy", "fmpy", "casadi", "eclipse-zenoh", "mcap",
                                 "nanowire-twin"}
    assert all(isinstance(v, str) and v for v in rec.versions.values())
    assert rec.attachments == {"plant.fmu": fmu.read_bytes()}

    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        atts = list(reader.iter_attachments())
    assert json.loads(meta["scenario"]["json"]) == SCENARIO
    assert meta["versions"]["mcap"] == rec.versions["mcap"]
    assert [(a.name, a.media_type, a.data) for a in atts] == [
        ("plant.fmu", ATTACHMENT_MEDIA_TYPE_FMU, fmu.read_bytes())]


def test_scenario_object_with_to_dict(tmp_path):
    class S:
        def to_dict(self):
            return dict(SCENARIO)

    with Recorder(tmp_path / "s.mcap", S()) as rec:
        rec.write(f"{T}/state", state(0))
    assert read_recording(tmp_path / "s.mcap").scenario == SCENARIO


def test_numpy_values_are_written_as_lists(tmp_path):
    np = pytest.importorskip("numpy")
    with Recorder(tmp_path / "np.mcap", SCENARIO) as rec:
        rec.write(f"{T}/state", {**state(0), "x_m": np.array([1.0, 2.0]), "step": np.int64(0)})
    assert read_recording(tmp_path / "np.mcap").states()[0]["x_m"] == [1.0, 2.0]


def test_rejected_payloads_are_recorded_bounded(tmp_path):
    path = tmp_path / "bounded.mcap"
    huge = b'{"controller": "bad", "u_V": [' + b"1e400, " * 1_500_000 + b"NaN]}"  # about 10 MB
    odd = b"\xff{oops"
    with Recorder(path, SCENARIO) as rec:
        for raw in (huge, odd):
            rec.write(f"{T}/command/rejected", {"reason": "r", "key": f"{T}/command/bad", "controller": "bad",
                                               "step": None, "received": bounded_payload(raw)})
        with pytest.raises(ValueError, match="state"):
            rec.write(f"{T}/state", {**state(0), "x_m": [math.nan, 0.0]})
        rec.write(f"{T}/state", state(0))  # still usable after a refused message
    assert path.stat().st_size < 64 * 1024, "a 10 MB payload must not be recorded whole"
    rec = read_recording(path)
    first, second = rec.rejected()
    assert first["received"]["bytes"] == len(huge)
    assert first["received"]["sha256"] == hashlib.sha256(huge).hexdigest()
    assert first["received"]["head"] == huge[:1024].decode()
    assert second["received"]["head"] == "\\xff{oops" and second["received"]["bytes"] == len(odd) == 6
    v = jsonschema.Draft202012Validator(SCHEMAS["command/rejected"])
    assert v.is_valid(first) and v.is_valid(second)
    assert rec.topics() == {f"{T}/command/rejected": 2, f"{T}/state": 1}


def test_close_after_exception_gives_complete_file(tmp_path):
    path = tmp_path / "boom.mcap"
    with pytest.raises(RuntimeError, match="boom"):
        with Recorder(path, SCENARIO) as rec:
            for k in range(10):
                rec.write(f"{T}/state", state(k))
            raise RuntimeError("boom")
    assert path.exists() and not Path(str(path) + ".part").exists()
    with open(path, "rb") as f:
        assert make_reader(f).get_summary() is not None
    rec = read_recording(path)
    assert rec.complete and len(rec.states()) == 10
    assert rec.metadata["error"]["type"] == "RuntimeError"
    assert rec.metadata["error"]["message"] == "boom"


def test_close_is_idempotent_and_write_after_close_fails(tmp_path):
    r = Recorder(tmp_path / "c.mcap", SCENARIO)
    r.write(f"{T}/state", state(0))
    r.close()
    r.close()
    assert r.closed and not r.maybe_flush()
    with pytest.raises(RuntimeError, match="closed"):
        r.write(f"{T}/state", state(1))
    assert read_recording(tmp_path / "c.mcap").complete


def test_periodic_flush_closes_the_open_chunk(tmp_path):
    path = tmp_path / "f.mcap"
    part = Path(str(path) + ".part")
    # a chunk far larger than the data: only the timed flush can put messages on disk
    with Recorder(path, SCENARIO, chunk_size=1 << 20, flush_interval_s=0.05) as rec:
        assert part.exists() and not path.exists()
        early = read_recording(part)
        assert not early.complete and early.scenario == SCENARIO  # metadata is out at once
        rec.write(f"{T}/state", state(0))
        time.sleep(0.1)
        assert rec.maybe_flush() is True
        assert rec.maybe_flush() is False  # nothing new
        assert [s["step"] for s in read_recording(part).states()] == [0]
        rec.write(f"{T}/state", state(1))
        time.sleep(0.1)
        rec.write(f"{T}/state", state(2))  # the check in write() flushes both
        assert [s["step"] for s in read_recording(part).states()] == [0, 1, 2]
    assert read_recording(path).complete


def test_writes_from_several_threads(tmp_path):
    path = tmp_path / "threads.mcap"
    n_threads, n = 4, 300
    with Recorder(path, SCENARIO, chunk_size=4096, flush_interval_s=0.01) as rec:
        def worker(i: int) -> None:
            for k in range(n):
                rec.write(f"{T}/diagnostics/c{i}", {"controller": f"c{i}", "step": k,
                                                     "solve_time_s": 0.0, "cost": None,
                                                     "status": "ok"})
                rec.write(f"{T}/events", {"kind": f"w{i}", "step": k, "t_s": 0.0, "detail": {}})
                if k % 50 == 0:
                    rec.maybe_flush()

        threads = [threading.Thread(target=worker, args=(i,)) for i in range(n_threads)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert rec.counts[f"{T}/events"] == n_threads * n
    rec = read_recording(path)
    for i in range(n_threads):
        assert [m["step"] for _, m in rec.messages[f"{T}/diagnostics/c{i}"]] == list(range(n))
        assert [e["step"] for e in rec.events() if e["kind"] == f"w{i}"] == list(range(n))
    with open(path, "rb") as f:
        stats = make_reader(f, validate_crcs=True).get_summary().statistics
    assert stats.message_count == 2 * n_threads * n


def test_truncated_file_reads_a_prefix_at_every_cut(tmp_path, fmu):
    path = tmp_path / "full.mcap"
    with Recorder(path, SCENARIO, fmu_path=fmu, chunk_size=400) as rec:
        for k in range(60):
            rec.write(f"{T}/state", state(k))
            if k % 7 == 0:
                rec.write(f"{T}/events", {"kind": "tick", "step": k, "t_s": 0.1 * k,
                                          "detail": {}})
    data = path.read_bytes()
    full = read_recording(path)
    steps_full = [s["step"] for s in full.states()]
    cut = tmp_path / "cut.mcap.part"
    seen_lengths = set()
    for n in range(8, len(data), 11):
        cut.write_bytes(data[:n])
        rec = read_recording(cut)
        assert not rec.complete
        steps = [s["step"] for s in rec.states()]
        assert steps == steps_full[: len(steps)]
        seen_lengths.add(len(steps))
        if rec.attachments:
            assert rec.attachments == full.attachments
    assert 0 in seen_lengths and len(seen_lengths) > 5
    cut.write_bytes(data[:5])
    with pytest.raises(ValueError, match="not an MCAP"):
        read_recording(cut)


def test_recover_truncated_file(tmp_path, fmu):
    path = tmp_path / "full.mcap"
    msgs = write_run(path, fmu=fmu, chunk_size=256)
    data = path.read_bytes()
    part = tmp_path / "crashed.mcap.part"
    part.write_bytes(data[: int(len(data) * 0.8)])
    before = read_recording(part)
    assert not before.complete and 0 < sum(before.topics().values()) <= len(msgs)

    out = recover(part)
    assert out == tmp_path / "crashed.mcap"
    after = read_recording(out)
    assert after.complete
    assert after.messages == before.messages
    assert after.scenario == SCENARIO and after.run == before.run
    assert after.versions == before.versions
    assert after.attachments == {"plant.fmu": fmu.read_bytes()}
    assert after.metadata["recovered"]["from"] == part.name
    with open(out, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_summary() is not None
        topics = {c.topic: json.loads(reader.get_summary().schemas[c.schema_id].data)
                  for c in reader.get_summary().channels.values()}
    for topic, schema in topics.items():
        assert schema == before.schemas[topic]
    with pytest.raises(FileExistsError):
        recover(part)
    assert recover(part, tmp_path / "elsewhere.mcap") == tmp_path / "elsewhere.mcap"
    assert recover(path) == tmp_path / "full.recovered.mcap"  # a complete input copies as is
    assert read_recording(tmp_path / "full.recovered.mcap").messages == \
        read_recording(path).messages


def test_after_any_write_every_message_an_interval_older_is_on_disk(tmp_path, monkeypatch):
    """What bounds a crash's loss to the last flush interval: once a write at time t returns, every
    message written at t - flush_interval_s or before is on disk, however irregular the writes. The
    recorder's clock is the test's (exact binary fractions of a second), so no load can blur it."""
    import types

    import numpy as np

    from twin.recording import writer

    now = [0.0]
    monkeypatch.setattr(writer, "time", types.SimpleNamespace(monotonic=lambda: now[0], time_ns=time.time_ns))
    path = tmp_path / "clocked.mcap"
    part = Path(str(path) + ".part")
    interval = 1.0
    # 4 ms to 0.25 s between writes, and twice a pause longer than the interval
    gaps = np.random.default_rng(7).integers(1, 64, size=120) / 256.0
    gaps[[40, 80]] = 1.5
    written: list[float] = []
    short_of_all = 0
    # a chunk far larger than the data: only the timed flush puts messages on disk
    with Recorder(path, SCENARIO, chunk_size=1 << 26, flush_interval_s=interval) as rec:
        for k, gap in enumerate(gaps):
            now[0] += float(gap)
            rec.write(f"{T}/state", state(k))
            written.append(now[0])
            on_disk = [s["step"] for s in read_recording(part).states()]
            assert on_disk == list(range(len(on_disk))), k
            due = sum(t <= now[0] - interval for t in written)
            assert len(on_disk) >= due, (k, now[0], len(on_disk), due)
            short_of_all += len(on_disk) < len(written)
    assert short_of_all > len(gaps) // 2, "the newest messages wait for the interval: the chunk is not flushed per write"
    assert [s["step"] for s in read_recording(path).states()] == list(range(len(gaps)))


CHILD = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from twin.recording import Recorder
    path, log, fmu, first = Path(sys.argv[1]), open(sys.argv[2], "w"), Path(sys.argv[3]), int(sys.argv[4])
    scenario = {"name": "killed", "controller": {"name": "mpc"}}
    # chunks far larger than all the states a test waits for: only the timed flush puts them on disk
    rec = Recorder(path, scenario, metadata={"child": "yes"}, fmu_path=fmu, chunk_size=1 << 26)
    rec.write("nanowire/twin0/events", {"kind": "start", "step": 0, "t_s": 0.0, "detail": {}})

    def write(k):
        rec.write("nanowire/twin0/state", {"step": k, "t_s": 0.005 * k, "x_m": [0.0, 1e-6],
                  "y_m": [0.0, 0.0], "theta_rad": [0.0, 0.1],
                  "field_V_per_m": [[0.0, 0.0], [1.0, 1.0]]})

    for k in range(first):
        write(k)
        time.sleep(0.005)
    rec.flush()
    # a sleep lasts at least this long at any load: the next write finds the interval passed since
    # the last flush, and must put itself on disk
    time.sleep(1.5 * rec.flush_interval_s)
    write(first)
    log.write(f"written {first}\\n")
    log.flush()
    k = first + 1
    while True:  # written on at 200 Hz until killed, a chunk open most of the time
        write(k)
        k += 1
        time.sleep(0.005)
""")


def _steps_on_disk(part: Path) -> list[int]:
    try:
        return [s["step"] for s in read_recording(part).states()]
    except Exception:  # the file may be empty or in the middle of its first chunk
        return []


def test_sigkill_loses_at_most_the_last_interval(tmp_path, fmu):
    """Once a write finds the flush interval passed, every state before it is on disk; a process
    killed outright while writing leaves a readable .part holding all that was on disk, and recover()
    makes it a complete file. The child writes at 200 Hz, flushes, pauses longer than the interval,
    writes one state and says so, and writes on until the test has seen a later timed flush and kills it.
    How many seconds a kill loses is bench/recording_flush.py's to measure."""
    path = tmp_path / "killed.mcap"
    part = Path(str(path) + ".part")
    log = tmp_path / "steps.log"
    first = 300
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(REPO)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path), str(log), str(fmu), str(first)],
                             env=env, stderr=subprocess.PIPE)
    try:
        # bounds only a child that never writes or never flushes can reach (a flush is due every second)
        deadline = time.monotonic() + 120
        while not (log.exists() and log.read_text().strip() == f"written {first}"):
            assert child.poll() is None, child.stderr.read().decode()
            assert time.monotonic() < deadline, f"the child did not write its first {first} states within 120 s"
            time.sleep(0.05)
        # the write after the pause has returned: it is on disk, with everything before it
        steps = _steps_on_disk(part)
        assert steps[: first + 1] == list(range(first + 1)), f"on disk: {len(steps)} of the first {first + 1} states"
        deadline = time.monotonic() + 60
        while (seen := _steps_on_disk(part))[-1] <= first:
            assert child.poll() is None, child.stderr.read().decode()
            assert time.monotonic() < deadline, f"no timed flush beyond step {first} within 60 s"
            time.sleep(0.05)
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        child.stderr.close()
    assert child.returncode == -signal.SIGKILL

    assert not path.exists() and part.exists()
    rec = read_recording(part)
    assert not rec.complete
    steps = [s["step"] for s in rec.states()]
    assert steps == list(range(len(steps)))  # consecutive from 0
    assert len(steps) >= len(seen) > first + 1, (len(steps), len(seen))  # what was on disk stays there
    assert rec.scenario["name"] == "killed" and rec.run == {"child": "yes"}
    assert rec.attachments == {"plant.fmu": fmu.read_bytes()}
    assert [e["kind"] for e in rec.events()] == ["start"]

    out = recover(part)
    assert out == path
    with open(out, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None
        assert summary.statistics.message_count == len(steps) + 1
    with open(out, "rb") as f:
        decoded = [json.loads(m.data) for _, c, m in make_reader(f).iter_messages(
            topics=["nanowire/twin0/state"], log_time_order=False)]
    assert decoded == rec.states()
    assert read_recording(out).messages == rec.messages


def test_info_counts_and_text(tmp_path, fmu):
    path = tmp_path / "run.mcap"
    msgs = write_run(path, fmu=fmu)
    d = info(path)
    json.dumps(d, allow_nan=False)  # JSON-ready
    counts: dict[str, int] = {}
    for topic, _ in msgs:
        counts[topic] = counts.get(topic, 0) + 1
    assert d["topics"] == counts
    assert d["messages"] == len(msgs)
    assert d["complete"] is True
    assert d["scenario"] == "rec-test"
    assert d["controllers"] == ["mpc", "zero"]
    assert d["events"] == [{"kind": "start", "step": 0}, {"kind": "switch", "step": 1},
                           {"kind": "finish", "step": 2}]
    assert d["summary"]["max_final_error_um"] == 2.5
    assert d["duration_s"] == pytest.approx((len(msgs) - 1) * 1e-3)
    assert d["start_time"] == "1970-01-01T00:00:01.000000000Z"
    assert d["attachments"] == {"plant.fmu": fmu.stat().st_size}
    text = format_info(d)
    assert "Complete:" in text and "rec-test" in text and "mpc, zero" in text
    for topic, n in counts.items():
        assert re.search(rf"{re.escape(topic)}\s+\| Count:\s+{n} \|", text)
    assert "step 1: switch" in text and "plant.fmu" in text

    part = tmp_path / "cut.mcap.part"
    part.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    d2 = info(part)
    assert d2["complete"] is False
    assert sum(d2["topics"].values()) == d2["messages"] <= len(msgs)
    assert "truncated" in format_info(d2)


def test_default_path(tmp_path):
    p = default_path("paper-mpc-4", tmp_path)
    assert p.parent == tmp_path
    assert re.fullmatch(r"paper-mpc-4-\d{8}T\d{6}Z\.mcap", p.name)
    assert default_path("x").parent == Path("recordings")

    when = datetime.datetime(2025, 3, 4, 5, 6, 7, tzinfo=datetime.timezone.utc)
    p0 = default_path("one-wire", tmp_path, now=when)
    assert p0 == tmp_path / "one-wire-20250304T050607Z.mcap"
    p0.write_bytes(b"")
    p1 = default_path("one-wire", tmp_path, now=when)
    assert p1 == tmp_path / "one-wire-20250304T050607Z-1.mcap"
    Path(str(p1) + ".part").write_bytes(b"")  # a run in progress counts too
    assert default_path("one-wire", tmp_path, now=when).name == "one-wire-20250304T050607Z-2.mcap"
    assert default_path("a b/c", tmp_path, now=when).name == "a_b_c-20250304T050607Z.mcap"
