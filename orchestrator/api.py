"""The Python API: ``simulate`` (in-process reference) and ``run`` (distributed), for notebooks.

>>> from orchestrator import simulate
>>> res = simulate("paper-example-1", overrides=["control.ca=false"])
>>> res.metrics.min_pair, res.trajectory.p.shape
([2, 3], (6001, 5, 2))

``simulate`` runs one of two engines, bit-equal to each other (``tests/test_fastref.py``):
``engine="scalar"``, the node cores in one loop, one ``agent.law.follower_step`` per follower
(``simulation.reference``), or ``engine="batch"``, every follower at once on arrays
(``agent.law_batch``, ``simulation.batch``); ``engine="auto"`` (the default, also the CLI's)
picks the batch engine from ``AUTO_BATCH_MIN_N`` followers on, when it models the scenario.

The CLI (``formation simulate``, ``formation run``) is a thin layer over these functions.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from analysis.metrics import Metrics, compute_metrics
from contract.errors import UserError
from contract.hosts import load_inventory
from contract.keys import Keys
from contract.scenario import Scenario, load_scenario
from contract.trajectory import Trajectory
from simulation.batch import BatchUnsupported, run_batch, unsupported
from simulation.reference import ReferenceOutcome, run_reference
from transport.net import ZenohOptions

if TYPE_CHECKING:  # the recording options load only with a recorded run
    from orchestrator.recording import RecordOptions

Progress = Callable[[int, int], None]

ENGINES = ("auto", "scalar", "batch")
# engine="auto" runs the batch engine from this many followers on (it is bit-equal to the
# scalar one, tests/test_fastref.py; below this the scalar engine is as quick).
AUTO_BATCH_MIN_N = 20
_RUNNERS: dict[str, Callable[..., ReferenceOutcome]] = {"scalar": run_reference, "batch": run_batch}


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


def choose_engine(scenario: Scenario, engine: str = "auto") -> str:
    """The engine ``simulate`` runs: "scalar" or "batch".

    "auto": the batch engine from ``AUTO_BATCH_MIN_N`` followers on when it models the scenario
    (``simulation.batch.unsupported``), else the scalar one. "batch" on a scenario it does not
    model raises :class:`simulation.batch.BatchUnsupported`; another name, ``UserError``
    (both exit code 2 from the CLI)."""
    if engine not in ENGINES:
        raise UserError(f"engine {engine!r}: expected one of {', '.join(ENGINES)}")
    if engine == "auto":
        batch = scenario.n >= AUTO_BATCH_MIN_N and unsupported(scenario) is None
        return "batch" if batch else "scalar"
    if engine == "batch":
        reason = unsupported(scenario)
        if reason is not None:
            raise BatchUnsupported(f"engine batch: {reason}; use the scalar engine "
                                   "(--engine scalar)")
    return engine


def simulate(
    scenario: str | Path | Scenario | None = None,
    overrides: Sequence[str] = (),
    progress: Progress | None = None,
    trajectory: str | Path | None = None,
    faults: Sequence[str] = (),
    engine: str = "auto",
) -> RunResult:
    """Run a scenario in this process (the reference every distributed run must equal).

    ``engine``: "scalar", "batch" or "auto" (``choose_engine``); the results are the same bits
    either way, and ``info["engine"]`` (the ``--json`` summary's ``engine``) says which ran."""
    sc = load_scenario(scenario, overrides, faults)
    chosen = choose_engine(sc, engine)
    start = time.perf_counter()
    outcome = _RUNNERS[chosen](sc, progress=progress)
    wall = time.perf_counter() - start
    traj = outcome.trajectory
    if trajectory is not None:
        traj.save(trajectory)
    return RunResult(
        scenario=sc,
        metrics=compute_metrics(traj, sc, outcome.events),
        trajectory=traj,
        wall_s=wall,
        info={"engine": chosen},
        aborted=outcome.aborted,
    )


def run(
    scenario: str | Path | Scenario | None = None,
    overrides: Sequence[str] = (),
    faults: Sequence[str] = (),
    progress: Progress | None = None,
    trajectory: str | Path | None = None,
    zenoh: ZenohOptions | None = None,
    join_timeout_s: float | None = None,
    run_id: str | None = None,
    on_started: Callable[[list[int], Keys], None] | None = None,
    on_running: Callable[[Keys, float], None] | None = None,
    record: RecordOptions | str | Path | None = None,
    hosts: str | Path | None = None,
    manual: Sequence[int] = (),
    allow_version_mismatch: bool = False,
) -> RunResult:
    """Run a scenario as separate OS processes over Zenoh (world, leader, one per follower).

    ``record``: an ``orchestrator.recording.RecordOptions`` (or a path for the MCAP file) to
    record the run (and/or show it live); the summary then has ``recording``,
    ``messages_sent``, ``messages_recorded`` and ``messages_lost`` (docs/logs.md).

    ``hosts``: an inventory file placing the processes on hosts (else the scenario's [hosts]);
    ``manual``: follower ids that someone starts by hand (``formation agent ...``).
    ``allow_version_mismatch``: let processes whose sources differ from this one's join (warned).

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
        allow_version_mismatch=allow_version_mismatch,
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
        "links": sc.run.links,
        # network links: per path "j->i", the ticks follower i's law went without j's data
        "network_drops": info.get("network_drops", {}),
        # as the receivers counted them: link-ticks whose neighbour data did not reach a law, by cause
        "unheard_by_cause": info.get("unheard_by_cause", {}),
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
