"""What Foxglove reads in a run log (docs/logs.md): the per-tick ``/metrics`` JSON channel checked
against the JSON schema stored in the file and against the trajectory, the scene channels through
Foxglove's own protobuf decoder (mcap-protobuf-support), the ``/events`` timestamps on the one
clock, the shipped layout, and a core install (no foxglove-sdk) that records the raw channels
and ``/metrics``.

Two recorded runs (real processes, real Zenoh, 3 s of paper-example-1 with a partition, loss and
a kill and restart, so that links go down by every cause).
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from formation.analysis.logfile import load_trajectory, open_log
from formation.analysis.metrics import connected_ticks, tracking_errors
from formation.recorder.metrics import LAYOUT, METRICS_SCHEMA_NAME, METRICS_TOPIC, SCHEMA
from tests.helpers import FORMATION, no_orphans  # noqa: F401  (no_orphans: autouse)
from tests.viewing import PLOTTABLE, message_problems, path_steps, plotted_paths, schema_at

pytestmark = pytest.mark.processes

RUN = (
    "paper-example-1",
    "--set",
    "run.T=3",
    "--set",
    "run.on_agent_loss=continue",
    "--fault",
    "partition group=4,5 t0=0.5 t1=1",
    "--fault",
    "loss link=1-2 p=0.3",
    "--fault",
    "kill follower=3 t=1.5",
    "--fault",
    "restart follower=3 t=2",
)


def _run(out: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*FORMATION, "run", *RUN, "--out", str(out), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        check=False,
    )


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fox") / "run"
    proc = _run(out)
    assert proc.returncode == 0, proc.stderr
    assert (
        "recording to " in proc.stderr
        and "the raw channels, /metrics and the Foxglove scene" in proc.stderr
    )
    return out / "run.mcap"


def _messages(path: Path, topic: str) -> tuple[Any, list[tuple[int, bytes]]]:
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        schema, out = None, []
        for sch, _ch, msg in reader.iter_messages(topics=[topic], log_time_order=False):
            schema = sch
            out.append((msg.log_time, msg.data))
    return schema, out


def test_metrics_channel_validates_against_its_schema_and_equals_the_trajectory(
    recorded: Path,
) -> None:
    schema, msgs = _messages(recorded, METRICS_TOPIC)
    assert schema.name == METRICS_SCHEMA_NAME and schema.encoding == "jsonschema"
    validator = jsonschema.Draft202012Validator(json.loads(schema.data))  # the schema in the file
    log = open_log(recorded)
    traj, _ = load_trajectory(log)
    assert len(msgs) == traj.p.shape[0] == 301  # one a tick, ticks 0..K
    e_p, e_v = tracking_errors(traj, log.scenario)
    edges = traj.edges
    for view, down in (("range", traj.link_state == 1), ("any", traj.link_state != 0)):
        assert connected_ticks(~down, edges, 5).tolist() == [
            json.loads(d)["connected"][view] for _t, d in msgs
        ], view
    for log_ns, data in msgs:
        m = json.loads(data, parse_constant=lambda c: pytest.fail(f"{c} in /metrics"))
        validator.validate(m)
        k = m["tick"]
        assert log_ns == round(k * 0.01 * 1e9) and m["timestamp"] == {
            "sec": log_ns // 10**9,
            "nsec": log_ns % 10**9,
        }
        fs = m["followers"]
        assert [f["e_p"] for f in fs] == pytest.approx(e_p[k].tolist(), rel=1e-12)
        assert [f["e_v"] for f in fs] == pytest.approx(e_v[k].tolist(), rel=1e-12)
        assert message_problems(SCHEMA, m) == []  # one JSON type per field, no null
        state = traj.link_state[k].tolist()
        assert m["links"] == {
            "up": state.count(0),
            "range": state.count(1),
            "fault": state.count(2),
            "endpoint_lost": state.count(3),
        }
        d = np.linalg.norm(traj.p[k][:, None] - traj.p[k][None], axis=-1) + np.eye(5) * 1e9
        assert m["closest_pair"]["distance"] == pytest.approx(d.min(), rel=1e-12)
        assert [f["nearest"] for f in fs] == pytest.approx(d.min(axis=1).tolist(), rel=1e-12)
        if k > 0:
            assert [f["u"] for f in fs] == pytest.approx(
                np.linalg.norm(traj.u[k - 1], axis=1).tolist(), rel=1e-12
            )
        else:
            assert not any("u" in f for f in fs) and "u_norm_max" not in m
        assert m["active"] == int(traj.active[k].sum())
    seen = {c for _t, d in msgs for c, v in json.loads(d)["links"].items() if v and c != "up"}
    assert seen == {"fault", "endpoint_lost"}, seen  # the run exercises the causes it should


def test_scene_channels_decode_with_foxgloves_decoder_and_events_on_the_one_clock(
    recorded: Path,
) -> None:
    from mcap_protobuf.decoder import DecoderFactory

    kinds: dict[str, set[str]] = {}
    events = []
    with open(recorded, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, msg, decoded in reader.iter_decoded_messages(
            topics=["/scene/swarm", "/scene/shells", "/events"], log_time_order=False
        ):
            kinds.setdefault(channel.topic, set()).add(type(decoded).DESCRIPTOR.full_name)
            assert schema.name == type(decoded).DESCRIPTOR.full_name
            if channel.topic == "/events":
                events.append((msg.log_time, decoded))
    assert kinds == {
        "/scene/swarm": {"foxglove.SceneUpdate"},
        "/scene/shells": {"foxglove.SceneUpdate"},
        "/events": {"foxglove.Log"},
    }
    assert events[0][1].message.startswith("tick 0 (t = 0 s): join")
    for log_ns, e in events:  # one clock: the Log's timestamp is its log time (simulated)
        assert e.timestamp.seconds * 10**9 + e.timestamp.nanos == log_ns
        assert "[wall 20" in e.message  # the wall clock, in the text


def test_the_layout_plots_fields_of_the_schema_and_topics_of_the_log(recorded: Path) -> None:
    layout = json.loads(LAYOUT.read_text())
    schema = json.loads(_messages(recorded, METRICS_TOPIC)[0].data)
    with open(recorded, "rb") as fh:
        topics = {c.topic for c in make_reader(fh).get_summary().channels.values()}
    plotted = plotted_paths(layout)
    assert plotted
    for path in plotted:
        topic, _, fields = path.partition(".")
        assert topic in topics, path
        node = schema_at(schema, path_steps("." + fields))  # KeyError: a field it does not have
        assert node["type"] in PLOTTABLE, path
    shown = {t for key, cfg in layout["configById"].items() for t in (cfg.get("topics") or {})}
    shown |= {
        cfg["topicToRender"] for cfg in layout["configById"].values() if "topicToRender" in cfg
    }
    assert shown and shown <= topics, shown - topics

    def panels(node: Any) -> set[str]:
        return {node} if isinstance(node, str) else panels(node["first"]) | panels(node["second"])

    assert panels(layout["layout"]) == set(layout["configById"])


def test_a_core_install_records_the_raw_channels_and_metrics(tmp_path: Path) -> None:
    """foxglove-sdk hidden (an import that fails, as in an install without the extra): the run
    records, says which channels in one line, and its log verifies and reports."""
    blocker = tmp_path / "block" / "foxglove"
    blocker.mkdir(parents=True)
    (blocker / "__init__.py").write_text("raise ImportError('no foxglove-sdk here')\n")
    env = {
        **os.environ,
        "PYTHONPATH": f"{blocker.parent}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
    }
    proc = _run(tmp_path / "core", env)
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if "recording to" in line]
    assert lines == [
        (
            f"formation run: recording to {tmp_path / 'core' / 'run.mcap'}: "
            "the raw channels and /metrics; "
            "no Foxglove scene (pip install 'formation-swarm[foxglove]')"
        )
    ], proc.stderr
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    assert row["messages_lost"] == 0 and row["recording_complete"] and row["scene_frames"] == 0
    log = tmp_path / "core" / "run.mcap"
    with open(log, "rb") as fh:
        summary = make_reader(fh).get_summary()
    topics = {c.topic for c in summary.channels.values()}
    assert {METRICS_TOPIC, "/liveliness"} <= topics and not topics & {
        "/scene/swarm",
        "/scene/shells",
        "/events",
    }
    assert sum(1 for t in topics if t.startswith("formation/")) > 20
    validator = jsonschema.Draft202012Validator(json.loads(_messages(log, METRICS_TOPIC)[0].data))
    for _t, data in _messages(log, METRICS_TOPIC)[1]:
        validator.validate(json.loads(data))
    verify = subprocess.run(
        [*FORMATION, "replay", str(log), "--verify", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        check=False,
    )
    assert verify.returncode == 0 and json.loads(verify.stdout.splitlines()[-1])["ok"], (
        verify.stderr
    )
    live = subprocess.run(
        [*FORMATION, "run", "--set", "run.T=0.1", "--live"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        check=False,
    )
    assert live.returncode == 2 and "--live needs foxglove-sdk" in live.stderr
