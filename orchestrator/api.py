"""The Python API: ``simulate`` (in-process reference) and ``run`` (distributed), for notebooks.

>>> from orchestrator import simulate
>>> res = simulate("paper-example-1", overrides=["control.ca=false"])
>>> res.metrics.min_pair, res.trajectory.p.shape
([2, 3], (6001, 5, 2))

The CLI (``formation simulate``, ``formation run``) is a thin layer over these functions.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from analysis.metrics import Metrics, compute_metrics, fast_metrics
from contract.hosts import load_inventory
from contract.scenario import Scenario, load_scenario
from contract.trajectory import Trajectory
from simulation.batch import run_fast
from simulation.reference import run_reference
from transport.net import ZenohOptions

Progress = Callable[[int, int], None]


@dataclass
class RunResult:
    """A finished run: its scenario, metrics, trajectory and how it went."""

    scenario: Scenario
    metrics: Metrics
    trajectory: Trajectory
    wall_s: float
    mode: str = "simulate"
    info: dict[str, Any] = field(default_factory=dict)
    aborted: str | None = None  # why the run ended early (a follower lost under "abort")

    def summary(self) -> dict[str, Any]:
        """The metrics object of ``--json``: the metrics plus wall time and run information."""
        out = self.metrics.as_dict()
        out["wall_s"] = round(self.wall_s, 6)
        out["aborted"] = self.aborted
        out.update(self.info)
        return out


def simulate(
    scenario: str | Path | Scenario | None = None,
    overrides: Sequence[str] = (),
    progress: Progress | None = None,
    trajectory: str | Path | None = None,
    faults: Sequence[str] = (),
) -> RunResult:
    """Run a scenario in this process (the reference every distributed run must equal)."""
    sc = load_scenario(scenario, overrides, faults)
    start = time.perf_counter()
    outcome = run_reference(sc, progress=progress)
    wall = time.perf_counter() - start
    traj = outcome.trajectory
    if trajectory is not None:
        traj.save(trajectory)
    return RunResult(
        scenario=sc,
        metrics=compute_metrics(traj, sc, outcome.events),
        trajectory=traj,
        wall_s=wall,
        aborted=outcome.aborted,
    )


def simulate_fast(
    scenario: str | Path | Scenario | None = None,
    overrides: Sequence[str] = (),
    progress: Progress | None = None,
    trajectory: str | Path | None = None,
    faults: Sequence[str] = (),
) -> Any:
    """``simulate`` on the batch engine: a RunResult with the same numbers."""
    sc = load_scenario(scenario, overrides, faults)
    start = time.perf_counter()
    outcome = run_fast(sc, progress=progress)
    wall = time.perf_counter() - start
    traj = outcome.trajectory
    if trajectory is not None:
        traj.save(trajectory)
    return RunResult(scenario=sc, metrics=fast_metrics(traj, sc, outcome.events), trajectory=traj,
                     wall_s=wall, aborted=outcome.aborted)


def run(
    scenario: str | Path | Scenario | None = None,
    overrides: Sequence[str] = (),
    faults: Sequence[str] = (),
    progress: Progress | None = None,
    trajectory: str | Path | None = None,
    zenoh: ZenohOptions | None = None,
    join_timeout_s: float | None = None,
    run_id: str | None = None,
    on_started: Callable[[list[int], Any], None] | None = None,
    on_running: Callable[[Any, float], None] | None = None,
    record: Any = None,
    hosts: str | Path | None = None,
    manual: Sequence[int] = (),
) -> RunResult:
    """Run a scenario as separate OS processes over Zenoh (world, leader, one per follower).

    ``record``: an ``orchestrator.recording.RecordOptions`` (or a path for the MCAP file) to
    record the run (and/or show it live); the summary then has ``recording``,
    ``messages_sent``, ``messages_recorded`` and ``messages_lost`` (docs/logs.md).

    ``hosts``: an inventory file placing the processes on hosts (else the scenario's [hosts]);
    ``manual``: follower ids that someone starts by hand (``formation agent ...``).

    Raises :class:`contract.errors.RunFailed` (with ``exit_code``) when the run does
    not complete: 3 when a process does not join in time, 4 when a follower is lost.
    """
    from orchestrator.distributed import run_distributed

    sc = load_scenario(scenario, overrides, faults)
    if record is not None and not hasattr(record, "active"):  # recording: a bare path
        from orchestrator.recording import RecordOptions

        record = RecordOptions(path=Path(record))
    start = time.perf_counter()
    outcome = run_distributed(
        sc, zenoh=zenoh, progress=progress, run_id=run_id, join_timeout_s=join_timeout_s,
        on_started=on_started, on_running=on_running, recording=record,
        placement=None if hosts is None else load_inventory(str(hosts), sc.n), manual=manual,
    )
    wall = time.perf_counter() - start
    if trajectory is not None:
        outcome.trajectory.save(trajectory)
    info = outcome.info
    loop = info.get("loop_wall_s") or 0.0
    summary_info = {
        "ticks_per_s": round(sc.run.ticks / loop, 2) if loop else None,
        "startup_s": info.get("startup_s"),
        "messages_dropped": info.get("messages_dropped", 0),
        "messages_dropped_by_cause": info.get("messages_dropped_by_cause", {}),
        "processes": info.get("processes", {}),
    }
    if "recording" in info:  # recording: where, and whether every message made it
        for key in ("recording", "messages_sent", "messages_recorded", "messages_lost", "lost_by_key",
                    "recording_complete", "recording_error", "unverified", "scene_frames", "recorder_cpu_s",
                    "log_messages_total"):
            if key in info:
                summary_info[key] = info[key]
    return RunResult(
        scenario=sc,
        metrics=compute_metrics(outcome.trajectory, sc, info.get("events", [])),
        trajectory=outcome.trajectory,
        wall_s=wall,
        mode="run",
        info=summary_info,
        aborted=info.get("aborted"),
    )
