"""Running a campaign: plan its jobs, skip those already done, run the rest, write the tables,
the figures and the index, check the expectations (docs/experiments.md).

The sweep directory::

    DIR/sweep.json        the index: the campaign, the build, every row (analysis.sweep.report)
    DIR/results.csv       one row per job (and results.parquet where pyarrow is installed)
    DIR/summary.csv       one row per grid point: n, mean, std, min, max, 95 % CI of each metric
    DIR/plots/*.png       each metric against each numeric swept key, with CI bands
    DIR/jobs/NNNN-KEY/    per job: scenario.toml (resolved), result.json (its row), run.mcap

KEY is the first 12 hex digits of the job's content hash (``job_key``): the resolved scenario,
its overrides and faults, the mode (engine, recording, hosts) and the code (package version and
sources hash, ``contract.version``). ``--resume`` keeps every job whose directory holds a result
with exit code 0 under the same key, and runs the others (failed ones again).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from formation.analysis.sweep.plots import SweepView, plot_sweeps
from formation.analysis.sweep.report import INDEX, campaign_index, summary_rows, write_index
from formation.analysis.sweep.table import (
    ExpectationFailure,
    PointSummary,
    Verdict,
    check_expectations,
    columns_of,
    identical_note,
    metric_columns,
    summarize,
    verdicts,
    write_csv,
    write_parquet,
)
from formation.contract.campaign import Campaign, Job, load_campaign
from formation.contract.errors import CampaignError, ScenarioError, UserError
from formation.contract.scenario import Scenario, read_scenario, scenario_from_dict
from formation.contract.scenario.dump import dump_scenario, fmt_value
from formation.contract.version import BuildInfo, build_info
from formation.orchestrator.api import failure_row, flatten_row, simulate
from formation.orchestrator.campaign.cluster_run import (
    ClusterRunExecutor,
    JobPlace,
    cluster_note,
    files_intact,
    refuse_spanning_runs,
)
from formation.orchestrator.campaign.executors import default_jobs, make_executor
from formation.orchestrator.campaign.job import JobSpec
from formation.orchestrator.campaign.progress import JobProgress
from formation.transport.lifetime import StopRequested

KEY_DIGITS = 12
EXIT_JOB_FAILED = 1
EXIT_EXPECTATION = 6


@dataclass(frozen=True)
class PlannedJob:
    job: Job
    scenario: Scenario
    spec: JobSpec
    dir: str  # relative to the sweep directory: jobs/NNNN-KEY


@dataclass
class SweepOutcome:
    """A finished (or interrupted) sweep: its rows in job order and what became of them."""

    out_dir: Path
    campaign: Campaign
    rows: list[dict[str, Any]]
    ran: int
    skipped: int
    metrics: list[str]
    summary: list[PointSummary] = field(default_factory=list)
    expectation_failures: list[ExpectationFailure] = field(default_factory=list)
    verdicts: list[Verdict] = field(default_factory=list)
    where: str = ""  # where the jobs ran: this machine (how many workers) or a cluster
    tables: list[Path] = field(default_factory=list)
    figures: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    interrupted: bool = False

    @property
    def failed(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r.get("exit_code") != 0]

    @property
    def exit_code(self) -> int:
        """0: every job ran and every expectation holds; 1: a job failed; 6: an expectation
        failed."""
        if self.failed:
            return EXIT_JOB_FAILED
        return EXIT_EXPECTATION if self.expectation_failures else 0

    def as_json(self) -> dict[str, Any]:
        return {
            "campaign": self.campaign.name,
            "out": str(self.out_dir),
            "jobs": len(self.campaign.jobs()),
            "ran": self.ran,
            "skipped": self.skipped,
            "failed": [r["job"] for r in self.failed],
            "expectations_failed": [
                {"expectation": f.expectation.text, "jobs": [j for j, _, _ in f.rows]}
                for f in self.expectation_failures
            ],
            "expectations": [
                {"expectation": v.expectation.text, "checked": v.checked, "failed": v.failed}
                for v in self.verdicts
            ],
            "where": self.where,
            "metrics": self.metrics,
            "tables": [str(p) for p in self.tables],
            "figures": [str(p) for p in self.figures],
            "notes": self.notes,
            "exit_code": self.exit_code,
        }

    def table(self) -> Any:
        """The rows as a pandas DataFrame when pandas is installed, else the list of dicts."""
        try:
            import pandas as pd
        except ImportError:
            return [dict(r) for r in self.rows]
        return pd.DataFrame(self.rows, columns=columns_of(self.rows))


# --------------------------------------------------------------------------------------------
# Planning
# --------------------------------------------------------------------------------------------


def job_key(scenario: Scenario, job: Job, campaign: Campaign, build: BuildInfo) -> str:
    """The content hash a job's result is kept under (hex sha256)."""
    payload = {
        "scenario": scenario.raw,
        "source": scenario.source,
        "overrides": list(job.overrides),
        "faults": list(job.faults),
        "mode": campaign.mode,
        "engine": campaign.engine if campaign.mode == "simulate" else None,
        "record": campaign.record,
        "hosts": None if campaign.hosts is None else campaign.hosts.read_text(encoding="utf-8"),
        "version": build.version,
        "sources": build.sources,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()


def plan_jobs(campaign: Campaign, out_dir: Path, build: BuildInfo) -> list[PlannedJob]:
    """Every job with its validated scenario and its spec; a job whose scenario does not validate
    is a campaign error naming the job (nothing has run yet)."""
    raws: dict[str, tuple[dict[str, Any], str]] = {}
    for given, path in campaign.scenarios:
        try:
            raws[given] = read_scenario(path)
        except ScenarioError as exc:
            raise CampaignError(campaign.source, "campaign.scenario", str(exc)) from None
    planned = []
    seen: dict[str, int] = {}
    for job in campaign.jobs():
        raw, source = raws[job.scenario]
        try:
            scenario = scenario_from_dict(
                raw, source=source, overrides=job.overrides, faults=job.faults
            )
        except ScenarioError as exc:
            raise CampaignError(
                campaign.source, f"job {job.index} ({job.label()})", str(exc)
            ) from None
        key = job_key(scenario, job, campaign, build)
        if key in seen:
            raise CampaignError(
                campaign.source,
                f"job {job.index} ({job.label()})",
                f"the same run as job {seen[key]}: two grid values that change nothing",
            )
        seen[key] = job.index
        rel = f"jobs/{job.index:04d}-{key[:KEY_DIGITS]}"
        record = str((out_dir / rel / "run.mcap").resolve()) if campaign.record else None
        spec = JobSpec(
            index=job.index,
            key=key,
            raw=raw,
            source=source,
            overrides=job.overrides,
            faults=job.faults,
            mode=campaign.mode,
            engine=campaign.engine,
            record_path=record,
            hosts=None if campaign.hosts is None else str(campaign.hosts),
        )
        planned.append(PlannedJob(job, scenario, spec, rel))
    return planned


def check_columns(campaign: Campaign, first: PlannedJob) -> None:
    """The metrics and expectations name columns of the result row, and no placeholder is named
    like one: checked on a one-tick run of the first job (``simulate``, a few milliseconds) and on
    a failure row, before anything runs."""
    columns: dict[str, Any] = {}
    try:
        dt = first.scenario.run.dt
        # one tick: without the [metrics] window, which a tick's run cannot hold (same columns)
        raw = {k: v for k, v in first.spec.raw.items() if k != "metrics"}
        kept = [o for o in first.spec.overrides if not o.startswith("metrics.")]
        probe = scenario_from_dict(
            raw,
            source=first.spec.source,
            overrides=(*kept, f"run.T={fmt_value(dt)}"),
            faults=first.spec.faults,
        )
        columns.update(flatten_row(simulate(probe, engine="scalar").row()))
    except (UserError, ValueError, RuntimeError):
        pass  # the job itself will say what is wrong
    failure = flatten_row(failure_row(first.scenario, campaign.mode, campaign.mode, 1, "-"))
    for k, v in failure.items():
        columns.setdefault(k, v)
    names = [(f"campaign.metrics[{i}]", m) for i, m in enumerate(campaign.metrics, start=1)]
    names += [(f"campaign.expect[{i}]", e.metric) for i, e in enumerate(campaign.expect, start=1)]
    for where, name in names:
        if name not in columns:
            import difflib

            close = difflib.get_close_matches(name, list(columns), n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise CampaignError(
                campaign.source, where, f"{name!r} is not a column of the result row{hint}"
            )
        if isinstance(columns[name], str):
            raise CampaignError(
                campaign.source, where, f"{name!r} is not a number (it is {columns[name]!r})"
            )
    for axis in campaign.axes:
        if axis.kind == "placeholder" and axis.key in columns:
            raise CampaignError(
                campaign.source,
                f"grid.{axis.key}",
                f"a placeholder may not be named like a column of the result row ({axis.key})",
            )


def default_out_dir(name: str, base: Path | None = None) -> Path:
    """``sweeps/<UTC time>-<campaign>`` under the current directory (a suffix if taken)."""
    base = Path("sweeps") if base is None else base
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in name)[:60]
    candidate, n = base / f"{stamp}-{safe}", 2
    while candidate.exists():
        candidate, n = base / f"{stamp}-{safe}-{n}", n + 1
    return candidate


def table_row(p: PlannedJob, row: Mapping[str, Any]) -> dict[str, Any]:
    """One line of results.csv: job, the swept values by key, seed, the flattened row, job_dir."""
    out: dict[str, Any] = {"job": p.job.index}
    out.update(dict(p.job.values))
    out["seed"] = row.get("seed")
    for key, value in flatten_row(dict(row)).items():
        out.setdefault(key, value)
    out["job_dir"] = p.dir
    return out


def _read_done(path: Path) -> dict[str, Any] | None:
    """A job directory's row when it ran (exit code 0), else None."""
    try:
        row = json.loads((path / "result.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(row, dict) or row.get("exit_code") != 0:
        return None
    return row if files_intact(path, row.get("files")) else None  # a run's files, checked


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, allow_nan=False) + "\n", encoding="utf-8")  # in the row's order
    tmp.replace(path)


# --------------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------------


def run_sweep(
    campaign: str | Path | Campaign,
    *,
    out: str | Path | None = None,
    jobs: int | None = None,
    resume: bool = False,
    cluster: str | None = None,
    progress: bool | None = None,
    on_job: Callable[[dict[str, Any]], None] | None = None,
) -> SweepOutcome:
    """Run a campaign (a shipped name, a path or a ``Campaign``) into ``out`` (default
    ``sweeps/<time>-<name>``). ``jobs``: local worker processes (default ``default_jobs``);
    ``cluster``: a Dask scheduler's address instead; ``progress``: None (on a terminal or in
    Jupyter), True, or False; ``on_job``: called with each finished job's table row.

    Ctrl-C (or SIGTERM) stops it: the jobs that finished keep their results, the tables hold
    them, and KeyboardInterrupt (StopRequested for SIGTERM) is raised again."""
    c = load_campaign(campaign)
    if jobs is not None and jobs < 1:
        raise UserError(f"--jobs {jobs}: expected at least 1")
    if c.record:
        try:
            __import__("foxglove")
        except ImportError:
            raise UserError(
                f"{c.source}: campaign.record: recording needs foxglove-sdk "
                "(pip install 'formation-swarm[foxglove]')"
            ) from None
    out_dir = Path(out) if out is not None else default_out_dir(c.name)
    if not resume and ((out_dir / INDEX).exists() or (out_dir / "jobs").exists()):
        raise UserError(
            f"--out {out_dir}: already holds a sweep; add --resume to finish it, or choose "
            "another directory"
        )
    build = build_info()
    planned = plan_jobs(c, out_dir, build)
    check_columns(c, planned[0])
    if cluster is not None and c.mode == "run":
        refuse_spanning_runs(c, planned)

    rows: dict[int, dict[str, Any]] = {}
    todo: list[PlannedJob] = []
    for p in planned:
        path = out_dir / p.dir
        if resume and not path.exists():  # the same job under another number (the campaign changed)
            moved = sorted((out_dir / "jobs").glob(f"*-{p.spec.key[:KEY_DIGITS]}"))
            if moved:
                moved[0].rename(path)
        done = _read_done(path) if resume else None
        if done is not None:
            rows[p.job.index] = table_row(p, done)
        else:
            todo.append(p)
    skipped = len(rows)
    workers = jobs if jobs is not None else default_jobs(c.mode)
    workers = max(1, min(workers, len(todo)))
    index_campaign = campaign_index(
        c.name, c.description, c.source, c.mode, c.seeds, c.axes, c.metrics, c.expect, c.raw
    )
    # the executor first (a cluster that cannot be reached is an error before anything is written)
    if todo and cluster is not None and c.mode == "run":
        places = {p.job.index: JobPlace(out_dir / p.dir) for p in todo}
        executor: Any = ClusterRunExecutor(cluster, build.sources, places)
    else:
        executor = make_executor(workers, cluster, build.sources) if todo else None

    display = JobProgress(c.name, len(planned), skipped, enabled=progress)
    by_index = {p.job.index: p for p in todo}
    interrupted: BaseException | None = None
    ran = 0

    def finished(spec: JobSpec, row: dict[str, Any]) -> None:
        nonlocal ran
        p = by_index[spec.index]
        if row.get("sources") not in (None, build.sources) and row.get("exit_code") == 0:
            row = dict(
                row,
                exit_code=1,
                error=f"ran on other sources ({row.get('sources')}) than the "
                f"sweep's ({build.sources})",
            )
        _write_json(out_dir / p.dir / "result.json", row)
        rows[spec.index] = table_row(p, row)
        ran += 1
        where = f" on {row['worker']}" if row.get("worker") else ""
        display.done(f"{spec.index} ({p.job.label()}){where}", row)
        if on_job is not None:
            on_job(rows[spec.index])

    try:
        _prepare_dirs(c, out_dir, todo)
        write_index(
            out_dir, index_campaign, build.as_dict(), len(planned), _ordered(rows), complete=False
        )
        display.start_line()
        if executor is not None:
            for spec, row in executor.run([p.spec for p in todo]):
                finished(spec, row)
    except (KeyboardInterrupt, StopRequested) as exc:
        interrupted = exc
        if executor is not None:
            for spec, row in executor.stop():
                finished(spec, row)
    finally:
        if executor is not None:
            executor.close()
        display.close()

    outcome = _finish(
        c, out_dir, build, index_campaign, planned, rows, ran, skipped, interrupted is not None
    )
    outcome.where = (
        executor.where if executor is not None else "nowhere: every job's result was kept"
    )
    if isinstance(executor, ClusterRunExecutor) and ran:
        outcome.notes.append(cluster_note(outcome.rows, executor.wall_s))
    if interrupted is not None:
        left = len(planned) - len(rows)
        print(
            f"formation sweep: interrupted with {left} of {len(planned)} jobs left; the results so "
            f"far are in {out_dir}; to run the rest: formation sweep {c.source} --out {out_dir} "
            "--resume",
            file=sys.stderr,
            flush=True,
        )
        raise interrupted
    return outcome


def _prepare_dirs(c: Campaign, out_dir: Path, todo: Sequence[PlannedJob]) -> None:
    """A fresh directory for every job to run, with its resolved scenario."""
    (out_dir / "jobs").mkdir(parents=True, exist_ok=True)
    for p in todo:
        path = out_dir / p.dir
        if path.exists():
            shutil.rmtree(path)
        path.mkdir(parents=True)
        (path / "scenario.toml").write_text(
            dump_scenario(
                p.scenario.raw,
                header=f"campaign {c.name}, job {p.job.index}: {p.job.label()}\n"
                f"formation simulate {p.scenario.source} "
                + " ".join(f"--set {o!r}" for o in p.job.overrides)
                + "".join(f" --fault {f!r}" for f in p.job.faults),
            ),
            encoding="utf-8",
        )


def _ordered(rows: Mapping[int, dict[str, Any]]) -> list[dict[str, Any]]:
    return [rows[i] for i in sorted(rows)]


def _finish(
    c: Campaign,
    out_dir: Path,
    build: BuildInfo,
    index_campaign: Mapping[str, Any],
    planned: Sequence[PlannedJob],
    rows: Mapping[int, dict[str, Any]],
    ran: int,
    skipped: int,
    interrupted: bool,
) -> SweepOutcome:
    """The tables, the figures, the index and the expectations of the rows there are."""
    table = _ordered(rows)
    metrics = list(c.metrics) or metric_columns(table, c.axes)
    outcome = SweepOutcome(out_dir, c, table, ran, skipped, metrics, interrupted=interrupted)
    outcome.tables.append(write_csv(out_dir / "results.csv", table))
    parquet = write_parquet(out_dir / "results.parquet", table)
    if parquet is not None:
        outcome.tables.append(parquet)
    else:
        outcome.notes.append(
            "no results.parquet: it needs pyarrow (pip install 'formation-swarm[parquet]')"
        )
    outcome.summary = summarize(table, c.axes, metrics)
    same = identical_note(outcome.summary)
    if same is not None:
        outcome.notes.append(same)
    outcome.tables.append(
        write_csv(out_dir / "summary.csv", summary_rows(outcome.summary, metrics))
    )
    try:
        view = SweepView(c.name, c.axes, tuple(outcome.summary), len(c.seeds or (None,)), c.faults)
        outcome.figures = plot_sweeps([view], metrics, out_dir / "plots") if c.axes else []
    except UserError as exc:
        outcome.notes.append(f"no plots: {exc}")
    complete = not interrupted and len(table) == len(planned)
    write_index(out_dir, index_campaign, build.as_dict(), len(planned), table, complete=complete)
    if complete:
        outcome.expectation_failures = check_expectations(table, c.expect, c.axes)
        outcome.verdicts = verdicts(table, c.expect)
    return outcome


def sweep(
    campaign: str | Path | Campaign,
    *,
    out: str | Path | None = None,
    jobs: int | None = None,
    resume: bool = False,
    cluster: str | None = None,
    progress: bool | None = None,
) -> Any:
    """Run a campaign and return its rows: a pandas DataFrame when pandas is installed (the
    ``pandas`` extra), else a list of dicts, one per job, the columns of results.csv. The sweep
    directory is written as by ``formation sweep`` (``run_sweep`` returns the whole outcome)."""
    return run_sweep(
        campaign, out=out, jobs=jobs, resume=resume, cluster=cluster, progress=progress
    ).table()
