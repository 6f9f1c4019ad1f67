"""Memory bounded whatever the run's length (docs/architecture.md, "Memory"; docs/benchmarks.md,
"Memory over a long run").

The world streams its trajectory to a file (``contract/trajectory_stream.py``): read back, it is
the reference's to the bit, whole or cut by an abort, across block boundaries. The long test
runs the world's and the recorder's cores in this process (``tests/inprocess_run.py``: the
node cores over a fake transport, the recorder writing a real MCAP file) for tens of thousands
of ticks and holds their resident set (RSS, /proc/self/statm: tracemalloc does not see an
array's pages being touched) within a stated bound after warm-up.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from formation.contract.errors import UserError
from formation.contract.scenario import Scenario, load_scenario
from formation.contract.segments import SplitRule
from formation.contract.trajectory_stream import TrajectoryStream, read_trajectory, row_dtype
from formation.simulation.reference import InProcess, _Aborted, run_reference
from formation.world.core import WorldCore
from formation.world.tick import run_ticks
from tests.helpers import FORMATION, assert_same_trajectory, no_orphans  # noqa: F401 (fixture)
from tests.inprocess_run import InProcessRun

_PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_mib() -> float:
    """This process's resident set now (/proc/self/statm), MiB."""
    return int(Path("/proc/self/statm").read_text().split()[1]) * _PAGE / 2**20


def _streamed(sc: Scenario, path: Path | None, block_rows: int) -> tuple[TrajectoryStream, int]:
    """The reference's tick sequence recorded into a stream of ``block_rows`` rows a block; the
    stream (closed) and the rows it holds."""
    world = WorldCore(sc)
    itemsize = row_dtype(sc.n, sc.dim, len(sc.topology.edges)).itemsize
    stream = TrajectoryStream(
        path, sc.run.ticks, sc.n, sc.dim, sc.topology.edges, block_bytes=block_rows * itemsize
    )
    assert stream.rows_in_memory == block_rows
    try:
        run_ticks(world, stream, InProcess(sc, world, None, None))
    except _Aborted:
        pass
    stream.close(world.k + 1)
    return stream, world.k + 1


@pytest.mark.fast
@pytest.mark.parametrize("block_rows", [1, 7, 100, 1000])
def test_a_streamed_trajectory_is_the_references_bit_for_bit(
    tmp_path: Path, block_rows: int
) -> None:
    sc = load_scenario("faults-partition", ["run.T=1"])  # links down and up again: link states
    path = tmp_path / "trajectory.npy"
    stream, rows = _streamed(sc, path, block_rows)
    assert rows == sc.run.ticks + 1 and stream.written == rows
    assert_same_trajectory(read_trajectory(path, sc.topology.edges), run_reference(sc).trajectory)
    assert np.load(path).shape == (rows,)  # a plain .npy: numpy reads it without this module


@pytest.mark.fast
@pytest.mark.parametrize("block_rows", [1, 10, 64])
def test_a_run_cut_by_an_abort_is_the_references_cut_run(tmp_path: Path, block_rows: int) -> None:
    sc = load_scenario(
        "paper-example-1",
        ["run.T=1", 'run.on_agent_loss="abort"'],
        ["kill follower=3 t=0.63"],
    )
    ref = run_reference(sc)
    assert ref.aborted is not None
    path = tmp_path / "trajectory.npy"
    _, rows = _streamed(sc, path, block_rows)
    assert rows == 64  # states 0..63, controls 0..62
    assert_same_trajectory(read_trajectory(path, sc.topology.edges), ref.trajectory)


@pytest.mark.fast
def test_a_stream_holds_one_block_and_writes_nothing_without_a_path() -> None:
    sc = load_scenario("paper-example-1", ["run.T=2"])
    stream, rows = _streamed(sc, None, 16)
    assert stream.written == rows and stream.block.shape == (16,)


@pytest.mark.fast
def test_a_trajectory_file_the_world_never_closed_is_refused_naming_it(tmp_path: Path) -> None:
    sc = load_scenario("paper-example-1", ["run.T=1"])
    path = tmp_path / "trajectory.npy"
    stream = TrajectoryStream(path, sc.run.ticks, sc.n, sc.dim, sc.topology.edges, 4096)
    world = WorldCore(sc)
    for k in range(30):  # some blocks written, the header still says ticks + 1 rows
        stream.record_state(k, k * sc.run.dt, world, np.zeros(2), np.zeros(2))
    assert stream.written > 0 and stream._fh is not None
    stream._fh.flush()  # what a killed world leaves
    with pytest.raises(UserError, match=r"trajectory\.npy: cannot read the world's trajectory"):
        read_trajectory(path, sc.topology.edges)


@pytest.mark.fast
def test_the_in_process_recorded_run_loses_nothing_and_equals_the_reference(
    tmp_path: Path,
) -> None:
    """The harness of the long test, short: the world's node, its relay to the recorder, the
    followers and the leader over fakes; the log complete, the trajectory the reference's."""
    sc = load_scenario("paper-example-1", ["run.T=1"])
    run = InProcessRun(sc, tmp_path / "run.mcap", tmp_path / "trajectory.npy")
    summary = run.run()
    assert summary is not None and summary["messages_lost"] == 0
    assert summary["metrics_messages"] == sc.run.ticks + 1
    assert_same_trajectory(
        read_trajectory(tmp_path / "trajectory.npy", sc.topology.edges),
        run_reference(sc).trajectory,
    )


# The long run: N = 5 (paper-example-1), recorded with the default recorder (foxglove-sdk's writer
# and the scene when installed), the trajectory streamed to a file. RSS is read after every
# SAMPLE_EVERY ticks; from WARM_UP on it may rise by at most GROWTH_MIB in all. Without the
# stream the world's trajectory alone grows by 470 B a tick (7.2 MiB over these 16,000 ticks);
# without a bound on a file's chunks the recorder's chunk indexes, which its writer keeps for
# the file's summary, by about 90 B a tick (1.6 MiB measured: docs/architecture.md, "Memory";
# docs/benchmarks.md, "Memory over a long run"). The run's 2,400 chunks would not reach the
# default bound (4,096 chunks a file), so the test bounds a file at SEGMENT_CHUNKS: the same
# rotation, five times (0.3 MiB of growth measured, flat from tick 8,000).
LONG_TICKS = 20_000
WARM_UP = 4_000
SAMPLE_EVERY = 1_000
SEGMENT_CHUNKS = 512  # about 0.5 MiB of chunk indexes at most
GROWTH_MIB = 1.0


@pytest.mark.slow
@pytest.mark.timeout(600)  # 20,000 in-process ticks, recorded: 30 s of CPU, 250 s at a load of 25
def test_the_world_and_the_recorder_hold_their_memory_over_a_long_run(tmp_path: Path) -> None:
    sc = load_scenario("paper-example-1", [f"run.T={LONG_TICKS / 100:g}"])
    assert sc.run.ticks == LONG_TICKS
    run = InProcessRun(
        sc, tmp_path / "run.mcap", tmp_path / "trajectory.npy", SplitRule(chunks=SEGMENT_CHUNKS)
    )
    samples: list[tuple[int, float]] = []
    started = time.monotonic()

    def after_tick(k: int) -> None:
        if (k + 1) % SAMPLE_EVERY == 0:
            samples.append((k + 1, rss_mib()))

    summary = run.run(after_tick)
    assert summary is not None and summary["messages_lost"] == 0
    after = [rss for k, rss in samples if k >= WARM_UP]
    growth = max(after) - after[0]
    table = ", ".join(f"{k}: {rss:.1f}" for k, rss in samples)
    assert growth <= GROWTH_MIB, (
        f"RSS grew by {growth:.1f} MiB after tick {WARM_UP} (bound {GROWTH_MIB} MiB) in "
        f"{time.monotonic() - started:.0f} s; RSS (MiB) by tick: {table}"
    )
    assert (tmp_path / "trajectory.npy").stat().st_size > LONG_TICKS * 400  # it went to disk
    assert len(summary["segments"]) >= 4, summary["segments"]  # the recorder rotated its files


# ``formation bench --soak``: bad flags are one line and exit 2; a short soak samples every process.


@pytest.mark.fast
@pytest.mark.parametrize(
    ("argv", "said"),
    [
        (["--soak", "0"], "--soak 0: must be >= 1 tick"),
        (["--soak", "100", "--n", "5,20"], "--soak runs one N"),
        (["--soak", "100", "--every", "0"], "--every 0: must be > 0 seconds"),
        (["--soak", "100", "--scale"], "--scale does not go with --soak"),
        (["--every", "2"], "--every goes with --soak"),
    ],
)
def test_soak_flags_that_do_not_fit_are_one_line_and_exit_2(
    argv: list[str], said: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from formation.cli.main import main

    assert main(["bench", *argv]) == 2
    err = capsys.readouterr().err
    assert said in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.processes
def test_a_short_soak_samples_every_process_of_the_recorded_run(tmp_path: Path) -> None:
    import json
    import subprocess

    proc = subprocess.run(
        [*FORMATION, "bench", "--soak", "400", "--every", "0.5", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    names = {"orchestrator", "world", "leader", "recorder", *(f"agent {i}" for i in range(1, 6))}
    names.add("fork server")  # forks the local children (docs/architecture.md)
    seen = set().union(*(s["rss_mib"] for s in report["samples"]))
    assert names <= seen, (sorted(seen), proc.stderr)
    assert report["messages_lost"] == 0 and report["log_chunks"] > 0
    assert "MiB/hour" in proc.stdout and "RSS MiB:" in proc.stderr
