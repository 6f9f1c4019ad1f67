"""Using a run log: `formation replay` (republish, --verify), `formation report`, `formation info`,
the live view, and clear errors for files that are not run logs.

One recorded run (paper-example-1, T = 2 s) serves every test of the module: the session's
(``tests/shared_runs.py``; test_recording.py asserts on it too). Real processes, real
Zenoh on 127.0.0.1, real files; every wait has a deadline; nothing left behind.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation.analysis.logfile import open_log
from formation.contract.keys import Keys
from formation.contract.scenario import load_scenario
from formation.contract.trajectory import Trajectory
from formation.simulation.reference import simulate_reference
from tests.helpers import FORMATION, assert_same_trajectory, free_port, no_orphans, zenoh_session  # noqa: F401
from tests.log_helpers import nothing_left  # noqa: F401

pytestmark = pytest.mark.processes

T = 2.0


def _cli(*args: Any, timeout: float = 90.0, **kw: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*FORMATION, *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
        **kw,
    )


def _last_json(text: str) -> dict[str, Any]:
    return json.loads(text.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def run_log(recorded_ex1: dict[str, Any]) -> dict[str, Any]:
    assert recorded_ex1["T"] == T
    return recorded_ex1


# --------------------------------------------------------------------------------------------
# replay
# --------------------------------------------------------------------------------------------


FORMAT1 = Path(__file__).resolve().parent / "data" / "format1-kill.mcap"  # tests/test_viewing.py


@pytest.mark.parametrize("which", ["run", "format-1"])
def test_replay_as_fast_as_possible_delivers_every_message_byte_for_byte(
    run_log: dict[str, Any], which: str
) -> None:
    """A log of this version, and one of log format 1 (the replay reads both alike)."""
    path = run_log["log"] if which == "run" else FORMAT1
    log = open_log(path)
    expected: dict[str, list[bytes]] = {}
    for topic, _t, payload in log.messages({c.topic for c in log.run_channels}):
        expected.setdefault(log.relative(topic), []).append(payload)
    total = sum(map(len, expected.values()))
    assert total == log.run_message_count
    if which == "run":
        assert total == run_log["summary"]["messages_sent"]

    prefix = f"replay-{uuid.uuid4().hex[:6]}"
    keys = Keys(prefix)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    received: dict[str, list[bytes]] = {}
    proc = None
    with _listening_session(endpoint) as session:
        sub = session.declare_subscriber(
            keys.everything, lambda s: got.put((str(s.key_expr), s.payload.to_bytes()))
        )
        token = session.liveliness().declare_token(keys.alive("listener"))  # after the subscriber
        proc = subprocess.Popen(
            [
                *FORMATION,
                "replay",
                path,
                "--speed",
                "0",
                "--prefix",
                prefix,
                "--connect",
                endpoint,
                "--wait-for",
                keys.alive("listener"),
                "--json",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            end = time.monotonic() + 60.0
            n = 0
            while n < total:
                try:
                    key, payload = got.get(timeout=max(end - time.monotonic(), 0.01))
                except queue.Empty:
                    pytest.fail(f"only {n} of {total} replayed messages arrived within 60 s")
                received.setdefault(key[len(keys.prefix) + 1 :], []).append(payload)
                n += 1
            token.undeclare()  # we have everything: the replay may end
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        sub.undeclare()
    assert proc.returncode == 0, err
    res = _last_json(out)
    assert res["messages"] == total and res["prefix"] == keys.prefix
    assert received == expected  # every message, on its key, in order, byte for byte
    assert got.empty()


def _listening_session(endpoint: str) -> Any:
    from formation.transport.options import ZenohOptions
    from formation.transport.session import open_session

    return open_session(ZenohOptions(listen=(endpoint,)))


def test_replay_keeps_the_recorded_pace_times_speed(run_log: dict[str, Any]) -> None:
    start = time.monotonic()
    proc = _cli(
        "replay",
        run_log["log"],
        "--speed",
        "4",
        "--prefix",
        f"pace-{uuid.uuid4().hex[:6]}",
        "--listen",
        f"tcp/127.0.0.1:{free_port()}",
        "--json",
    )
    wall = time.monotonic() - start
    assert proc.returncode == 0, proc.stderr
    res = _last_json(proc.stdout)
    assert res["messages"] == run_log["summary"]["messages_sent"]
    assert res["wall_s"] >= T / 4 * 0.95 and wall < 30


def test_verify_recomputes_the_law_to_the_bit(run_log: dict[str, Any]) -> None:
    proc = _cli("replay", run_log["log"], "--verify", "--json")
    assert proc.returncode == 0, proc.stderr
    res = _last_json(proc.stdout)
    assert res["max_diff"] == 0.0 and res["ok"] and res["first_failure"] is None
    assert res["checked"] == res["expected"] == 5 * round(T / 0.01) and res["unpaired"] == 0
    assert not any(res["failures"].values())  # (edited logs: tests/test_verify.py)


def test_verify_fails_for_a_changed_law(
    run_log: dict[str, Any], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from formation.agent import core as agent_core
    from formation.cli.main import main

    real = agent_core.follower_step

    def nudged(inputs: Any, law: Any) -> Any:
        out = real(inputs, law)
        return type(out)(
            **{
                **{f: getattr(out, f) for f in out.__dataclass_fields__},
                "u": [x + 1e-9 for x in out.u],
            }
        )

    monkeypatch.setattr(agent_core, "follower_step", nudged)
    assert main(["replay", str(run_log["log"]), "--verify", "--json"]) == 1
    out, err = capsys.readouterr()
    res = _last_json(out)
    assert 0 < res["max_diff"] < 1e-8 and res["worst"]["what"] == "u"
    assert (
        res["failed_check"] == "law" and err.count("\n") == 1 and "u differs from the law's" in err
    )
    assert main(["replay", str(run_log["log"]), "--verify", "--tolerance", "1e-8"]) == 0


# --------------------------------------------------------------------------------------------
# report and info
# --------------------------------------------------------------------------------------------


def test_report_metrics_equal_the_runs_and_figures_are_written(
    run_log: dict[str, Any], tmp_path: Path
) -> None:
    proc = _cli("report", run_log["log"], "--out", tmp_path / "fig", "--json")
    assert proc.returncode == 0, proc.stderr
    res = _last_json(proc.stdout)
    run = run_log["summary"]
    from formation.analysis.metrics import METRIC_KEYS
    from formation.orchestrator.api import INPUT_KEYS

    for key in (*METRIC_KEYS, *INPUT_KEYS, "run_id", "messages_sent", "messages_lost"):
        assert run[key] == res[key], key
    assert (res["command"], res["mode"], res["exit_code"], res["error"]) == (
        "report",
        "run",
        0,
        None,
    )
    names = sorted(Path(f).name for f in res["figures"])
    assert names == sorted(
        f"{n}.png" for n in ("trajectories", "distances", "tracking", "links", "control")
    )
    for f in res["figures"]:
        data = Path(f).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_report_overlays_two_logs(run_log: dict[str, Any], tmp_path: Path) -> None:
    proc = _cli("report", run_log["log"], run_log["log"], "--out", tmp_path / "cmp", "--json")
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(line) for line in proc.stdout.strip().splitlines()]  # one row per log
    assert len(rows) == 2 and {k: v for k, v in rows[0].items() if k != "label"} == {
        k: v for k, v in rows[1].items() if k != "label"
    }
    assert all(Path(f).is_file() for f in rows[-1]["figures"])


def test_report_without_matplotlib_says_how_to_get_it(
    run_log: dict[str, Any], tmp_path: Path
) -> None:
    blocker = tmp_path / "block"
    blocker.mkdir()
    (blocker / "matplotlib.py").write_text("raise ImportError('no matplotlib here')\n")
    env = {**os.environ, "PYTHONPATH": f"{blocker}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = _cli("report", run_log["log"], "--out", tmp_path / "x", env=env)
    assert proc.returncode == 2
    assert "matplotlib" in proc.stderr and "formation-swarm[report]" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_the_processes_logs_sit_in_the_runs_directory(run_log: dict[str, Any]) -> None:
    logs = run_log["log"].parent / "logs"
    assert run_log["cwd"] / run_log["summary"]["logs"] == logs  # printed relative to the cwd
    assert sorted(p.name for p in logs.iterdir()) == sorted(
        ["world.log", "leader.log", "recorder.log", *(f"agent-{i}.log" for i in range(1, 6))]
    )


def test_info_shows_channels_counts_duration_scenario_and_loss(run_log: dict[str, Any]) -> None:
    proc = _cli("info", run_log["log"])
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout
    assert "paper-example-1" in text and "2.000 s simulated" in text
    assert f"  inputs        seed 0; --set run.T={T}\n" in text, text  # how it was run
    assert "none:" in text and "world/state" in text and "/scene/swarm" in text
    info = _last_json(_cli("info", run_log["log"], "--json").stdout)
    assert (
        info["messages_lost"] == 0
        and info["duration_s"] == T
        and info["scenario"] == "paper-example-1"
    )
    # the row of its run's inputs, in their real types
    assert (info["seed"], info["dt"], info["T"], info["overrides"], info["faults"]) == (
        0,
        0.01,
        T,
        [f"run.T={T}"],
        [],
    )
    assert info["command"] == "info" and info["run_id"] == run_log["summary"]["run_id"]
    by_topic = {c["topic"]: c["messages"] for c in info["channels"]}
    assert (
        sum(v for k, v in by_topic.items() if k.startswith("formation/"))
        == run_log["summary"]["messages_sent"]
    )


# --------------------------------------------------------------------------------------------
# Files that are not run logs
# --------------------------------------------------------------------------------------------


def _bad_files(tmp: Path, good: Path) -> dict[str, Path]:
    from mcap.writer import Writer

    files = {}
    files["text"] = tmp / "notes.txt"
    files["text"].write_text("hello, not a log\n")
    files["empty"] = tmp / "empty.mcap"
    files["empty"].write_bytes(b"")
    files["random"] = tmp / "random.mcap"
    files["random"].write_bytes(np.random.default_rng(0).bytes(4096))
    files["foreign"] = tmp / "foreign.mcap"
    with open(files["foreign"], "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="another tool")
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/x", "json", sid)
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
    data = good.read_bytes()
    files["truncated"] = tmp / "truncated.mcap"
    files["truncated"].write_bytes(data[: len(data) // 2])
    files["missing"] = tmp / "missing.mcap"
    return files


@pytest.mark.parametrize(
    "command", [("info",), ("report",), ("replay", "--speed", "0"), ("replay", "--verify")]
)
def test_unreadable_files_get_one_line_and_exit_code_2(
    run_log: dict[str, Any],
    tmp_path: Path,
    capfd: pytest.CaptureFixture[str],
    command: tuple[str, ...],
) -> None:
    """In-process, through the CLI's entry point (``formation.cli.main.main``, which the console
    script calls): its exit code and what reached the process's stdout and stderr; an exception
    escaping it fails the test as a traceback would."""
    from formation.cli.main import main

    for name, path in _bad_files(tmp_path, run_log["log"]).items():
        listen = (
            ("--listen", f"tcp/127.0.0.1:{free_port()}")
            if (command[0] == "replay" and "--verify" not in command)
            else ()
        )
        code = main([command[0], str(path), *command[1:], *listen])
        out, err = capfd.readouterr()
        assert code == 2, (name, out, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in err, (name, err)
        assert str(path) in lines[0], (name, lines[0])


def test_recover_refuses_what_is_not_mcap(tmp_path: Path) -> None:
    (tmp_path / "a.txt").write_text("text")
    proc = _cli("log", "recover", tmp_path / "a.txt", tmp_path / "b.mcap")
    assert (
        proc.returncode == 2
        and "not an MCAP file" in proc.stderr
        and "Traceback" not in proc.stderr
    )


# --------------------------------------------------------------------------------------------
# The live view
# --------------------------------------------------------------------------------------------


def test_live_view_advertises_the_foxglove_channels_and_pacing_changes_no_number(
    tmp_path: Path,
) -> None:
    from websockets.sync.client import connect

    port = free_port()
    proc = subprocess.Popen(
        [
            *FORMATION,
            "run",
            "paper-example-1",
            "--set",
            f"run.T={T}",
            "--live",
            "--live-port",
            str(port),
            "--speed",
            "2",
            "--no-record",
            "--trajectory",
            tmp_path / "t.npz",
            "--json",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        lines = _stderr_lines(proc)
        url = _wait_line(lines, "live on ws://", 30.0).split("live on ", 1)[1].split()[0]
        assert url == f"ws://127.0.0.1:{port}"
        with connect(
            url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], open_timeout=10
        ) as ws:
            topics: set[str] = set()
            end = time.monotonic() + 10.0
            while "/scene/swarm" not in topics:
                msg = ws.recv(timeout=max(end - time.monotonic(), 0.01))
                if isinstance(msg, str):
                    obj = json.loads(msg)
                    if obj.get("op") == "advertise":
                        topics |= {c["topic"] for c in obj["channels"]}
        assert {"/scene/swarm", "/scene/shells", "/events"} <= topics
        assert not any(
            t.startswith("formation/") for t in topics
        )  # raw msgpack stays out of the live view
        proc.wait(timeout=60)
        assert proc.stdout is not None
        out = proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = "".join(_drain(lines))
    assert proc.returncode == 0, err
    summary = _last_json(out)
    assert summary["ticks_per_s"] <= 2 / 0.01 * 1.1  # paced at 2 simulated s per wall s
    ref = simulate_reference(load_scenario("paper-example-1", [f"run.T={T}"]))
    assert_same_trajectory(Trajectory.load(tmp_path / "t.npz"), ref)


def _stderr_lines(proc: subprocess.Popen[str]) -> queue.SimpleQueue[str]:
    """A queue of the process's stderr lines, fed by a reader thread."""
    import threading

    lines: queue.SimpleQueue[str] = queue.SimpleQueue()

    def pump() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.put(line)

    threading.Thread(target=pump, daemon=True).start()
    return lines


def _drain(lines: queue.SimpleQueue[str]) -> list[str]:
    out = []
    while True:
        try:
            out.append(lines.get_nowait())
        except queue.Empty:
            return out


def _wait_line(lines: queue.SimpleQueue[str], needle: str, timeout_s: float) -> str:
    """The first line holding ``needle`` (deadline)."""
    end = time.monotonic() + timeout_s
    while True:
        try:
            line = lines.get(timeout=max(end - time.monotonic(), 0.01))
        except queue.Empty:
            pytest.fail(f"no line with {needle!r} within {timeout_s:g} s")
        if needle in line:
            return line


# --------------------------------------------------------------------------------------------
# report: from a --trajectory file, vector formats, the figures' labels
# --------------------------------------------------------------------------------------------

FAULTY = (
    "paper-example-1",
    "--set",
    "run.T=3",
    "--set",
    "run.on_agent_loss=continue",
    "--fault",
    "loss link=all p=0.2",
    "--fault",
    "kill follower=4 t=1",
    "--fault",
    "restart follower=4 t=2",
)


def test_report_reads_a_trajectory_file_and_equals_the_run(tmp_path: Path) -> None:
    """simulate --trajectory, then report the .npz: the same metrics (the loss and rejoin events
    included: the file carries them with its scenario), the inputs, in SVG."""
    from formation.analysis.metrics import METRIC_KEYS
    from formation.orchestrator.api import INPUT_KEYS

    npz = tmp_path / "faulty.npz"
    sim = _cli("simulate", *FAULTY, "--trajectory", npz, "--json")
    assert sim.returncode == 0, sim.stderr
    want = _last_json(sim.stdout)
    assert want["followers_lost"] and want["followers_rejoined"]
    proc = _cli("report", npz, "--out", tmp_path / "rep", "--format", "svg", "--json")
    assert proc.returncode == 0, proc.stderr
    got = _last_json(proc.stdout)
    for key in (*METRIC_KEYS, *INPUT_KEYS, "engine"):
        assert got[key] == want[key], key
    assert (got["command"], got["mode"], got["recording"]) == ("report", "simulate", None)
    assert sorted(Path(f).name for f in got["figures"]) == sorted(
        f"{n}.svg" for n in ("trajectories", "distances", "tracking", "links", "control")
    )
    assert all(Path(f).read_text().lstrip().startswith("<?xml") for f in got["figures"])
    human = _cli("report", npz, "--out", tmp_path / "rep2")
    assert human.returncode == 0, human.stderr
    assert (
        "  inputs               seed 0; --set run.T=3; --set run.on_agent_loss=continue; "
        "fault loss all links [0, end) p=0.2; fault kill follower 4 t=1; "
        "fault restart follower 4 t=2" in human.stdout
    )
    assert "  link down edge-ticks range 0, fault " in human.stdout, human.stdout


def test_report_in_pdf(run_log: dict[str, Any], tmp_path: Path) -> None:
    proc = _cli("report", run_log["log"], "--out", tmp_path / "pdf", "--format", "pdf", "--json")
    assert proc.returncode == 0, proc.stderr
    figures = _last_json(proc.stdout)["figures"]
    assert len(figures) == 5 and all(Path(f).read_bytes()[:5] == b"%PDF-" for f in figures)


def test_a_trajectory_without_its_scenario_is_refused_in_one_line(tmp_path: Path) -> None:
    from formation.orchestrator import simulate

    old = tmp_path / "old.npz"
    simulate("paper-example-1", overrides=["run.T=0.1"]).trajectory.save(
        old
    )  # no meta: as older versions wrote
    proc = _cli("report", old, "--out", tmp_path / "x")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [
        (
            f"formation: error: {old}: a trajectory file without its scenario "
            "(written by an older version); write it again with --trajectory, "
            "or report the run's log"
        )
    ]


def test_trajectory_snapshots_are_named_in_the_legend_not_on_the_plot(
    run_log: dict[str, Any],
) -> None:
    """The formation at each snapshot time is named once in the legend (labels drawn next to
    the formations overlapped where the formation passes close to where it was)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from formation.analysis.report import _snapshot_ticks, fig_trajectories, load_run

    run = load_run(run_log["log"])
    fig = fig_trajectories(plt, [run])
    ax = fig.axes[0]
    names = [t.get_text() for t in ax.get_legend().get_texts()]
    times = [f"formation at t = {run.traj.t[k]:g} s" for k in _snapshot_ticks(run.traj)]
    assert [n for n in names if n.startswith("formation at")] == times and len(times) == 4
    assert not ax.texts  # no label drawn on the plot itself
    plt.close(fig)
