"""A sweep directory's index (``sweep.json``) and ``formation report`` on one or two sweeps.

``sweep.json`` (schema ``formation.sweep/1``) is what ``formation sweep`` writes last, and again
after every finished job: the campaign (name, source, mode, seeds, axes with their values,
metrics, expectations), the build, how many jobs there are, and the results rows in job order,
with their real types. ``formation report SWEEP_DIR`` reads it and writes the summary and the
figures again; ``formation report A B`` compares two sweeps: both in every figure, and
``compare.csv``, per common grid point and metric, the two means, their difference (B - A) and
its 95 % confidence interval (Welch).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formation.analysis.sweep.plots import SweepView, plot_sweeps
from formation.analysis.sweep.stats import welch
from formation.analysis.sweep.table import (
    PointSummary,
    metric_columns,
    point_key,
    summarize,
    write_csv,
)
from formation.contract.campaign import Axis, Expectation, parse_expectation
from formation.contract.errors import UserError

SWEEP_SCHEMA = "formation.sweep/1"
INDEX = "sweep.json"


@dataclass(frozen=True)
class SweepData:
    """A sweep as its index holds it."""

    path: Path
    name: str
    mode: str
    axes: tuple[Axis, ...]
    seeds: tuple[int, ...] | None
    metrics: tuple[str, ...]
    expect: tuple[Expectation, ...]
    jobs: int
    rows: tuple[Mapping[str, Any], ...]
    campaign: Mapping[str, Any]

    @property
    def summary_metrics(self) -> list[str]:
        """The metrics the campaign names, else every metric column of the rows."""
        return list(self.metrics) or metric_columns(self.rows, self.axes)

    def summary(self) -> list[PointSummary]:
        return summarize(self.rows, self.axes, self.summary_metrics)

    def view(self) -> SweepView:
        faults = self.campaign.get("raw", {}).get("campaign", {}).get("faults", [])
        return SweepView(
            self.name,
            self.axes,
            tuple(self.summary()),
            len(self.seeds or (None,)),
            tuple(faults) if isinstance(faults, list) else (faults,),
        )


def campaign_index(
    name: str,
    description: str,
    source: str,
    mode: str,
    seeds: Sequence[int] | None,
    axes: Sequence[Axis],
    metrics: Sequence[str],
    expect: Sequence[Expectation],
    raw: Mapping[str, Any],
) -> dict[str, Any]:
    """The ``campaign`` object of ``sweep.json``."""
    return {
        "name": name,
        "description": description,
        "source": source,
        "mode": mode,
        "seeds": None if seeds is None else list(seeds),
        "axes": [{"key": a.key, "kind": a.kind, "values": list(a.values)} for a in axes],
        "metrics": list(metrics),
        "expect": [e.text for e in expect],
        "raw": dict(raw),
    }


def write_index(
    out_dir: Path,
    campaign: Mapping[str, Any],
    build: Mapping[str, Any],
    jobs: int,
    rows: Sequence[Mapping[str, Any]],
    complete: bool,
) -> Path:
    path = out_dir / INDEX
    tmp = path.with_name(INDEX + ".tmp")
    tmp.write_text(
        json.dumps(
            {
                "schema": SWEEP_SCHEMA,
                "campaign": dict(campaign),
                "build": dict(build),
                "jobs": jobs,
                "complete": complete,
                "rows": list(rows),
            },
            allow_nan=False,
            indent=1,
        )
        + "\n",
        encoding="utf-8",
    )
    tmp.replace(path)
    return path


def read_sweep(path: str | Path) -> SweepData:
    """A sweep directory (or its sweep.json); one-line errors for anything else."""
    path = Path(path)
    index = path / INDEX if path.is_dir() else path
    if not index.is_file():
        raise UserError(f"{path}: not a sweep directory (no {INDEX}; formation sweep writes one)")
    try:
        data = json.loads(index.read_text(encoding="utf-8"))
        if data.get("schema") != SWEEP_SCHEMA:
            raise ValueError(f"schema {data.get('schema')!r}, expected {SWEEP_SCHEMA!r}")
        c = data["campaign"]
        axes = tuple(Axis(a["key"], a["kind"], tuple(a["values"])) for a in c["axes"])
        seeds = None if c["seeds"] is None else tuple(c["seeds"])
        axis_values: dict[str, tuple[Any, ...]] = {a.key: a.values for a in axes}
        if seeds is not None:
            axis_values["seed"] = seeds

        def err(key: str, message: str) -> UserError:
            return UserError(f"{index}: {key}: {message}")

        expect = tuple(
            parse_expectation(t, f"campaign.expect[{i}]", axis_values, err)
            for i, t in enumerate(c["expect"], start=1)
        )
        return SweepData(
            index.parent,
            c["name"],
            c["mode"],
            axes,
            seeds,
            tuple(c["metrics"]),
            expect,
            int(data["jobs"]),
            tuple(data["rows"]),
            c,
        )
    except (
        OSError,
        UnicodeDecodeError,
        json.JSONDecodeError,
        KeyError,
        TypeError,
        ValueError,
    ) as exc:
        raise UserError(f"{index}: not a readable sweep index: {exc}") from None


def summary_rows(points: Sequence[PointSummary], metrics: Sequence[str]) -> list[dict[str, Any]]:
    return [p.as_row(metrics) for p in points]


def compare_rows(a: SweepData, b: SweepData) -> list[dict[str, Any]]:
    """Per grid point of A that B has too (by the axes they share) and per metric of both."""
    shared = [x for x in a.axes if any(y.key == x.key for y in b.axes)]
    metrics = [m for m in a.summary_metrics if m in b.summary_metrics]
    keys = [x.key for x in shared]
    pa = {point_key([(k, p.value(k)) for k in keys]): p for p in summarize(a.rows, shared, metrics)}
    pb = {point_key([(k, p.value(k)) for k in keys]): p for p in summarize(b.rows, shared, metrics)}
    out = []
    for key, p in pa.items():
        if key not in pb:
            continue
        q = pb[key]
        for m in metrics:
            diff, low, high = welch(p.stats[m], q.stats[m])
            out.append(
                {
                    **dict(p.values),
                    "metric": m,
                    "n_a": p.stats[m].n,
                    "mean_a": p.stats[m].mean,
                    "n_b": q.stats[m].n,
                    "mean_b": q.stats[m].mean,
                    "diff": diff,
                    "diff_ci95_low": low,
                    "diff_ci95_high": high,
                    "differs": None if low is None or high is None else not (low <= 0.0 <= high),
                }
            )
    return out


def report_sweeps(paths: Sequence[str | Path], out_dir: str | Path | None = None) -> dict[str, Any]:
    """Summary and figures of one sweep (in ``out_dir``, default ``<sweep>/report``), or of two
    compared (default ``<first>/compare-<second's name>``); returns what ``--json`` prints."""
    if not 1 <= len(paths) <= 2:
        raise UserError("formation report: give one sweep directory, or two to compare")
    sweeps = [read_sweep(p) for p in paths]
    first = sweeps[0]
    if out_dir is None:
        out_dir = first.path / ("report" if len(sweeps) == 1 else f"compare-{sweeps[1].path.name}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {
        "sweeps": [str(s.path) for s in sweeps],
        "out": str(out),
        "tables": [],
        "figures": [],
    }
    for s in sweeps:
        name = "summary.csv" if len(sweeps) == 1 else f"summary-{s.path.name}.csv"
        result["tables"].append(
            str(write_csv(out / name, summary_rows(s.summary(), s.summary_metrics)))
        )
    if len(sweeps) == 2:
        rows = compare_rows(*sweeps)
        result["tables"].append(str(write_csv(out / "compare.csv", rows)))
        result["compared"] = len(rows)
        result["differ"] = sum(1 for r in rows if r["differs"])
    metrics = [m for m in first.summary_metrics if all(m in s.summary_metrics for s in sweeps)]
    views = [s.view() for s in sweeps]
    if len(sweeps) == 2:  # labelled by directory: two sweeps of one campaign have the same name
        views = [
            dataclasses.replace(v, name=s.path.name) for v, s in zip(views, sweeps, strict=False)
        ]
    result["figures"] = [str(p) for p in plot_sweeps(views, metrics, out / "plots")]
    return result


def print_sweep_report(res: Mapping[str, Any]) -> None:
    print(f"formation report: {' vs '.join(res['sweeps'])}")
    for t in res["tables"]:
        print(f"  table   {t}")
    if "compared" in res:
        print(
            f"  {res['compared']} (grid point, metric) pairs compared; the 95 % CI of the "
            f"difference excludes 0 in {res['differ']}"
        )
    print(f"  {len(res['figures'])} figures in {Path(res['out']) / 'plots'}")
