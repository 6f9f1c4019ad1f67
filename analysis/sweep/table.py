"""The tables of a sweep: the results (one row per job), the summary (one row per grid point),
the expectations, and their files (CSV, Parquet).

A results row (built by ``orchestrator.campaign``) is the job's columns (``job``, each swept key
by its own name, ``seed``), then the job's result row flattened (``orchestrator.api.flatten_row``:
``link_down_edge_ticks.range``, lists as JSON text), then ``job_dir``. Which columns are metrics
is read off the row, never listed: every numeric column that is not one of the result row's fixed
fields (``ROW_FIELDS``: inputs, build, outcome, run information; docs/results.md) nor one of the
job's own.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formation.analysis.sweep.stats import Stats, describe
from formation.contract.campaign import Axis, Expectation, fmt_label, same_value

# The result row's fields that are not metrics (docs/results.md): the inputs, the mode and
# engine, the build, the outcome and the run information. A nested one (messages_dropped_by_cause,
# processes, lost_by_key) is excluded with all its flattened columns.
ROW_FIELDS = frozenset(
    {
        "schema",
        "command",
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
        "mode",
        "engine",
        "version",
        "commit",
        "sources",
        "exit_code",
        "error",
        "aborted",
        "wall_s",
        "ticks_per_s",
        "startup_s",
        "messages_dropped",
        "messages_dropped_by_cause",
        "processes",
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
        "run_id",
        "theorem1",
        "logs",
        "ticks_done",
    }
)
JOB_COLUMNS = ("job", "seed", "job_dir")


def is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def metric_columns(rows: Iterable[Mapping[str, Any]], axes: Sequence[Axis] = ()) -> list[str]:
    """The numeric columns of the results that are metrics, in the order they first appear."""
    skip = {a.key for a in axes} | set(JOB_COLUMNS)
    out: dict[str, None] = {}
    for row in rows:
        for key, value in row.items():
            if key in skip or key.split(".", 1)[0] in ROW_FIELDS or key in out:
                continue
            if is_number(value):
                out[key] = None
    return list(out)


def columns_of(rows: Iterable[Mapping[str, Any]]) -> list[str]:
    """Every column of the rows, in the order they first appear."""
    out: dict[str, None] = {}
    for row in rows:
        out.update(dict.fromkeys(row))
    return list(out)


@dataclass(frozen=True)
class PointSummary:
    """One grid point over its seeds: how many jobs, how many failed, each metric's Stats, and
    whether the jobs that ran gave identical rows (``identical``: at least two, every metric
    column equal: the seed changes nothing there, the sample is one value n times)."""

    values: tuple[tuple[str, Any], ...]
    jobs: int
    failed: int
    stats: Mapping[str, Stats]
    identical: bool = False

    def value(self, key: str) -> Any:
        return dict(self.values)[key]

    def as_row(self, metrics: Sequence[str]) -> dict[str, Any]:
        out: dict[str, Any] = dict(self.values)
        out["jobs"] = self.jobs
        out["failed"] = self.failed
        out["identical_runs"] = self.identical
        for m in metrics:
            for k, v in self.stats[m].as_dict().items():
                out[f"{m}.{k}"] = v
        return out


def point_key(values: Sequence[tuple[str, Any]]) -> tuple[tuple[str, str], ...]:
    """A hashable key of a grid point (values as their labels: lists and tables are unhashable)."""
    return tuple((k, f"{type(v).__name__}:{fmt_label(v)}") for k, v in values)


def summarize(
    rows: Sequence[Mapping[str, Any]], axes: Sequence[Axis], metrics: Sequence[str]
) -> list[PointSummary]:
    """Group the rows by grid point (the axes' values; seeds are what is averaged over), in the
    order the points first appear; a metric's sample is its non-null values over the rows whose
    job ran (exit code 0)."""
    keys = [a.key for a in axes]
    groups: dict[tuple[tuple[str, str], ...], list[Mapping[str, Any]]] = {}
    points: dict[tuple[tuple[str, str], ...], tuple[tuple[str, Any], ...]] = {}
    for row in rows:
        values = tuple((k, row.get(k)) for k in keys)
        pk = point_key(values)
        groups.setdefault(pk, []).append(row)
        points.setdefault(pk, values)
    out = []
    for pk, group in groups.items():
        ran = [r for r in group if r.get("exit_code") == 0]
        stats = {m: describe(sample(ran, m)) for m in metrics}
        out.append(
            PointSummary(points[pk], len(group), len(group) - len(ran), stats, identical_rows(ran))
        )
    return out


def sample(rows: Sequence[Mapping[str, Any]], metric: str) -> list[float]:
    """A metric's finite values over the rows (a boolean column counts as 0 / 1)."""
    out: list[float] = []
    for r in rows:
        v = r.get(metric)
        if isinstance(v, bool):
            out.append(float(v))
        elif isinstance(v, (int, float)) and math.isfinite(v):
            out.append(float(v))
    return out


def identical_rows(rows: Sequence[Mapping[str, Any]]) -> bool:
    """At least two rows, and every metric column (``metric_columns``) the same in all."""
    if len(rows) < 2:
        return False
    columns = metric_columns(rows)
    first = rows[0]
    return all(r.get(c) == first.get(c) for r in rows[1:] for c in columns)


def identical_note(points: Sequence[PointSummary]) -> str | None:
    """The sweep's one line about grid points whose seeds gave identical rows, or None."""
    same = [p for p in points if p.identical]
    if not same:
        return None
    runs = sorted({p.jobs - p.failed for p in same})
    each = "/".join(map(str, runs))
    return (
        f"{len(same)} of {len(points)} grid points gave identical rows over their {each} "
        "seeds: deterministic there (the seed changes nothing), so their samples are one value "
        "repeated and their intervals have zero width (summary.csv: identical_runs)"
    )


@dataclass(frozen=True)
class ExpectationFailure:
    """An expectation and the rows (job, label, value) where it does not hold."""

    expectation: Expectation
    rows: tuple[tuple[int, str, Any], ...]

    def describe(self, limit: int = 5) -> str:
        shown = "; ".join(
            f"job {job} ({label}): {self.expectation.metric} = "
            f"{fmt_label(value) if value is not None else 'null'}"
            for job, label, value in self.rows[:limit]
        )
        more = f"; and {len(self.rows) - limit} more" if len(self.rows) > limit else ""
        return (
            f"expectation {self.expectation.text!r} fails in {len(self.rows)} row(s): {shown}{more}"
        )


def row_label(row: Mapping[str, Any], axes: Sequence[Axis]) -> str:
    parts = [f"{a.key}={fmt_label(row.get(a.key))}" for a in axes]
    if row.get("seed") is not None:
        parts.append(f"seed={row['seed']}")
    return ", ".join(parts)


def check_expectations(
    rows: Sequence[Mapping[str, Any]], expectations: Sequence[Expectation], axes: Sequence[Axis]
) -> list[ExpectationFailure]:
    """Each expectation over the rows whose job ran and whose values match its conditions."""
    out = []
    for e in expectations:
        bad = []
        for row in rows:
            if row.get("exit_code") != 0 or not e.applies(row):
                continue
            value = row.get(e.metric)
            if not e.holds(value):
                bad.append((int(row["job"]), row_label(row, axes), value))
        if bad:
            out.append(ExpectationFailure(e, tuple(bad)))
    return out


@dataclass(frozen=True)
class Verdict:
    """An expectation over the rows it applies to: how many, how many it fails in."""

    expectation: Expectation
    checked: int
    failed: int

    def describe(self) -> str:
        text = repr(self.expectation.text)
        if self.checked == 0:
            return f"{text}: applies to no row that ran (nothing checked)"
        if self.failed:
            return f"{text}: FAILS in {self.failed} of {self.checked} rows"
        return f"{text}: holds in all {self.checked} rows"


def verdicts(
    rows: Sequence[Mapping[str, Any]], expectations: Sequence[Expectation]
) -> list[Verdict]:
    """Every expectation's verdict over the rows whose job ran and that match its conditions."""
    out = []
    for e in expectations:
        applies = [r for r in rows if r.get("exit_code") == 0 and e.applies(r)]
        bad = sum(1 for r in applies if not e.holds(r.get(e.metric)))
        out.append(Verdict(e, len(applies), bad))
    return out


def matches(row: Mapping[str, Any], values: Sequence[tuple[str, Any]]) -> bool:
    return all(same_value(row.get(k), v) for k, v in values)


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------


def _csv_value(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)  # round-trips to the same float64
    return value


def write_csv(
    path: Path, rows: Sequence[Mapping[str, Any]], columns: Sequence[str] | None = None
) -> Path:
    """The rows as CSV (null as an empty field, booleans as true/false, floats exact)."""
    columns = list(columns) if columns is not None else columns_of(rows)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_csv_value(row.get(c)) for c in columns])
    tmp.replace(path)
    return path


def write_parquet(path: Path, rows: Sequence[Mapping[str, Any]]) -> Path | None:
    """The rows as Parquet when pyarrow is installed (the ``parquet`` extra), else None. A column
    holds one type: booleans, integers, floats (integers among floats become floats) or text
    (anything else as its text)."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return None
    columns = columns_of(rows)
    arrays: dict[str, pa.Array] = {}
    for c in columns:
        values = [row.get(c) for row in rows]
        present = [v for v in values if v is not None]
        if present and all(isinstance(v, bool) for v in present):
            arrays[c] = pa.array(values, type=pa.bool_())
        elif present and all(is_number(v) for v in present):
            ints = all(isinstance(v, int) for v in present)
            arrays[c] = pa.array(
                values if ints else [None if v is None else float(v) for v in values],
                type=pa.int64() if ints else pa.float64(),
            )
        else:
            arrays[c] = pa.array(
                [None if v is None else v if isinstance(v, str) else fmt_label(v) for v in values],
                type=pa.string(),
            )
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(pa.table(arrays), tmp)
    tmp.replace(path)
    return path
