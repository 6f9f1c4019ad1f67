"""One job of a campaign: a scenario dict, its overrides and faults, in one mode; the result row.

``run_job`` is what every executor runs (in this process, in a pool worker, on a Dask worker):
a top-level function of a plain, picklable ``JobSpec``. It reads no file (a Dask worker on
another host has none of the sweep's files): the spec carries the scenario's dict, and the row
comes back to the sweep, which writes the job's directory. It never raises for a failed run: a
failure is a row with its exit code and its one-line error (``orchestrator.api.failure_row``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class JobSpec:
    """Everything a worker needs to run one job. ``raw`` is the scenario file's dict (``extends``
    resolved, no override applied); ``source`` its path, as the row reports it."""

    index: int
    key: str
    raw: Mapping[str, Any] = field(repr=False)
    source: str
    overrides: tuple[str, ...]
    faults: tuple[str, ...]
    mode: str = "simulate"
    engine: str = "auto"
    record_path: str | None = None
    hosts: str | None = None


def run_job(spec: JobSpec) -> dict[str, Any]:
    """Run the job; its result row (``RunResult.row()``), or its failure row."""
    from formation.contract.errors import RunFailed, UserError
    from formation.contract.scenario import Scenario, scenario_from_dict
    from formation.orchestrator import api
    from formation.transport.lifetime import StopRequested

    scenario: Scenario | None = None
    inputs = {
        "overrides": list(spec.overrides),
        "scenario": spec.raw.get("name"),
        "source": spec.source,
    }
    try:
        base = scenario_from_dict(spec.raw, source=spec.source)
        scenario = scenario_from_dict(
            spec.raw, source=spec.source, overrides=spec.overrides, faults=spec.faults
        )
        if spec.mode == "simulate":
            result = api.simulate(
                base, overrides=spec.overrides, faults=spec.faults, engine=spec.engine
            )
        else:
            result = api.run(
                base,
                overrides=spec.overrides,
                faults=spec.faults,
                record=spec.record_path,
                hosts=spec.hosts,
            )
        row = result.row()
        lost = row.get("recording_error") or (
            f"{row['messages_lost']} messages lost in the recording"
            if row.get("messages_lost")
            else None
        )
        if lost and row["exit_code"] == 0:  # as formation run: exit 5 when the log is not whole
            row["exit_code"], row["error"] = 5, lost
        return row
    except StopRequested:
        raise
    except RunFailed as exc:  # what the run got to (ticks, losses, processes) in the row too
        return api.make_row(
            scenario, spec.mode, spec.mode, exc.exit_code, _one_line(exc), exc.row_values, **inputs
        )
    except UserError as exc:
        return api.failure_row(
            scenario, spec.mode, spec.mode, exc.exit_code, _one_line(exc), **inputs
        )
    except Exception as exc:  # noqa: BLE001  (a job's crash is its row, never the end of the sweep)
        return api.failure_row(
            scenario, spec.mode, spec.mode, 1, f"{type(exc).__name__}: {_one_line(exc)}", **inputs
        )


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text[:500] or type(exc).__name__


def worker_sources() -> str:
    """The sources hash of the process this runs in (a Dask worker's, to compare with ours)."""
    from formation.contract.version import build_info

    return build_info().sources
