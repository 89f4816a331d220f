"""Foxglove: the scene, log and errors channels, their schemas, the layout, and the live view.

The messages are checked against the project's own JSON Schemas and against Foxglove's published
ones (the npm package ``@foxglove/schemas``, installed into tests/foxglove by the CI script). The
live view is checked with a WebSocket client speaking Foxglove's protocol to real processes.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import struct
import subprocess
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from websockets.sync.client import connect

from busutil import ENV, cli, finish, start_controller, start_twin, stop_all
from nanowire_core.bus import Keys, free_port
from nanowire_core.messages import encode_command, encode_state
from nanowire_core.scenario import load_scenario
from twin.inprocess import run_in_process
from twin.layout import foxglove_layout
from twin.outputs import RunOutputs
from twin.recording import Recorder
from twin.scene import ERRORS_SCHEMA, LOG_SCHEMA, SCENE_SCHEMA, SceneBuilder, SceneChannels, log_message

ROOT = Path(__file__).resolve().parents[1]
SCHEMA_PACKAGE = Path(__file__).parent / "foxglove"
KEYS = Keys()


class Collect:
    """A sink that keeps what it is given."""

    def __init__(self) -> None:
        self.messages: list[tuple[str, dict, int]] = []

    def write_raw(self, topic, payload, log_time_ns=None, publish_time_ns=None) -> None:
        try:
            message = json.loads(payload)
        except ValueError:
            message = payload  # kept as it came: the sinks get every message, derivable or not
        self.messages.append((topic, message, log_time_ns))

    def on(self, topic: str) -> list[dict]:
        return [m for t, m, _ in self.messages if t == topic]


def _short_run(scenario, sinks, steps: int = 30) -> None:
    """Feed a real in-process run's States, commands and two events through RunOutputs."""
    out = RunOutputs(scenario, KEYS, sinks)

    def on_step(k, t_s, outputs, u) -> None:
        out.write_raw(KEYS.state, encode_state(k, t_s, outputs))
        if u is not None:
            out.write_raw(KEYS.command, encode_command("mpc", k, u))

    out.write(KEYS.events, {"kind": "switch", "step": 0, "t_s": 0.0, "detail": {"to": "mpc"}})
    run_in_process(scenario, "mpc", max_steps=steps, on_step=on_step)
    out.write(KEYS.events, {"kind": "collision", "step": steps, "t_s": 3.0, "detail": {"wires": [0, 1]}})


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("paper-mpc-4")


@pytest.fixture(scope="module")
def derived(scenario) -> Collect:
    sink = Collect()
    _short_run(scenario, [sink])
    return sink


# ---- the scene follows the run ---------------------------------------------------------------------


def _yaw(q: dict) -> float:
    return 2 * math.atan2(q["z"], q["w"])


def test_rods_sit_on_the_wires_with_their_headings(scenario):
    b = SceneBuilder(scenario)
    n = scenario.n_wires
    rng = np.random.default_rng(3)
    x, y = rng.uniform(0, 600e-6, n), rng.uniform(0, 300e-6, n)
    th = rng.uniform(-math.pi, math.pi, n)
    field = np.column_stack([np.cos(th + 1.0), np.sin(th + 1.0)]) * 5e4
    msg = b.state(x, y, th, field, step=7, t_ns=1_500_000_000)
    ents = {e["id"]: e for e in msg["entities"]}
    rods = ents["wires"]["cubes"]
    assert len(rods) == n and ents["wires"]["timestamp"] == {"sec": 1, "nsec": 500_000_000}
    for i, rod in enumerate(rods):
        p = rod["pose"]["position"]
        assert p["x"] == pytest.approx(x[i] * 1e3, abs=1e-6) and p["y"] == pytest.approx(y[i] * 1e3, abs=1e-6)
        assert math.remainder(_yaw(rod["pose"]["orientation"]) - th[i], 2 * math.pi) == pytest.approx(0, abs=1e-4)
        assert rod["size"]["x"] == pytest.approx(scenario.wires[i].length_um * 1e-3)
        arrow = ents["field"]["arrows"][i]
        assert math.remainder(_yaw(arrow["pose"]["orientation"]) - (th[i] + 1.0), 2 * math.pi) == pytest.approx(0, abs=1e-4)
    assert {"key": "step", "value": "7"} in ents["wires"]["metadata"]


def test_trails_gain_a_point_every_stride_and_fade(scenario):
    b = SceneBuilder(scenario, trail_points=6, trail_stride=3)
    n = scenario.n_wires
    sent = []
    for k in range(30):
        x = np.full(n, k * 1e-6)
        changed = b.note_trail(x, np.zeros(n), k)
        msg = b.state(x, np.zeros(n), np.zeros(n), np.zeros((n, 2)), step=k, t_ns=k, trails=changed)
        trails = [e for e in msg["entities"] if e["id"] == "trails"]
        sent.append(bool(trails))
        if trails and k >= 20:
            lines = trails[0]["lines"]
            points = [p["x"] for ln in lines[: len(lines) // n] for p in ln["points"]]
            assert min(points) == pytest.approx((k - 15) * 1e-3) and max(points) == pytest.approx(k * 1e-3)
            alphas = [ln["color"]["a"] for ln in lines[: len(lines) // n]]
            assert alphas == sorted(alphas) and alphas[0] < alphas[-1]  # older parts fainter
    assert sent == [k % 3 == 0 for k in range(30)]


def test_electrodes_take_the_colour_of_their_voltage(scenario):
    b = SceneBuilder(scenario)
    bound = scenario.device.u_bound_V
    u = np.linspace(-bound, bound, scenario.n_electrodes)
    disks = b.command(u, 0)["entities"][0]["cylinders"]
    assert disks[0]["color"]["b"] > disks[0]["color"]["r"]  # most negative: blue
    assert disks[-1]["color"]["r"] > disks[-1]["color"]["b"]  # most positive: red
    mid = b.command(np.zeros(scenario.n_electrodes), 0)["entities"][0]["cylinders"][0]["color"]
    assert (mid["r"], mid["g"], mid["b"]) == (1.0, 1.0, 1.0)  # 0 V: white
    chip = b.chip(0)
    rings = {e["id"]: e for e in chip["entities"]}["targets"]["lines"]
    tx, ty = scenario.targets_m()[0] * 1e3
    r = [math.hypot(p["x"] - tx, p["y"] - ty) for p in rings[0]["points"]]
    assert r == pytest.approx([scenario.run.tolerance_um * 1e-3] * len(r))
    assert len({e["id"] for e in chip["entities"]} & {"dc_electrodes", "ac_electrodes", "targets"}) == 3


@pytest.mark.parametrize("spacing_ms,frames", [(1, 10), (100, 200)])
def test_scene_is_drawn_at_most_at_its_rate(scenario, spacing_ms, frames):
    channels = SceneChannels(scenario, KEYS, max_rate_hz=50)
    n, m = scenario.n_wires, scenario.n_electrodes
    out = {KEYS.scene: [], KEYS.errors: []}
    for k in range(200):
        t_ns = k * spacing_ms * 1_000_000
        state = {"step": k, "t_s": k * 0.1, "x_m": [k * 1e-6] * n, "y_m": [0.0] * n, "theta_rad": [0.0] * n,
                 "field_V_per_m": [[1.0, 0.0]] * n}  # fmt: skip
        for topic, msg in [*channels.derive(KEYS.state, state, t_ns),
                           *channels.derive(KEYS.command, {"u_V": [1.0] * m}, t_ns)]:  # fmt: skip
            out[topic].append((t_ns, {e["id"] for e in msg.get("entities", [])}))
    drawn = [t for t, ids in out[KEYS.scene] if "wires" in ids]
    assert len(drawn) == frames and len(out[KEYS.errors]) == 200
    assert min(np.diff(drawn)) >= 20_000_000  # 50 Hz at most
    assert sum("dc_electrodes" in ids for _, ids in out[KEYS.scene]) >= frames  # each drawn State's command


def test_events_become_log_lines_with_levels():
    warn = log_message({"kind": "timeout", "step": 4, "t_s": 0.4, "detail": {"controller": "mpc"}}, 10)
    info = log_message({"kind": "finish", "step": 9, "t_s": 0.9, "detail": {"success": True}}, 10)
    failed = log_message({"kind": "finish", "step": 9, "t_s": 0.9, "detail": {"success": False}}, 10)
    assert (warn["level"], info["level"], failed["level"]) == (3, 2, 3)
    assert "step 4: timeout" in warn["message"] and '"mpc"' in warn["message"]


def test_malformed_messages_derive_nothing(scenario):
    out = RunOutputs(scenario, KEYS, [sink := Collect()])
    for payload in (b"not json", b"[1,2]", b'{"step": 1}', b'{"x_m": "a", "y_m": [], "theta_rad": 1}'):
        out.write_raw(KEYS.state, payload)
    out.write_raw(KEYS.command, b'{"u_V": [1e400]}')
    assert {t for t, _, _ in sink.messages} == {KEYS.state, KEYS.command}


# ---- schemas ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("topic,schema", [(KEYS.scene, SCENE_SCHEMA), (KEYS.log, LOG_SCHEMA),
                                          (KEYS.errors, ERRORS_SCHEMA)])  # fmt: skip
def test_derived_messages_fit_their_own_schemas(derived, topic, schema):
    messages = derived.on(topic)
    assert messages
    validator = jsonschema.Draft202012Validator(schema)
    for m in messages:
        validator.validate(m)


def _published_schemas() -> dict:
    """Foxglove's own JSON Schemas of SceneUpdate and Log, from its npm package."""
    if not (SCHEMA_PACKAGE / "node_modules" / "@foxglove" / "schemas").is_dir() or not shutil.which("node"):
        if os.environ.get("NANOWIRE_REQUIRE_FOXGLOVE_SCHEMAS"):
            pytest.fail("Foxglove's schemas are not installed: npm install --prefix tests/foxglove")
        pytest.skip("Foxglove's schema package is not installed (npm install --prefix tests/foxglove)")
    script = ("const s = require('@foxglove/schemas/jsonschema');"
              "process.stdout.write(JSON.stringify({scene: s.SceneUpdate, log: s.Log}));")  # fmt: skip
    out = subprocess.run(["node", "-e", script], cwd=SCHEMA_PACKAGE, capture_output=True, text=True, timeout=60,
                         check=True)  # fmt: skip
    return json.loads(out.stdout)


def test_scene_and_log_fit_foxglove_published_schemas(derived):
    schemas = _published_schemas()
    assert schemas["scene"]["title"] == SCENE_SCHEMA["title"] and schemas["log"]["title"] == LOG_SCHEMA["title"]
    scene = jsonschema.Draft202012Validator(schemas["scene"])
    log = jsonschema.Draft202012Validator(schemas["log"])
    for m in derived.on(KEYS.scene):
        scene.validate(m)
    for m in derived.on(KEYS.log):
        log.validate(m)
    # the check can fail: a message missing a field Foxglove requires is refused
    broken = json.loads(json.dumps(derived.on(KEYS.scene)[0]))
    del broken["entities"][0]["frame_locked"]
    assert not scene.is_valid(broken)


def test_recording_carries_the_scene_channels(scenario, tmp_path):
    path = tmp_path / "run.mcap"
    with Recorder(path, scenario) as rec:
        _short_run(scenario, [rec], steps=12)
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: (c.message_encoding, summary.schemas[c.schema_id]) for c in summary.channels.values()}
        counts = {summary.channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()}
    for topic, name in ((KEYS.scene, "foxglove.SceneUpdate"), (KEYS.log, "foxglove.Log"),
                        (KEYS.errors, "nanowire.PositionErrors")):  # fmt: skip
        encoding, schema = channels[topic]
        assert (encoding, schema.name, schema.encoding) == ("json", name, "jsonschema")
        assert json.loads(schema.data)["title"] == name
    assert counts[KEYS.errors] == counts[KEYS.state] == 13
    assert counts[KEYS.log] == 2


def test_the_layout_file_is_the_default_scenarios_and_uses_the_channels():
    committed = json.loads((ROOT / "foxglove" / "nanowire-twin.json").read_text())
    assert committed == json.loads(foxglove_layout(load_scenario("paper-mpc-4"))), \
        "regenerate with: twin layout -o foxglove/nanowire-twin.json --force"
    text = json.dumps(committed)
    for path in (KEYS.scene, f"{KEYS.errors}.error_um", f"{KEYS.command}.u_V", KEYS.log):
        assert f'"{path}' in text


# ---- live: a Foxglove WebSocket client against real processes -------------------------------------


class FoxgloveClient:
    """The client side of Foxglove's WebSocket protocol, as much as the tests need."""

    def __init__(self, port: int, timeout_s: float = 30.0):
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self._connection = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=5)
                self.ws = self._connection.__enter__()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        self.channels: dict[int, dict] = {}
        self.subscribed: dict[int, str] = {}

    def advertised(self, topics: set[str], timeout_s: float = 30.0) -> dict[str, dict]:
        deadline = time.monotonic() + timeout_s
        while not topics <= {c["topic"] for c in self.channels.values()}:
            self._take(deadline)
        return {c["topic"]: c for c in self.channels.values()}

    def subscribe(self, topics: set[str]) -> None:
        subs = []
        for cid, c in self.channels.items():
            if c["topic"] in topics:
                sid = len(self.subscribed) + 1
                self.subscribed[sid] = c["topic"]
                subs.append({"id": sid, "channelId": cid})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def messages(self, until, timeout_s: float = 60.0) -> list[tuple[str, int, dict]]:
        """(topic, log time, message) until until(list) is true."""
        got: list[tuple[str, int, dict]] = []
        deadline = time.monotonic() + timeout_s
        while not until(got):
            item = self._take(deadline)
            if item is not None:
                got.append(item)
        return got

    def _take(self, deadline: float):
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise AssertionError("the Foxglove server sent too little in time")
        frame = self.ws.recv(timeout=remaining)
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg.get("op") == "advertise":
                self.channels.update({c["id"]: c for c in msg["channels"]})
            return None
        assert frame[0] == 1, f"unexpected binary opcode {frame[0]}"
        sid, t_ns = struct.unpack_from("<IQ", frame, 1)
        return self.subscribed[sid], t_ns, json.loads(frame[13:])

    def __enter__(self) -> "FoxgloveClient":
        return self

    def __exit__(self, *exc) -> None:
        self._connection.__exit__(*exc)


def _scene_matches_states(got) -> int:
    """How many scene updates put the rods exactly where the State of the same step has the wires."""
    states = {m["step"]: m for t, _, m in got if t == KEYS.state}
    matched = 0
    for t, _, m in got:
        wires = [e for e in m.get("entities", []) if e["id"] == "wires"] if t == KEYS.scene else []
        if not wires:
            continue
        step = int(dict((kv["key"], kv["value"]) for kv in wires[0]["metadata"])["step"])
        if step in states:
            xs = [c["pose"]["position"]["x"] for c in wires[0]["cubes"]]
            assert xs == pytest.approx([x * 1e3 for x in states[step]["x_m"]], abs=1e-6)
            matched += 1
    return matched


def test_serve_shows_the_run_live(tmp_path):
    port = free_port()
    record = tmp_path / "live.mcap"
    twin, endpoint = start_twin("paper-mpc-4", "--foxglove", str(port), "--max-steps", "300", record=record)
    ctrl = None
    try:
        with FoxgloveClient(port) as client:
            channels = client.advertised({KEYS.scene, KEYS.state, KEYS.log, KEYS.errors})
            assert channels[KEYS.scene]["schemaName"] == "foxglove.SceneUpdate"
            assert channels[KEYS.scene]["encoding"] == "json"
            assert json.loads(channels[KEYS.scene]["schema"]) == SCENE_SCHEMA
            client.subscribe({KEYS.scene, KEYS.state, KEYS.log})
            ctrl = start_controller("mpc", endpoint)
            got = client.messages(lambda g: _scene_matches_states(g) >= 10 and any(t == KEYS.log for t, _, _ in g))
        out, err = finish(twin, 120)
        assert twin.returncode == 0, err
        assert "Foxglove live view on ws://127.0.0.1" in err
        assert json.loads(out)["steps"] == 300
    finally:
        stop_all(*(p for p in (twin, ctrl) if p is not None))
    assert any("switch" in m["message"] for t, _, m in got if t == KEYS.log)
    assert record.exists()  # the recording and the live view side by side


def test_replay_sends_an_old_recording_with_its_scene(scenario, tmp_path):
    # recorded without the scene channels, as recordings were before them: the replay derives them
    path = tmp_path / "old.mcap"
    with Recorder(path, scenario) as rec:
        _short_run(scenario, [RunOutputs(scenario, KEYS, [rec], scene=False)], steps=25)
    port = free_port()
    proc = subprocess.Popen(cli("replay", str(path), "--foxglove", str(port), "--rate", "20", "--viewer-timeout", "60"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
    try:
        with FoxgloveClient(port) as client:
            client.advertised({KEYS.scene, KEYS.state, KEYS.errors})
            client.subscribe({KEYS.scene, KEYS.state, KEYS.errors})
            got = client.messages(lambda g: sum(t == KEYS.errors for t, _, _ in g) >= 26)
            out, err = finish(proc, 60)
    finally:
        stop_all(proc)
    assert proc.returncode == 0, err
    assert "replayed" in out
    assert _scene_matches_states(got) >= 1  # at most 50 frames per second of the recording's clock
    times = [t_ns for t, t_ns, _ in got if t == KEYS.state]
    assert times == sorted(times) and times[0] > 0  # the recording's own clock
    frames = [t_ns for t, t_ns, m in got if t == KEYS.scene and any(e["id"] == "wires" for e in m["entities"])]
    assert len(frames) >= 1 and (len(frames) == 1 or min(np.diff(frames)) >= 20_000_000)


def test_replay_waits_for_a_viewer_only_so_long(scenario, tmp_path):
    path = tmp_path / "r.mcap"
    with Recorder(path, scenario) as rec:
        _short_run(scenario, [rec], steps=3)
    port = free_port()
    proc = subprocess.run(cli("replay", str(path), "--foxglove", str(port), "--viewer-timeout", "1"),
                          capture_output=True, text=True, env=ENV, timeout=60)  # fmt: skip
    assert proc.returncode == 1
    assert "no Foxglove viewer subscribed within 1 s" in proc.stderr and f"ws://127.0.0.1:{port}" in proc.stderr
