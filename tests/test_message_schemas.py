"""The messages have one source, their structs: a real run's every recorded message fits its
channel's schema (made from the structs), the twin's replies fit theirs, and the message table in
docs/design.md names exactly each struct's fields."""

from __future__ import annotations

import json
import re
from pathlib import Path

import jsonschema
import msgspec
import pytest
from mcap.reader import make_reader

from busutil import StateWatcher, client_session, finish, start_controller, start_twin, stop_all
from nanowire_core import messages
from nanowire_core.scenario import load_scenario
from twin.recording.schemas import CHANNELS, SCHEMAS, recorded_schema, schema_key

ROOT = Path(__file__).resolve().parents[1]
DESIGN = ROOT / "docs" / "design.md"
SENSING = {"position_noise_um": 0.5, "heading_noise_deg": 3.0, "latency_steps": 1, "dropout": 0.02}
T = "nanowire/twin0"

# The rows of the design's message table and the struct each stands for.
TABLE = {
    "State": messages.State,
    "Command": messages.Command,
    "Event": messages.Event,
    "Diagnostics": messages.Diagnostics,
    "Estimate (in Diagnostics)": messages.Estimate,
    "Prediction (shadow)": messages.Prediction,
    "Residual (shadow)": messages.Residual,
    "ShadowEstimate (shadow)": messages.ShadowEstimate,
    "Selection": messages.Selection,
    "Selection reply": messages.Switched,
    "Refusal (reply)": messages.Refused,
    "Summary": messages.Summary,
    "Status (reply on `control`)": messages.Status,
    "Rejected (recording only)": messages.Rejected,
}
NESTED = {"Rejected (recording only)": ("received", messages.Received),
          "Summary": ("solve_ms", messages.SolveMs)}  # fmt: skip


def _query(session, key: str, payload: str | None = None) -> dict:
    kwargs = {"timeout": 5.0} if payload is None else {"timeout": 5.0, "payload": payload}
    for reply in session.get(key, **kwargs):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    raise AssertionError(f"no reply on {key}")


@pytest.fixture(scope="module")
def bus_run(tmp_path_factory) -> tuple[Path, list[tuple[type, dict]]]:
    """A short lockstep run over the bus with a camera and an estimator (so truth and estimates are
    recorded), a refused command, and the twin's replies to a status query and two selections."""
    tmp = tmp_path_factory.mktemp("schemas")
    sc = load_scenario("one-wire").with_changes(
        name="one-wire-schemas", run={"noise": True, "seed": 3}, sensing=SENSING, controller={"estimator": "rls"})  # fmt: skip
    path = tmp / "scenario.toml"
    path.write_text(sc.to_toml())
    rec = tmp / "run.mcap"
    twin, ep = start_twin(str(path), "--controller", "mpc", "--max-steps", "60", record=rec)
    ctrl = start_controller("mpc", ep)
    replies: list[tuple[type, dict]] = []
    err = ""
    try:
        with client_session(ep) as session:
            watcher = StateWatcher(session, n_wires=1)
            watcher.wait_step(1, timeout_s=120)
            session.put(f"{T}/command/intruder", b'{"controller": "intruder", "step": 1, "u_V": [1e400]}')
            replies.append((messages.Status, _query(session, f"{T}/control")))
            replies.append((messages.Refused, _query(session, f"{T}/control/select", '{"select": "nobody"}')))
            replies.append((messages.Switched, _query(session, f"{T}/control/select", '{"select": "mpc"}')))
            watcher.close()
        _, err = finish(twin, 180)
    finally:
        stop_all(twin, ctrl)
    assert twin.returncode == 0 and rec.exists(), err
    return rec, replies


def _recorded(rec: Path) -> dict[str, tuple[str, dict, list[dict]]]:
    """Per topic: the schema name, the schema and the messages, read with the mcap library."""
    out: dict[str, tuple[str, dict, list[dict]]] = {}
    with open(rec, "rb") as f:
        for schema, channel, message in make_reader(f, validate_crcs=True).iter_messages():
            entry = out.setdefault(channel.topic, (schema.name, json.loads(schema.data), []))
            entry[2].append(json.loads(message.data))
    return out


def test_every_recorded_message_fits_its_channel_schema(bus_run):
    rec, _ = bus_run
    recorded = _recorded(rec)
    keys = {schema_key(t) for t in recorded}
    # every channel a run records, the camera's truth and a refused command among them
    assert keys == set(CHANNELS), f"channels recorded: {sorted(map(str, keys))}"
    assert any("estimate" in m for m in recorded[f"{T}/diagnostics/mpc"][2]), "no estimate was recorded"
    for topic, (name, schema, msgs) in recorded.items():
        key = schema_key(topic)
        assert (name, schema) == (SCHEMAS[key]["title"], SCHEMAS[key]), topic
        # as recorded, and closed: a field the twin sends but its struct lacks fails too
        for validator in (jsonschema.Draft202012Validator(schema), jsonschema.Draft202012Validator(_closed(schema))):
            for m in msgs:
                errors = [f"{'/'.join(map(str, e.absolute_path))}: {e.message}" for e in validator.iter_errors(m)]
                assert not errors, f"{topic}: {errors[:3]}"


def _closed(schema):
    """The schema without extra properties wherever it names an object's properties."""
    if isinstance(schema, list):
        return [_closed(s) for s in schema]
    if not isinstance(schema, dict):
        return schema
    out = {k: ({p: _closed(s) for p, s in v.items()} if k == "properties" else _closed(v)) for k, v in schema.items()}
    if "properties" in schema:
        out["additionalProperties"] = False
    return out


def test_the_twins_replies_fit_their_structs(bus_run):
    _, replies = bus_run
    assert [type_ for type_, _ in replies] == [messages.Status, messages.Refused, messages.Switched]
    for struct, reply in replies:
        jsonschema.Draft202012Validator(recorded_schema(struct, struct.__name__)).validate(reply)
        msgspec.convert(reply, struct)
        assert set(reply) == set(struct.__struct_fields__), "a field of the reply is not in its struct"


def test_recorded_schemas_allow_extra_properties():
    # old readers of a recording: a message may grow a field
    for key, schema in SCHEMAS.items():
        assert "additionalProperties" not in json.dumps(schema), key
        assert "$ref" not in json.dumps(schema), key


def _design_table() -> dict[str, list[str]]:
    """The "Messages" section's table: message -> the fields its row names (top level, in
    order), and nested fields as "outer.inner"."""
    text = DESIGN.read_text()
    section = text.split("\n## Messages\n", 1)[1].split("\n## ", 1)[0]
    rows: dict[str, list[str]] = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 2 or cells[0] in ("message", "") or set(cells[0]) <= set("-"):
            continue
        rows[cells[0]] = _fields(cells[1])
    return rows


def _fields(cell: str) -> list[str]:
    """Backquoted names at the top level of a cell, and "outer.inner" for those in the parentheses
    that follow a name, when they are field names (not values such as `"ok"` or `[[ex, ey], ...]`)."""
    out: list[str] = []
    depth, last = 0, None
    for m in re.finditer(r"`([^`]*)`|(\()|(\))", cell):
        name, opened, closed = m.groups()
        if opened:
            depth += 1
        elif closed:
            depth -= 1
        elif re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
            if depth == 0:
                out.append(name)
                last = name
            elif depth == 1 and last is not None:
                out.append(f"{last}.{name}")
    return out


def _struct_fields(struct) -> list[str]:
    return list(getattr(struct, "__struct_fields__", None) or struct.__annotations__)


@pytest.mark.parametrize("row", sorted(TABLE))
def test_the_design_table_names_each_structs_fields(row):
    table = _design_table()
    assert set(table) == set(TABLE), "the table's rows are not the messages' structs"
    named = table[row]
    top = [f for f in named if "." not in f]
    assert top == _struct_fields(TABLE[row]), f"{row}: the table names {top}"
    if row in NESTED:
        outer, inner = NESTED[row]
        nested = [f.split(".", 1)[1] for f in named if f.startswith(outer + ".")]
        assert nested == _struct_fields(inner), f"{row}: the table names {outer} ({nested})"


def test_every_message_struct_is_in_the_table():
    defined = {v for v in vars(messages).values()
               if isinstance(v, type) and issubclass(v, msgspec.Struct) and v.__module__ == messages.__name__}  # fmt: skip
    parts = {messages.EventDetail, messages.Received}  # read or recorded only inside another message
    assert defined - parts == set(TABLE.values())


def test_encode_json_refuses_non_finite_numbers_inside_structs():
    estimate = messages.Estimate(1, *([[0.1]] * 7), [float("nan")])
    with pytest.raises(ValueError, match="non-finite"):
        messages.encode_json(messages.Diagnostics("mpc", 1, 0.01, estimate=estimate))
    with pytest.raises(ValueError, match="non-finite"):
        messages.encode_json({"events": [messages.Event("finish", 1, float("inf"), {})]})
