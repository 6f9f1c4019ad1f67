"""The Python API: ``simulate`` (in-process reference) and ``run`` (distributed), for notebooks.

>>> from orchestrator import simulate
>>> res = simulate("paper-example-1", overrides=["control.ca=false"])
>>> res.metrics.min_pair, res.trajectory.p.shape
([2, 3], (6001, 5, 2))

``simulate`` runs one of two engines, bit-equal to each other (``tests/test_batch_engine.py``):
``engine="scalar"``, the node cores in one loop, one ``agent.law.follower_step`` per follower
(``simulation.reference``), or ``engine="batch"``, every follower at once on arrays
(``agent.law_batch``, ``simulation.batch``); ``engine="auto"`` (the default, also the CLI's)
picks the batch engine from ``AUTO_BATCH_MIN_N`` followers on, when it models the scenario.

The CLI (``formation simulate``, ``formation run``) is a thin layer over these functions. Every
result has one row (``RunResult.row()``, ``failure_row``, ``flatten_row`` for CSV), the object
every ``--json`` prints last; docs/results.md defines each of its fields.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from formation.analysis.metrics import METRIC_KEYS, Metrics, compute_metrics, lost_followers
from formation.analysis.theorem import check_theorem1
from formation.contract.errors import RunFailed, UserError
from formation.contract.hosts import load_inventory
from formation.contract.keys import Keys
from formation.contract.scenario import Scenario, load_scenario
from formation.contract.trajectory import Trajectory
from formation.simulation.batch import BatchUnsupported, run_batch, unsupported
from formation.simulation.reference import ReferenceOutcome, run_reference
from formation.transport.options import ZenohOptions

if TYPE_CHECKING:  # the recording options load only with a recorded run
    from formation.orchestrator.recording import RecordOptions

Progress = Callable[[int, int], None]

EXIT_ABORTED = 4  # a follower lost under on_agent_loss = "abort"
EXIT_RECORDING_INCOMPLETE = 5  # the run completed, its log did not

ENGINES = ("auto", "scalar", "batch")
# engine="auto" runs the batch engine from this many followers on (it is bit-equal to the
# scalar one, tests/test_batch_engine.py; below this the scalar engine is as quick).
AUTO_BATCH_MIN_N = 20
_RUNNERS: dict[str, Callable[..., ReferenceOutcome]] = {"scalar": run_reference, "batch": run_batch}


ROW_SCHEMA = "formation.result/1"
COMMANDS = ("simulate", "run", "report", "info")
# The keys of every result row, in this order (docs/results.md defines each). Every row has all of
# them, null where a command does not get that far or does not apply; a command may add its own
# after them (report: its figures; info: the log's channels).
INPUT_KEYS = (
    "scenario",
    "source",
    "seed",
    "overrides",
    "faults",
    "dt",
    "T",
    "ticks",
    "n",
    "dim",
    "links",
)
BUILD_KEYS = ("version", "commit", "sources")
RUN_KEYS = (
    "run_id",
    "wall_s",
    "aborted",
    "theorem1",
    "ticks_per_s",
    "startup_s",
    "messages_dropped",
    "messages_dropped_by_cause",
    "processes",
    "bit_comparable",
    "logs",
    "network_drops",
    "unheard_by_cause",
    "cpu_saturated_ticks",
    "cpu_measured_ticks",
    "cpu_max_stall_share",
    "network_drops_while_saturated",
    "cpu_saturation_warning",
    "neighbour_lateness_ms",
    "conflicts",
)
_SATURATION_KEYS = (
    "cpu_saturated_ticks",
    "cpu_measured_ticks",
    "cpu_max_stall_share",
    "network_drops_while_saturated",
)


def saturation_warning(info: dict[str, Any]) -> str | None:
    """The one warning line when network drops came at CPU-saturated ticks (world/saturation.py)."""
    from formation.world.saturation import Saturation

    figures = Saturation(
        measured_ticks=info.get("cpu_measured_ticks") or 0,
        saturated_ticks=info.get("cpu_saturated_ticks") or 0,
        network_drops=sum((info.get("network_drops") or {}).values()),
        drops_while_saturated=info.get("network_drops_while_saturated") or 0,
    )
    return figures.warning()


# the world's counts in a row (its result.json): null in the row of a run it wrote none for
_WORLD_COUNTS = (
    "messages_dropped",
    "messages_dropped_by_cause",
    "network_drops",
    "unheard_by_cause",
    "neighbour_lateness_ms",
)
RECORDING_KEYS = (
    "recording",
    "recording_complete",
    "recording_error",
    "messages_sent",
    "messages_recorded",
    "messages_lost",
    "lost_by_key",
    "unverified",
    "scene_frames",
    "recorder_cpu_s",
    "log_messages_total",
    "recording_dropped_by_cause",
)
ROW_KEYS = (
    "schema",
    "command",
    "mode",
    "engine",
    *INPUT_KEYS,
    *BUILD_KEYS,
    "platform",
    "exit_code",
    "error",
    *METRIC_KEYS,
    *RUN_KEYS,
    *RECORDING_KEYS,
)


@dataclass
class RunResult:
    """A finished run: its scenario, metrics, trajectory and how it went.

    ``row()`` is its result row, the object ``--json`` prints last (docs/results.md)."""

    scenario: Scenario
    metrics: Metrics
    trajectory: Trajectory
    wall_s: float
    mode: str = "simulate"
    info: dict[str, Any] = field(default_factory=dict)
    aborted: str | None = None  # why the run ended early (a follower lost under "abort")
    exit_code: int = 0
    error: str | None = None

    def row(self, command: str | None = None) -> dict[str, Any]:
        """The result row: inputs, build, outcome, every metric, run information; strict JSON
        (no NaN or Infinity: null). ``command`` defaults to the mode ("simulate" or "run")."""
        values: dict[str, Any] = {
            **self.metrics.as_dict(),
            "wall_s": round(self.wall_s, 6),
            "aborted": self.aborted,
            **self.info,
        }
        return make_row(
            self.scenario,
            command or self.mode,
            self.mode,
            self.exit_code,
            self.error if self.error is not None else self.aborted,
            values,
        )

    def to_dataset(self) -> Any:
        """The trajectory as an ``xarray.Dataset``: p, v, p0hat, v0hat (t, follower, axis), u
        (t_u, follower, axis), p0, v0 (t, axis), link_state and link_up (t, edge), active
        (t, follower); the row in ``attrs`` (needs the ``xarray`` extra)."""
        from formation.analysis.dataset import trajectory_dataset

        return trajectory_dataset(self.trajectory, self.scenario, self.row())


def scenario_inputs(scenario: Scenario) -> dict[str, Any]:
    """What a row echoes of its scenario, in real types: name, source file, seed, the ``--set``
    overrides applied, the parsed faults, dt, T, ticks planned, n, dim, and ``run.links``."""
    run = scenario.run
    source = scenario.source
    return {
        "scenario": scenario.name,
        "source": None if source.startswith("<") else source,  # "<scenario>": built in memory
        "seed": int(run.seed),
        "overrides": list(scenario.overrides),
        "faults": [f.as_dict() for f in scenario.faults],
        "dt": float(run.dt),
        "T": float(run.T),
        "ticks": int(run.ticks),
        "n": scenario.n,
        "dim": scenario.dim,
        "links": run.links,
    }


def make_row(
    scenario: Scenario | None,
    command: str,
    mode: str | None,
    exit_code: int,
    error: str | None,
    values: dict[str, Any] | None = None,
    /,
    **inputs: Any,
) -> dict[str, Any]:
    """A result row: every key of ``ROW_KEYS`` (null unless given), then any other key of
    ``values``; the inputs from ``scenario`` when there is one, else from ``inputs``."""
    if command not in COMMANDS:
        raise ValueError(f"command {command!r}: expected one of {', '.join(COMMANDS)}")
    from formation.contract.fingerprint import platform_info
    from formation.contract.version import build_info

    row: dict[str, Any] = dict.fromkeys(ROW_KEYS)
    row.update(schema=ROW_SCHEMA, command=command, mode=mode)
    if scenario is not None:
        row.update(scenario_inputs(scenario))
        row["theorem1"] = check_theorem1(scenario).as_dict()
    for key, value in inputs.items():
        if key not in INPUT_KEYS:
            raise TypeError(f"failure_row: {key!r} is not an input ({', '.join(INPUT_KEYS)})")
        row[key] = value
    row.update(build_info().as_dict())
    row["platform"] = platform_info().as_dict()  # where these numbers were computed (or read)
    row.update(values or {})
    row["exit_code"] = int(exit_code)
    row["error"] = None if error is None else one_line(error)
    return strict(row)


def failure_row(
    scenario: Scenario | None,
    command: str,
    mode: str | None,
    exit_code: int,
    error: str,
    /,
    **inputs: Any,
) -> dict[str, Any]:
    """The row of a run that failed before it had a result: every metric null. ``scenario`` is
    None when it did not load (then give what is known as ``inputs``: ``scenario="x.toml"``...)."""
    return make_row(scenario, command, mode, exit_code, error, None, **inputs)


def one_line(text: str) -> str:
    """An error message as one line."""
    return " ".join(str(text).split())


def strict(value: Any) -> Any:
    """``value`` in JSON's own types, with every NaN or Infinity as None: ``json.dumps(...,
    allow_nan=False)`` takes it (numpy scalars become Python numbers, tuples lists)."""
    if isinstance(value, dict):
        return {str(k): strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def flatten_row(row: dict[str, Any]) -> dict[str, Any]:
    """A row with only scalar values, for CSV: nested dicts flattened with "."
    (``link_down_edge_ticks.range``, ``connectivity.any.disconnected_ticks``), lists as compact
    JSON strings (``overrides``, ``faults``, ``min_pair``); None stays None (an empty cell)."""
    out: dict[str, Any] = {}

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, dict) and value:
            for k, v in value.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        elif isinstance(value, dict):
            out[prefix] = "{}"
        elif isinstance(value, (list, tuple)):
            out[prefix] = json.dumps(strict(value), separators=(",", ":"), allow_nan=False)
        else:
            out[prefix] = value

    for key, value in row.items():
        walk(key, value)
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
            raise BatchUnsupported(
                f"engine batch: {reason}; use the scalar engine (--engine scalar)"
            )
    return engine


def simulate(
    scenario: str | Path | Scenario | None = None,
    *,
    overrides: Sequence[str] = (),
    faults: Sequence[str] = (),
    trajectory: str | Path | None = None,
    progress: Progress | None = None,
    engine: str = "auto",
) -> RunResult:
    """Run a scenario in this process (the reference every distributed run must equal).

    The options are keyword-only and come in the order ``run`` takes them: ``overrides``
    (``--set``), ``faults`` (``--fault``), ``trajectory`` (a ``.npz`` path), ``progress`` (a
    callable of (tick, ticks)), then this mode's own: ``engine``, "scalar", "batch" or "auto"
    (``choose_engine``); the results are the same bits either way, and the row's ``engine``
    says which ran."""
    sc = load_scenario(scenario, overrides, faults)
    chosen = choose_engine(sc, engine)
    start = time.perf_counter()
    outcome = _RUNNERS[chosen](sc, progress=progress)
    wall = time.perf_counter() - start
    traj = outcome.trajectory
    if trajectory is not None:
        traj.save(trajectory, trajectory_meta(sc, "simulate", chosen, outcome.events))
    return RunResult(
        scenario=sc,
        metrics=compute_metrics(traj, sc, outcome.events),
        trajectory=traj,
        wall_s=wall,
        info={"engine": chosen},
        aborted=outcome.aborted,
        exit_code=EXIT_ABORTED if outcome.aborted else 0,
        error=None
        if outcome.aborted is None
        else f'{outcome.aborted}; the run was aborted (on_agent_loss = "abort")',
    )


def run(
    scenario: str | Path | Scenario | None = None,
    *,
    overrides: Sequence[str] = (),
    faults: Sequence[str] = (),
    trajectory: str | Path | None = None,
    progress: Progress | None = None,
    record: RecordOptions | str | Path | None = None,
    hosts: str | Path | None = None,
    manual: Sequence[int] = (),
    zenoh: ZenohOptions | None = None,
    join_timeout_s: float | None = None,
    run_id: str | None = None,
    on_started: Callable[[list[int], Keys], None] | None = None,
    on_running: Callable[[Keys, float], None] | None = None,
    allow_version_mismatch: bool = False,
    allow_platform_mismatch: bool = False,
) -> RunResult:
    """Run a scenario as separate OS processes over Zenoh (world, leader, one per follower).

    The options are keyword-only; the first four are ``simulate``'s, in its order
    (``overrides``, ``faults``, ``trajectory``, ``progress``), then this mode's own.

    ``record``: an ``orchestrator.recording.RecordOptions`` (or a path for the MCAP file) to
    record the run (and/or show it live); the row then has ``recording``,
    ``messages_sent``, ``messages_recorded`` and ``messages_lost`` (docs/logs.md), and a run
    whose log is incomplete has ``exit_code`` 5 and its ``error``, with its whole result.

    ``hosts``: an inventory file placing the processes on hosts (else the scenario's [hosts]);
    ``manual``: follower ids that someone starts by hand (``formation agent ...``).
    ``allow_version_mismatch``: let processes whose sources differ from this one's join (warned)
    when they speak its wire version; ``allow_platform_mismatch``: let processes on another
    platform join (warned); either makes the row's ``bit_comparable`` false.

    Raises :class:`contract.errors.RunFailed` (with ``exit_code`` and ``run_id``) when the run
    does not complete: 1 when a process fails, 3 when a process does not join in time, 4 when a
    follower is lost, 5 when the recorder stopped under ``record.on_stall = "abort"``; its
    ``row_values`` hold what the run got to (``failed_run_values``), and ``make_row(scenario,
    "run", "run", exc.exit_code, str(exc), exc.row_values)`` is its row.
    """
    from formation.orchestrator.distributed import make_run_id, run_distributed

    sc = load_scenario(scenario, overrides, faults)
    run_id = run_id or make_run_id(sc.name)
    if record is not None and not hasattr(record, "active"):  # recording: a bare path
        from formation.orchestrator.recording import RecordOptions

        record = RecordOptions(path=Path(record))
    start = time.perf_counter()
    try:
        outcome = run_distributed(
            sc,
            zenoh=zenoh,
            progress=progress,
            run_id=run_id,
            join_timeout_s=join_timeout_s,
            on_started=on_started,
            on_running=on_running,
            recording=record,
            inventory=None if hosts is None else load_inventory(str(hosts), sc.n),
            manual=manual,
            allow_version_mismatch=allow_version_mismatch,
            allow_platform_mismatch=allow_platform_mismatch,
        )
    except RunFailed as exc:
        exc.run_id = run_id  # type: ignore[attr-defined]  # for the failure's row
        exc.row_values = failed_run_values(sc, exc, run_id, time.perf_counter() - start)
        raise
    wall = time.perf_counter() - start
    info = outcome.info
    if trajectory is not None:
        outcome.trajectory.save(
            trajectory, trajectory_meta(sc, "run", "distributed", info.get("events", []), run_id)
        )
    summary_info = run_values(sc, run_id, info)
    if summary_info["cpu_saturation_warning"]:
        print(f"formation run: warning: {summary_info['cpu_saturation_warning']}", file=sys.stderr)
    error = recording_problem(summary_info)
    return RunResult(
        scenario=sc,
        metrics=compute_metrics(outcome.trajectory, sc, info.get("events", [])),
        trajectory=outcome.trajectory,
        wall_s=wall,
        mode="run",
        info=summary_info,
        aborted=info.get("aborted"),
        exit_code=EXIT_RECORDING_INCOMPLETE if error else 0,
        error=error,
    )


def run_values(scenario: Scenario, run_id: str, info: dict[str, Any]) -> dict[str, Any]:
    """A distributed run's own fields of its row (``RUN_KEYS``, and the recording's when it was
    recorded) from what the orchestrator collected (``info``)."""
    loop = info.get("loop_wall_s") or 0.0
    values = {
        "engine": "distributed",
        "run_id": run_id,
        "ticks_per_s": round(scenario.run.ticks / loop, 2) if loop else None,
        "startup_s": info.get("startup_s"),
        "messages_dropped": info.get("messages_dropped", 0),
        "messages_dropped_by_cause": info.get("messages_dropped_by_cause", {}),
        "processes": info.get("processes", {}),
        "bit_comparable": info.get("bit_comparable"),
        "logs": info.get("logs"),
        # network links: per path "j->i", the ticks follower i's law went without j's data
        "network_drops": info.get("network_drops", {}),
        # as the receivers counted them: link-ticks whose neighbour data did not reach a law, by
        # cause
        "unheard_by_cause": info.get("unheard_by_cause", {}),
        # the world's host: ticks whose CPU was saturated, network drops then (docs/results.md)
        **{key: info.get(key) for key in _SATURATION_KEYS},
        "cpu_saturation_warning": saturation_warning(info),
        # network links: per path "j->i", the data that came after i's inbox, how late (ms)
        "neighbour_lateness_ms": info.get("neighbour_lateness_ms", {}),
        # network links: two different messages for one (sender, tick), where each came in (with
        # emulated links the first stops the run: docs/architecture.md, "Threat model")
        "conflicts": info.get("conflicts", []),
    }
    if "recording" in info:  # recording: where, and whether every message made it
        for key in (
            "recording",
            "messages_sent",
            "messages_recorded",
            "messages_lost",
            "lost_by_key",
            "recording_complete",
            "recording_error",
            "unverified",
            "scene_frames",
            "recorder_cpu_s",
            "log_messages_total",
            "recording_dropped_by_cause",
        ):
            if key in info:
                values[key] = info[key]
    return values


def failed_run_values(
    scenario: Scenario, exc: RunFailed, run_id: str, wall_s: float
) -> dict[str, Any]:
    """The row's values of a distributed run that failed (``RunFailed``, exit 1, 3, 4 or 5):
    ``aborted`` (why it ended early: the world's words when it aborted, else the error), its
    ``ticks_done``, ``followers_lost`` and ``processes`` always; every metric too when the world
    wrote its result (an abort under ``on_agent_loss = "abort"``: its trajectory up to then)."""
    info = dict(exc.info)
    traj = info.pop("trajectory", None)
    events = info.get("events") or []
    values: dict[str, Any] = {}
    if traj is not None:
        values.update(compute_metrics(traj, scenario, events).as_dict())
    values.update(
        ticks_done=int(info.get("ticks_done") or 0),
        followers_lost=lost_followers(events),
        wall_s=round(wall_s, 6),
        **run_values(scenario, run_id, info),
    )
    if traj is None:  # the world wrote no result: its counts are unknown, not zero
        values.update(dict.fromkeys(_WORLD_COUNTS))
    values["aborted"] = info.get("aborted") or one_line(str(exc))
    return values


def trajectory_meta(
    scenario: Scenario, mode: str, engine: str, events: Sequence[Any], run_id: str | None = None
) -> dict[str, Any]:
    """What a ``--trajectory`` file carries besides its arrays, so that ``formation report`` can
    read it: the scenario as run (its table, source and overrides), the loss / rejoin events,
    the mode and engine, the run id."""
    return {
        "format": "formation.trajectory/1",
        "scenario": {
            "raw": dict(scenario.raw),
            "source": scenario.source,
            "overrides": list(scenario.overrides),
        },
        "events": list(events),
        "mode": mode,
        "engine": engine,
        "run_id": run_id,
    }


def recording_problem(info: dict[str, Any]) -> str | None:
    """Why a completed run's recording is incomplete (exit code 5), or None."""
    if info.get("recording_error"):
        return f"recording incomplete: {info['recording_error']}"
    if info.get("messages_lost"):
        return (
            f"recording lost {info['messages_lost']} messages of {info.get('messages_sent')}: "
            f"{info.get('lost_by_key')}"
        )
    if "recording_complete" in info and not info["recording_complete"]:
        missing = [u for u in info.get("unverified") or [] if u.endswith("not received")]
        return "recording incomplete: the count could not be checked to the end: " + (
            "; ".join(missing) or "no final counts"
        )
    return None
