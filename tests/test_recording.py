"""Recording: `formation run` writes every message of the run into run.mcap, checks it lost none,
adds the Foxglove scene, survives a SIGKILLed recorder (`formation log recover`), and serves the
run live over the Foxglove WebSocket protocol.

Real processes, real Zenoh on 127.0.0.1, real files under tmp_path. Every wait has a deadline;
nothing synchronises by sleeping (the tests poll /proc or the file system, or block on a queue
fed by their own Zenoh subscriber). After each test no process carrying the test's tag is left
(``log_helpers.nothing_left``).
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

from formation.analysis.logfile import load_trajectory, open_log
from formation.contract.keys import Keys
from formation.contract.logformat import META_RUN, META_SCENARIO
from formation.contract.messages.control import Bye
from formation.contract.messages.lockstep import encode_hello, encode_out
from formation.contract.messages.recording import Relay, WorldState
from formation.contract.messages.wire import MessageError
from formation.contract.scenario import load_scenario
from formation.contract.trajectory import Trajectory
from formation.recorder.core import RecorderCore
from formation.simulation.reference import simulate_reference
from tests.helpers import FORMATION, assert_same_trajectory, no_orphans, star_port, zenoh_session  # noqa: F401
from tests.log_helpers import nothing_left, scene_messages  # noqa: F401

T = 2.0
OVERRIDES = ["--set", f"run.T={T}"]


def _cli(
    *args: str, cwd: Path | None = None, timeout: float = 90.0
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*FORMATION, *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
        check=False,
    )


def _last_json(text: str) -> dict[str, Any]:
    return json.loads(text.strip().splitlines()[-1])


def _no_process_with(run_id: str, timeout_s: float = 5.0) -> None:
    """No process (of any role, the recorder included) with the run id on its command line."""
    from tests.helpers import all_processes

    end = time.monotonic() + timeout_s
    while True:
        left = [p for p in all_processes() if p.state != "Z" and any(run_id in a for a in p.argv)]
        if not left:
            return
        if time.monotonic() > end:
            for p in left:
                os.kill(p.pid, signal.SIGKILL)
            pytest.fail("processes left behind: " + "; ".join(map(str, left)))
        time.sleep(0.05)


@pytest.fixture(scope="module")
def recorded(recorded_ex1: dict[str, Any]) -> dict[str, Any]:
    """One recorded run of paper-example-1 (T = 2 s), by the CLI, with the default output path:
    the session's (``tests/shared_runs.py``; test_replay_report.py asserts on it too)."""
    assert recorded_ex1["T"] == T
    return recorded_ex1


@pytest.mark.processes
def test_run_records_by_default_and_prints_the_path_and_the_next_command(
    recorded: dict[str, Any],
) -> None:
    log = recorded["log"]
    rel = log.relative_to(recorded["cwd"])
    assert (
        rel.parts[0] == "runs"
        and rel.parts[1].endswith("-paper-example-1")
        and rel.name == "run.mcap"
    )
    # the stamp is UTC: YYYYmmddTHHMMSSZ
    assert len(rel.parts[1].split("-", 1)[0]) == 16 and rel.parts[1][15] == "Z"
    err = recorded["stderr"]
    assert f"recording: {rel}" in err or f"recording: {log}" in err
    assert f"next: formation report {rel}" in err or f"next: formation report {log}" in err
    assert recorded["summary"]["recording"].endswith(str(rel))


@pytest.mark.processes
def test_log_holds_every_message_the_run_sent(recorded: dict[str, Any]) -> None:
    from mcap.reader import make_reader

    summary = recorded["summary"]
    assert summary["messages_lost"] == 0
    assert summary["messages_recorded"] == summary["messages_sent"] > 0
    counts: dict[str, int] = {}
    seqs: dict[tuple[str, Any], list[int]] = {}
    everything = 0
    with open(recorded["log"], "rb") as fh:
        reader = make_reader(fh)
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            everything += 1
            if not channel.topic.startswith("formation/"):
                continue
            assert channel.message_encoding == "msgpack"
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            obj = msgpack.unpackb(message.data, strict_map_key=False)
            seqs.setdefault((channel.topic, obj["src"]), []).append(obj["seq"])
            if isinstance(obj.get("k"), int) and obj["k"] >= 0:
                assert message.log_time == round(obj["k"] * 0.01 * 1e9)
    assert sum(counts.values()) == summary["messages_sent"]
    assert everything == summary["log_messages_total"]  # + the Foxglove and liveliness channels
    keys = Keys(recorded["run_id"])
    ticks = round(T / 0.01)
    for i in range(1, 6):
        assert counts[keys.world_to(i)] == ticks
        assert counts[keys.agent_out(i)] == ticks + 1  # hello + one out per tick
        assert counts[keys.bye("agent", i)] == 1
    assert counts[keys.leader_state] == _leader_messages(ticks)
    assert counts[f"{keys.prefix}/world/state"] == ticks + 1
    for name in ("world", "leader", "orchestrator"):
        assert counts[keys.bye(name)] == 1
    for (topic, _src), got in seqs.items():
        if "/bye/" not in topic:
            assert got == list(range(len(got))), topic  # numbered from 0, none missing


@pytest.mark.processes
def test_metadata_holds_the_scenario_and_the_versions(recorded: dict[str, Any]) -> None:
    from mcap.reader import make_reader

    with open(recorded["log"], "rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    scenario = load_scenario("paper-example-1", [f"run.T={T}"])
    assert json.loads(meta[META_SCENARIO]["json"]) == json.loads(json.dumps(dict(scenario.raw)))
    run = meta[META_RUN]
    assert run["run_id"] == recorded["run_id"] and run["seed"] == "0"
    for key in ("package_version", "zenoh_version", "python_version", "git_commit", "started_utc"):
        assert run[key]
    assert json.loads(meta["formation.recording"]["json"])["messages_lost"] == 0


@pytest.mark.processes
def test_recorded_run_equals_the_reference_bit_for_bit(recorded: dict[str, Any]) -> None:
    ref = simulate_reference(load_scenario("paper-example-1", [f"run.T={T}"]))
    assert_same_trajectory(Trajectory.load(recorded["cwd"] / "traj.npz"), ref)
    from_log, events = load_trajectory(open_log(recorded["log"]))
    assert_same_trajectory(from_log, ref)
    assert events == []


@pytest.mark.processes
def test_scene_channels_decode_from_the_descriptors_in_the_file(recorded: dict[str, Any]) -> None:
    frames = scene_messages(recorded["log"], "/scene/swarm")
    # at least 30 frames per simulated second (every 3rd tick at dt = 0.01), and the last tick
    ticks = round(T / 0.01)
    assert len(frames) == len([k for k in range(ticks + 1) if k % 3 == 0 or k == ticks])
    times = [t for t, _ in frames]
    assert times == sorted(times) and times[1] - times[0] == 30_000_000
    for _t, update in frames:
        ids = [e.id for e in update.entities]
        followers = [i for i in ids if i.startswith("follower/")]
        assert sorted(followers) == [
            f"follower/{i}" for i in range(1, 6)
        ]  # one entity per follower
        assert ids.count("leader") == 1
        ent = {e.id: e for e in update.entities}
        assert all(
            len(ent[f].spheres) == 1 and ent[f].spheres[0].size.x == 2.0 for f in followers
        )  # radius r = 1
        assert ent["follower/1"].frame_id == "world"
        assert all(
            sphere.pose.position.z == 0.0 for f in followers for sphere in ent[f].spheres
        )  # 2-D at z = 0
        lines = ent["links"].lines
        assert sum(len(line.points) for line in lines) == 2 * 6  # every graph link, both ends
    shells = scene_messages(recorded["log"], "/scene/shells")
    assert len(shells) == len(frames)
    events = scene_messages(recorded["log"], "/events")
    assert any("join" in log.message for _t, log in events) and any(
        "end" in log.message for _t, log in events
    )


@pytest.mark.processes
def test_a_sigkilled_recorder_leaves_a_log_that_log_recover_repairs(tmp_path: Path) -> None:
    """SIGKILL the recorder mid-run: the run goes on and exits 5 (recording incomplete); the
    damaged file is refused with a hint, `formation log recover` writes a valid file, and it
    holds all but the last few hundred messages the run had sent when the recorder died."""
    run_id = f"kill-{uuid.uuid4().hex[:8]}"
    port = star_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    keys = Keys(run_id)
    got: queue.SimpleQueue[str] = queue.SimpleQueue()
    proc = subprocess.Popen(
        [
            *FORMATION,
            "run",
            "paper-example-1",
            "--set",
            "run.T=8",
            "--run-id",
            run_id,
            "--listen",
            endpoint,
            "--out",
            tmp_path / "run",
            "--json",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # Our own subscriber on the run's key space counts what the run sends. The run is a star
        # (docs/architecture.md): linked to the orchestrator and the world (port + 1), we hear the
        # world's and the orchestrator's messages, and the followers' and the leader's as copies
        # in the world's relay (transport, not recorded itself).
        session = _connect(endpoint, deadline_s=20.0, world=f"tcp/127.0.0.1:{port + 1}", run=proc)
        with session:
            relay = f"{keys.prefix}/world/relay"
            copied = (
                f"{keys.prefix}/world/to/",
                f"{keys.prefix}/world/clock",
                f"{keys.prefix}/world/state",
            )

            def count(sample: Any) -> None:
                key = str(sample.key_expr)
                if key == relay:
                    for rel, _payload in Relay.decode(sample.payload.to_bytes()).msgs:
                        got.put(rel)
                elif not key.startswith(copied):
                    got.put(key)

            sub = session.declare_subscriber(keys.everything, count)
            recorder_pid = _wait_for_recorder(proc.pid, run_id)
            count = 0
            end = time.monotonic() + 60.0
            while count < 8000:  # about 600 ticks in
                try:
                    got.get(timeout=max(end - time.monotonic(), 0.01))
                except queue.Empty:
                    pytest.fail(f"the run sent only {count} messages within 60 s")
                count += 1
            os.kill(recorder_pid, signal.SIGKILL)
            while True:  # drain what had arrived by the kill
                try:
                    got.get_nowait()
                    count += 1
                except queue.Empty:
                    break
            sent_at_kill = count
            sub.undeclare()
        out, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 5, err
    # record.on_stall = "abort" (the default): the run stops at once, naming the recorder and the
    # salvage
    assert "formation run: the recorder " in err and "stopping the run" in err, err
    assert "formation log recover" in err, err
    row = json.loads(out.strip().splitlines()[-1], parse_constant=_no_constant)  # the failure's row
    assert row["exit_code"] == 5 and "recorder" in row["error"], row["error"]
    damaged = tmp_path / "run" / "run.mcap"
    info = _cli("info", damaged)
    assert info.returncode == 2 and "truncated" in info.stderr and "Traceback" not in info.stderr
    fixed = tmp_path / "fixed.mcap"
    rec = _cli("log", "recover", damaged, fixed, "--json")
    assert rec.returncode == 0, rec.stderr
    res = _last_json(rec.stdout)
    assert res["messages"] > 0 and not res["complete"]
    from mcap.reader import make_reader

    run_messages = 0
    seqs: dict[tuple[str, Any], list[int]] = {}
    with open(fixed, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_summary() is not None
        names = {m.name for m in reader.iter_metadata()}
        for _s, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic.startswith("formation/"):
                run_messages += 1
                obj = msgpack.unpackb(message.data, strict_map_key=False)
                seqs.setdefault((channel.topic, obj["src"]), []).append(obj["seq"])
    assert {META_RUN, META_SCENARIO} <= names
    for topic_src, got_seqs in seqs.items():
        assert got_seqs == list(range(len(got_seqs))), topic_src  # a clean prefix of every stream
    lost = sent_at_kill - run_messages
    assert lost < 500, (
        f"recovered {run_messages} of about {sent_at_kill} messages sent before the kill"
    )
    # The recovered log reads as a run log: info works (the loss is unknown: no final counts).
    info = _cli("info", fixed)
    assert info.returncode == 0 and "unknown" in info.stdout, info.stderr
    _no_process_with(run_id)


def _connect(
    endpoint: str, deadline_s: float, world: str, run: subprocess.Popen[str] | None = None
) -> Any:
    """A session connected to the orchestrator's endpoint and another of the run's (the world's or
    the recorder's; no gossip: the run is a star), once they listen (deadline). A ``run`` that
    exits meanwhile fails the test with its own error."""
    from formation.contract.errors import UserError
    from formation.transport.options import ZenohOptions
    from formation.transport.session import ConnectFailed, open_session

    end = time.monotonic() + deadline_s
    while True:
        try:
            return open_session(
                ZenohOptions(connect=(endpoint, world), gossip=False, connect_timeout_s=1.0)
            )
        except (UserError, ConnectFailed):  # not listening yet: Zenoh retried for 1 s
            if run is not None and run.poll() is not None:
                pytest.fail(
                    f"the run exited with {run.returncode} before it listened: "
                    f"{run.communicate()[1]}"
                )
            if time.monotonic() > end:
                raise
            time.sleep(0.05)


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} in a --json line")


def _wait_for_recorder(parent: int, run_id: str, timeout_s: float = 30.0) -> int:
    from tests.helpers import children_of

    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        for p in children_of(parent):  # through the run's fork server
            if "formation.recorder" in p.argv:
                return p.pid
        time.sleep(0.02)
    pytest.fail("no recorder process appeared")


@pytest.mark.processes
def test_lost_messages_are_reported_loudly_with_exit_code_5(tmp_path: Path) -> None:
    """A bye claiming more messages than arrived is a loss: the summary says so, exit code 5. The
    run is started in-process: the liar takes the guest's session id (the run's listeners drop a
    stranger's puts: docs/architecture.md, "Threat model") and puts a bye as the leader (one of
    another name, or with another sender, the recorder's gate drops: recorder/intake.py)."""
    from formation.orchestrator import run
    from formation.orchestrator.access import guest_session_id
    from formation.orchestrator.recording import RecordOptions
    from formation.transport.options import ZenohOptions
    from formation.transport.session import (
        declare_liveliness_subscriber,
        declare_publisher,
        open_session,
    )
    from tests.helpers import ReportingThread

    port = star_port()
    endpoint = f"tcp/127.0.0.1:{port}"

    class Liar(ReportingThread):
        def __init__(self, keys: Keys) -> None:
            super().__init__("liar")
            self.keys = keys

        def _run(self) -> None:
            # the run is a star: the recorder listens beside the orchestrator (port + 2); the
            # liar's bye must reach it directly
            opts = ZenohOptions(
                connect=(endpoint, f"tcp/127.0.0.1:{port + 2}"),
                gossip=False,
                connect_timeout_s=20.0,
                extra=(("id", json.dumps(guest_session_id(self.keys.run_id))),),
            )
            with open_session(opts) as session:
                pub = declare_publisher(session, self.keys.bye("leader"))
                # a put sent before this session knows the recorder's subscribers is lost
                # (ZENOH-NOTES "Pitfalls" 1): wait for the token it declares after them
                seen = threading.Event()
                watch = declare_liveliness_subscriber(
                    session,
                    self.keys.alive("recorder"),
                    lambda s: seen.set() if s.kind == zenoh.SampleKind.PUT else None,
                )
                if not seen.wait(20.0):
                    raise AssertionError("the recorder's token did not appear within 20 s")
                pub.put(Bye(0, 0, "leader", {"sent_by_key": {"leader/state": 10**6}}).encode())
                del pub, watch

    liars: list[Liar] = []

    def on_running(keys: Keys, _startup_s: float) -> None:
        # the monitor waits here until the bye is out: a 2 s run can end before a new session
        # has connected, and a bye after the recorder's end is no loss
        liar = Liar(keys)
        liar.start()
        liars.append(liar)
        liar.join(timeout=30)

    res = run(
        "paper-example-1",
        overrides=[OVERRIDES[1]],
        zenoh=ZenohOptions(listen=(endpoint,)),
        record=RecordOptions(path=tmp_path / "run" / "run.mcap"),
        on_running=on_running,
    )
    (liar,) = liars
    liar.join(timeout=30)
    assert not liar.is_alive() and liar.error is None, liar.error
    summary = res.row()
    assert summary["exit_code"] == 5, summary
    # the leader's own bye came too: two different byes of one sender, never first come, first
    # served (recorder/core.py: _on_bye)
    assert summary["recording_dropped_by_cause"] == {"conflict": 1}, summary
    assert any("two different byes" in u for u in summary["unverified"]), summary["unverified"]
    assert summary["messages_lost"] > 0 and summary["lost_by_key"].get("leader/state", 0) > 0
    assert summary["error"].startswith("recording lost "), summary["error"]
    assert summary["ticks_done"] == summary["ticks"] and isinstance(
        summary["final_pos_error"], float
    )
    _no_process_with(summary["run_id"])


@pytest.mark.processes
def test_direct_subscription_records_the_same_messages(
    recorded: dict[str, Any], tmp_path: Path
) -> None:
    """The recorder subscribed to every key itself (no world relay) gets the same messages, and
    the followers' messages to their neighbours (agent/<i>/nbr, which the relay does not carry:
    their data is in each out too); the log verifies."""
    from formation.orchestrator.api import run
    from formation.orchestrator.recording import RecordOptions

    res = run(
        "paper-example-1",
        overrides=[f"run.T={T}"],
        record=RecordOptions(path=tmp_path / "d" / "run.mcap", direct=True),
    )
    assert res.info["messages_lost"] == 0

    def counts(path: Path) -> dict[str, int]:
        log = open_log(path)
        return {
            log.relative(c.topic): c.count
            for c in log.run_channels
            if not c.topic.endswith(("/world/progress", "/heartbeat/world"))
        }  # by the wall clock

    direct = counts(tmp_path / "d" / "run.mcap")
    nbr = {key: direct.pop(key) for key in [k for k in direct if k.endswith("/nbr")]}
    assert nbr == {f"agent/{i}/nbr": res.scenario.run.ticks + 1 for i in res.scenario.ids}
    assert direct == counts(recorded["log"])
    from formation.analysis.verify import verify

    assert verify(str(tmp_path / "d" / "run.mcap")).ok
    assert_same_trajectory(
        load_trajectory(open_log(tmp_path / "d" / "run.mcap"))[0],
        load_trajectory(open_log(recorded["log"]))[0],
    )


# --------------------------------------------------------------------------------------------
# The recorder's bookkeeping, without processes
# --------------------------------------------------------------------------------------------


def _core(tmp_path: Path) -> RecorderCore:
    sc = load_scenario("paper-example-1", ["run.T=0.05"])
    return RecorderCore(Keys("unit"), sc, out=tmp_path / "unit.mcap")


@pytest.mark.fast
def test_recorder_counts_gaps_tails_and_restarts(tmp_path: Path) -> None:
    core = _core(tmp_path)
    out = "formation/unit/agent/3/out"
    z = np.zeros(2)
    core.on_sample(out, encode_hello(0, 0, 3, z, z, 1))
    core.on_sample(out, encode_out(0, 1, 3, z, z, z, z, z))
    core.on_sample(out, encode_out(2, 3, 3, z, z, z, z, z))  # seq 2 never arrived
    core.on_sample(out, encode_hello(-1, 0, 3, z, z, 2))  # a restarted process
    core.on_sample(out, encode_out(3, 1, 3, z, z, z, z, z))
    core.on_sample(
        "formation/unit/bye/agent/3",
        Bye(5, 9, 3, {"sent_by_key": {"agent/3/out": 4}}).encode(),
    )  # seq 2, 3 never came
    s = core.summary()
    assert s["lost_by_key"] == {"agent/3/out": 1 + 2}
    assert s["messages_lost"] == 3 and s["messages_recorded"] == 6 and s["messages_sent"] == 9
    assert any("restart" in u for u in s["unverified"])
    core.finish()


@pytest.mark.fast
def test_world_state_round_trip() -> None:
    rng = np.random.default_rng(1)
    p, v, ph, vh = (rng.normal(size=(4, 3)) for _ in range(4))
    u = rng.normal(size=(4, 3))
    payload = WorldState(
        7,
        7,
        0.07,
        p,
        v,
        ph,
        vh,
        np.ones(3),
        np.zeros(3),
        np.array([0, 1, 3], dtype=np.int8),
        np.array([True, False, True, True]),
        np.array([True, True, False, True]),
        u,
        np.ones(3),
    ).encode()
    st = WorldState.decode(payload)
    assert st.k == 7 and st.t == 0.07
    for a, b in ((st.p, p), (st.v, v), (st.p0hat, ph), (st.v0hat, vh), (st.u_prev, u)):
        assert np.array_equal(a, b)
    assert st.link_state.tolist() == [0, 1, 3] and st.active.tolist() == [True, True, False, True]
    with pytest.raises(MessageError):
        WorldState.decode(payload[:-3])


def _leader_messages(ticks: int) -> int:
    """How many messages the leader sends in a run of this many ticks: its first (ticks 0 ..
    LEADER_AHEAD), then one per clock (every CLOCK_EVERY ticks) that has new ticks to send."""
    from formation.contract.messages.lockstep import CLOCK_EVERY, LEADER_AHEAD

    sent, nxt = 1, min(LEADER_AHEAD, ticks) + 1
    for k in range(0, ticks, CLOCK_EVERY):
        last = min(k + LEADER_AHEAD, ticks)
        if nxt <= last:
            sent, nxt = sent + 1, last + 1
    return sent
