"""What Foxglove sees in a run log, in process (docs/logs.md, "The metrics channel", "One clock",
"Log formats"): the ``/metrics`` schema within Foxglove's JSON-schema rules (the rules' source:
foxglove/studio ``packages/mcap-support/src/parseJsonSchema.ts``, see tests/viewing.py), every
message path the shipped layout plots a number of that schema, the per-follower series equal to
the trajectory, one clock in every channel the recorder writes for viewing, and a log of format
1 (tests/data/format1-kill.mcap, recorded by the version before format 2: a 0.2 s run of
paper-example-1 with follower 3 killed at 0.1 s) still read by info, report and --verify.

The format-2 log is that same run re-recorded in process: its messages fed to a RecorderCore
(tests/viewing.py ``rerecord``), as the recorder process feeds it; no Zenoh, no child process.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from formation.analysis.logfile import LogError, load_trajectory, open_log
from formation.analysis.metrics import tracking_errors
from formation.contract.logformat import LOG_FORMAT
from formation.recorder.metrics import LAYOUT, METRICS_SCHEMA_NAME, METRICS_TOPIC, SCHEMA
from tests.viewing import (
    PLOTTABLE,
    foxglove_schema_problems,
    layout_panels,
    message_problems,
    path_steps,
    plotted_paths,
    rerecord,
    schema_at,
    value_at,
)

pytestmark = pytest.mark.fast

FORMAT1 = Path(__file__).resolve().parent / "data" / "format1-kill.mcap"
N = 5


@pytest.fixture(scope="module")
def format2(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("viewing") / "run.mcap"
    counts = rerecord(FORMAT1, out)
    assert counts["messages_lost"] == 0 and counts["metrics_messages"] == 21
    return out


def _records(path: Path, topics: list[str] | None = None) -> list[tuple[Any, Any, Any]]:
    with open(path, "rb") as fh:
        return list(make_reader(fh).iter_messages(topics=topics, log_time_order=False))


def _metrics(path: Path) -> tuple[dict[str, Any], list[tuple[int, dict[str, Any]]]]:
    recs = _records(path, [METRICS_TOPIC])
    schema = json.loads(recs[0][0].data)
    return schema, [(m.log_time, json.loads(m.data)) for _s, _c, m in recs]


# --------------------------------------------------------------------------------------------
# /metrics within Foxglove's rules
# --------------------------------------------------------------------------------------------


def test_the_metrics_schema_keeps_to_foxglove_json_rules(format2: Path) -> None:
    assert foxglove_schema_problems(SCHEMA) == []
    text = json.dumps(SCHEMA)
    assert '"null"' not in text and '"anyOf"' not in text  # a missing value: a missing field

    def types(node: Any) -> list[Any]:
        if isinstance(node, dict):
            return ([node["type"]] if "type" in node else []) + [
                t for v in node.values() for t in types(v)
            ]
        return [t for v in node for t in types(v)] if isinstance(node, list) else []

    assert {type(t) for t in types(SCHEMA)} == {str}  # one JSON type per field, never a list
    schema, _ = _metrics(format2)
    assert schema == SCHEMA  # the schema in the file is this one
    # the checker has teeth: format 1's schema (in the fixture) breaks the rules where the
    # issue says the app dropped the topic
    old, _ = _metrics(FORMAT1)
    problems = foxglove_schema_problems(old)
    assert 'closest_pair.distance: unsupported type ["number", "null"]' in problems
    assert 'e_p[]: unsupported item type ["number", "null"]' in problems


def test_every_metrics_message_keeps_to_the_schema_and_equals_the_trajectory(
    format2: Path,
) -> None:
    recs = _records(format2, [METRICS_TOPIC])
    assert recs[0][0].name == METRICS_SCHEMA_NAME and recs[0][0].encoding == "jsonschema"
    assert recs[0][1].message_encoding == "json"
    _schema, msgs = _metrics(format2)
    validator = jsonschema.Draft202012Validator(SCHEMA)
    log = open_log(format2)
    traj, _ = load_trajectory(log)
    e_p, e_v = tracking_errors(traj, log.scenario)
    assert [m["tick"] for _t, m in msgs] == list(range(traj.p.shape[0]))
    for _t, m in msgs:
        validator.validate(m)
        assert message_problems(SCHEMA, m) == []
        k = m["tick"]
        fs = m["followers"]
        assert [f["id"] for f in fs] == list(range(1, N + 1))
        p = traj.p[k]
        d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.where(np.eye(N) > 0, np.inf, 0.0)
        for i, f in enumerate(fs):
            assert (f["x"], f["y"]) == (p[i, 0], p[i, 1]) and "z" not in f  # 2-D
            assert f["e_p"] == pytest.approx(e_p[k, i], rel=1e-12)
            assert f["e_v"] == pytest.approx(e_v[k, i], rel=1e-12)
            assert f["p0hat_err"] == pytest.approx(
                np.linalg.norm(traj.p0hat[k, i] - traj.p0[k]), rel=1e-12, abs=1e-300
            )
            assert f["nearest"] == pytest.approx(d[i].min(), rel=1e-12)
            assert f["nearest_id"] == int(np.argmin(d[i])) + 1
            assert f["active"] == bool(traj.active[k, i])
            if k == 0:
                assert "u" not in f  # no control yet: a missing field, not null
            else:
                assert f["u"] == pytest.approx(np.linalg.norm(traj.u[k - 1, i]), rel=1e-12)
        assert ("u_norm_max" in m) == (k > 0)
        assert m["closest_pair"]["distance"] == pytest.approx(d.min(), rel=1e-12)
        lengths = [np.linalg.norm(p[b - 1] - p[a - 1]) for a, b in log.scenario.topology.edges]
        assert m["longest_link"]["length"] == pytest.approx(max(lengths), rel=1e-12)
    # the kill shows: follower 3 inactive from tick 10 on
    assert [m["followers"][2]["active"] for _t, m in msgs] == [k < 10 for k in range(21)]


def test_every_plotted_path_is_a_number_of_the_schema_and_found_in_the_messages(
    format2: Path,
) -> None:
    layout = json.loads(LAYOUT.read_text())
    paths = plotted_paths(layout)
    assert paths
    _schema, msgs = _metrics(format2)
    for path in paths:
        topic, dot, fields = path.partition(".")
        assert topic == METRICS_TOPIC and dot, path
        steps = path_steps("." + fields)
        node = schema_at(SCHEMA, steps)  # a KeyError names a field the schema does not have
        assert node["type"] in PLOTTABLE, path
        # from tick 1 on (no control at tick 0) every plotted value is in every message
        missing = [m["tick"] for _t, m in msgs[1:] if value_at(m, steps) is None]
        assert not missing, (path, missing)
    per_follower = {
        key: [p["value"] for p in cfg["paths"]]
        for key, cfg in layout["configById"].items()
        if key.startswith("Plot!") and any("followers[" in p["value"] for p in cfg["paths"])
    }
    fields = {v.rsplit(".", 1)[1] for vals in per_follower.values() for v in vals}
    assert fields >= {"e_p", "e_v", "u", "p0hat_err", "nearest"}  # the issue's five series
    for key, vals in per_follower.items():  # one series per follower of the paper's examples
        assert sorted(int(v.split("[")[1].split("]")[0]) for v in vals) == list(range(N)), key
    assert layout_panels(layout["layout"]) == set(layout["configById"])
    shown = {t for cfg in layout["configById"].values() for t in (cfg.get("topics") or {})}
    shown |= {c["topicToRender"] for c in layout["configById"].values() if "topicToRender" in c}
    with open(format2, "rb") as fh:
        topics = {c.topic for c in make_reader(fh).get_summary().channels.values()}
    assert shown and shown <= topics, shown - topics


# --------------------------------------------------------------------------------------------
# One clock
# --------------------------------------------------------------------------------------------


def test_one_clock_in_every_channel_and_the_raw_bytes_unchanged(format2: Path) -> None:
    import msgpack

    from tests.log_helpers import scene_messages

    dt_ns = 10_000_000
    log = open_log(format2)
    assert log.format.name == LOG_FORMAT == "2" and log.format.one_clock
    raw: dict[str, list[bytes]] = {}
    latest = 0
    for _s, ch, m in _records(format2):
        assert m.publish_time == m.log_time, ch.topic
        assert 0 <= m.log_time <= 20 * dt_ns, ch.topic  # simulated time, 0 .. T
        if ch.topic.startswith("formation/"):
            raw.setdefault(ch.topic, []).append(m.data)
            obj = msgpack.unpackb(m.data, raw=False, strict_map_key=False)
            if type(obj.get("k")) is int:
                assert m.log_time == obj["k"] * dt_ns, ch.topic
                latest = max(latest, m.log_time)
            else:
                assert m.log_time == latest, ch.topic  # a message without a tick: the latest
    before: dict[str, list[bytes]] = {}
    for _s, ch, m in _records(FORMAT1):
        if ch.topic.startswith("formation/"):
            before.setdefault(ch.topic, []).append(m.data)
    assert raw == before  # the raw channels are the exact bytes, in the same order
    for log_ns, m in _metrics(format2)[1]:
        assert m["timestamp"] == {"sec": log_ns // 10**9, "nsec": log_ns % 10**9}
        assert log_ns == m["tick"] * dt_ns and m["t"] == pytest.approx(log_ns / 1e9, abs=1e-12)
    for topic in ("/scene/swarm", "/scene/shells"):
        frames = scene_messages(format2, topic)
        assert frames
        for log_ns, update in frames:
            stamps = {e.timestamp.seconds * 10**9 + e.timestamp.nanos for e in update.entities}
            assert stamps == {log_ns}, topic
    events = scene_messages(format2, "/events")
    assert [e.message.split(":")[1].strip().split(" ")[0] for _t, e in events] == [
        "join",
        "lost",
        "end",
    ]
    for log_ns, e in events:
        assert e.timestamp.seconds * 10**9 + e.timestamp.nanos == log_ns
        assert e.message.endswith("Z]") and "[wall 20" in e.message  # the wall clock, as text
    # format 1 stamped its Log lines with the wall clock: what format 2 changed
    assert all(e.timestamp.seconds > 1_600_000_000 for _t, e in scene_messages(FORMAT1, "/events"))


# --------------------------------------------------------------------------------------------
# Log formats: 1 still reads; an unknown one is refused
# --------------------------------------------------------------------------------------------


def test_a_format_1_log_reads_with_info_report_and_verify(
    format2: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from formation.analysis.report import load_run
    from formation.analysis.verify import verify
    from formation.cli.main import main

    old = open_log(FORMAT1)
    assert old.run["format"] == "1" and not old.format.one_clock
    assert not old.format.foxglove_metrics
    for path, fmt in ((FORMAT1, "1"), (format2, "2")):
        assert main(["info", str(path), "--json"]) == 0
        row = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert row["log_format"] == fmt and row["schema_version"] == 2
        assert main(["info", str(path)]) == 0
        assert f"  log format    {fmt} (" in capsys.readouterr().out
        res = verify(str(path))
        assert res.ok and res.checked == res.expected == 90, res.first_failure
    assert load_run(FORMAT1).metrics == load_run(format2).metrics


def test_a_log_of_an_unknown_format_is_refused_in_one_line(tmp_path: Path) -> None:
    from tests.log_helpers import edit_log

    future = tmp_path / "future.mcap"
    edit_log(
        FORMAT1,
        future,
        lambda _rel, _nth, data: data,
        metadata_change=lambda name, rec: (
            {**rec, "format": "3"} if name == "formation.run" else rec
        ),
    )
    with pytest.raises(LogError) as err:
        open_log(future)
    msg = str(err.value)
    assert "\n" not in msg and "log format '3'" in msg and "reads log formats 1, 2" in msg


def test_the_rules_checker_refuses_what_foxgloves_parser_refuses() -> None:
    """The checker of tests/viewing.py against parseJsonSchema.ts's cases, one by one."""

    def obj(**props: Any) -> dict[str, Any]:
        return {"type": "object", "properties": props}

    ok = obj(
        a={"type": "number"},
        b={"type": "string", "contentEncoding": "base64"},
        c={"type": "array", "items": obj(d={"type": "integer"})},
        e={"oneOf": [{"const": 1, "title": "ONE"}, {"const": 2, "title": "TWO"}]},
        f={"type": "array", "items": {"type": "boolean"}},
    )
    assert foxglove_schema_problems(ok) == []
    bad = {
        'a: unsupported type "null"': obj(a={"type": "null"}),
        'a: unsupported type ["number", "null"]': obj(a={"type": ["number", "null"]}),
        'a: unsupported contentEncoding "base32"': obj(
            a={"type": "string", "contentEncoding": "base32"}
        ),
        "a[]: contentEncoding on an array item": obj(
            a={"type": "array", "items": {"type": "string", "contentEncoding": "base64"}}
        ),
        "a: oneOf alternatives must have number values": obj(a={"oneOf": [{"const": "x"}]}),
        "a: an object without properties": obj(a={"type": "object"}),
        'a[]: unsupported item type "null"': obj(a={"type": "array", "items": {"type": "null"}}),
    }
    for want, schema in bad.items():
        assert foxglove_schema_problems(schema) == [want], want
    assert foxglove_schema_problems({"type": "array"}) == ['root: expected "type": "object"']


def test_missing_values_are_missing_fields() -> None:
    """One follower (no closest pair, no nearest), tick 0 (no control), and a diverged state
    (non-finite positions): fields left out, every message still valid, never a null."""
    from formation.contract.messages.recording import WorldState
    from formation.contract.scenario import load_scenario, scenario_from_dict
    from formation.recorder.metrics import TickMetrics

    base = dict(load_scenario("paper-example-1").raw)
    one = scenario_from_dict(
        {
            **base,
            "followers": [base["followers"][0]],
            "topology": {**base["topology"], "edges": [], "leader_links": [1]},
        }
    )
    for sc in (one, load_scenario("paper-example-2")):
        n, m, e = sc.n, sc.dim, len(sc.topology.edges)
        for p, u in (
            (np.arange(n * m, dtype=float).reshape(n, m), None),
            (np.full((n, m), np.inf), np.ones((n, m))),
        ):
            st = WorldState(
                k=0, seq=0, t=0.0, p=p, v=np.zeros((n, m)), p0hat=np.zeros((n, m)),
                v0hat=np.zeros((n, m)), p0=np.zeros(m), v0=np.zeros(m),
                link_state=np.zeros(e, np.int8), leader_up=np.ones(n, bool),
                active=np.ones(n, bool), u_prev=u, u0_prev=None if u is None else np.zeros(m),
            )  # fmt: skip
            data = TickMetrics(sc).encode(st, 0)
            msg = json.loads(data)
            jsonschema.validate(msg, SCHEMA)
            assert message_problems(SCHEMA, msg) == [] and b"null" not in data
            fs = msg["followers"]
            assert [f["id"] for f in fs] == list(range(1, n + 1))
            assert ("u_norm_max" in msg) == (u is not None)
            if not np.isfinite(p).all():  # diverged: no position, no distance, no error
                assert "closest_pair" not in msg and "longest_link" not in msg
                assert not any(k in f for f in fs for k in ("x", "y", "z", "e_p", "nearest"))
                assert all(f["u"] == pytest.approx(np.sqrt(m)) for f in fs)
            elif n == 1:
                assert "closest_pair" not in msg and "nearest" not in fs[0]
                assert set(fs[0]) == {"id", "active", "x", "y", "e_p", "e_v", "p0hat_err"}
            else:
                assert "closest_pair" in msg and all("z" in f and "nearest" in f for f in fs)
