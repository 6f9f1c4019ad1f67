"""Run-mode campaigns on a Dask cluster, the sweep's side (docs/experiments.md, "Run mode on a
cluster"): each job is a ``cluster_task.run_on_worker`` task needing the ``run`` resource; its
run folder comes home in chunks, its row is written after.

* **Logs come home**: a finished attempt's files stay on its worker; the sweep pulls each one in
  ``CHUNK`` pieces (``read_chunk`` tasks pinned to that worker), hashing as it writes into
  ``jobs/NNNN-KEY.attempt-N/``, checks every size and sha256 against the worker's, adds the row
  (with ``files``: path, bytes, sha256 of each) and renames the folder into place. No log is ever
  whole in a worker's or the sweep's memory, and a job whose files do not fit on the sweep's disk
  fails alone, with one line.
* **Workers that die**: a task whose worker died (``KilledWorker``, a lost connection, or a rerun
  that found its claim taken) is submitted once more, as attempt 2, on the other ``run`` workers;
  a second loss is the job's failure row, naming both.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
import uuid
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formation.contract.errors import UserError
from formation.orchestrator.campaign.cluster_task import (
    AttemptOutcome,
    FileEntry,
    read_chunk,
    remove_folder,
    run_on_worker,
    sha256_of,
)
from formation.orchestrator.campaign.executors import DaskExecutor, Finished, _lost_row, _short
from formation.orchestrator.campaign.job import JobSpec

CHUNK = 4 << 20  # bytes per pulled piece
DISK_MARGIN = 64 << 20  # left free on the sweep's disk after a job's files
RUN_RESOURCE = "run"
PIECE_TIMEOUT_S = 120.0  # a piece not home by then: its worker is gone
FORGET_WAIT_S = 10.0  # at the end, for the workers to remove their copies


class WorkerGone(Exception):
    """The worker holding a finished attempt's files went away before they came home."""


@dataclass(frozen=True)
class JobPlace:
    """Where a job's files go in the sweep directory."""

    final: Path  # jobs/NNNN-KEY (holds scenario.toml already)


def files_intact(job_dir: Path, files: Any) -> bool:
    """A kept job's files are all there, with their sizes and sha256 (``--resume``)."""
    if not isinstance(files, list):
        return True
    for entry in files:
        path = job_dir / str(entry.get("path", ""))
        try:
            if path.stat().st_size != entry.get("bytes") or sha256_of(path) != entry.get("sha256"):
                return False
        except OSError:
            return False
    return True


def too_large(total: int, free: int) -> bool:
    return total + DISK_MARGIN > free


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


class ClusterRunExecutor(DaskExecutor):
    """Run-mode jobs on the cluster's ``run`` workers; logs pulled home (module docstring)."""

    def __init__(self, address: str, expected_sources: str, places: Mapping[int, JobPlace]) -> None:
        super().__init__(address, expected_sources)
        self.places = places
        self.sweep_id = uuid.uuid4().hex[:12]
        self.run_workers = self._run_workers()
        if not self.run_workers:
            self.client.close()
            raise UserError(
                f"--cluster {address}: no worker has the {RUN_RESOURCE!r} resource that run-mode "
                f"jobs need; start one per host with: dask worker {address} --nworkers 1 "
                f"--resources {RUN_RESOURCE}=1"
            )
        from formation.orchestrator.campaign.cluster_plugin import RunGroupPlugin

        self.client.register_plugin(RunGroupPlugin(), name=RunGroupPlugin.name)
        self.where = (
            f"on the Dask cluster {address}, {len(self.run_workers)} run workers (one run per host)"
        )
        self.started = time.perf_counter()
        self.wall_s = 0.0
        self.forgets: list[Any] = []

    def _run_workers(self) -> list[str]:
        workers = self.client.scheduler_info(n_workers=-1)["workers"]
        return sorted(a for a, w in workers.items() if w.get("resources", {}).get(RUN_RESOURCE))

    def _submit(self, spec: JobSpec, attempt: int, avoid: str | None) -> Any:
        workers = [w for w in self._run_workers() if w != avoid] if avoid else None
        if avoid and not workers:
            return None
        fut = self.client.submit(
            run_on_worker,
            spec,
            attempt,
            self.sweep_id,
            key=f"formation-run-{self.sweep_id}-{spec.index}-{attempt}",
            pure=False,
            resources={RUN_RESOURCE: 1},
            workers=workers,
            allow_other_workers=False,
        )
        self.futures.append(fut)
        return fut

    def run(self, specs: Sequence[JobSpec]) -> Iterator[Finished]:
        from distributed import as_completed as dask_completed

        self.started = time.perf_counter()
        pending = {}
        for spec in specs:
            fut = self._submit(spec, 1, None)
            pending[fut.key] = (spec, 1)
        done = dask_completed(list(self.futures))
        for fut in done:
            spec, attempt = pending.pop(fut.key)
            outcome, lost = self._outcome(fut)
            if lost is not None and attempt == 1:
                again = self._submit(spec, 2, None if outcome is None else outcome.worker)
                if again is not None:
                    pending[again.key] = (spec, 2)
                    done.add(again)
                    continue
            if lost is not None:
                yield spec, _lost_row(spec, f"{lost}, on attempt {attempt}; not run again")
                continue
            assert outcome is not None
            try:
                row = self._bring_home(spec, attempt, outcome)
            except WorkerGone as exc:
                again = self._submit(spec, attempt + 1, outcome.worker) if attempt == 1 else None
                if again is not None:
                    pending[again.key] = (spec, attempt + 1)
                    done.add(again)
                    continue
                row = self._failed(spec, outcome, f"{exc}, on attempt {attempt}; not run again")
            yield spec, row
        self.wall_s = time.perf_counter() - self.started

    def _outcome(self, fut: Any) -> tuple[AttemptOutcome | None, str | None]:
        try:
            outcome: AttemptOutcome = fut.result()
        except Exception as exc:  # noqa: BLE001  (a worker that died under the task)
            where = self._where(fut)
            return None, f"the worker{where} died mid-run ({type(exc).__name__}: {_short(exc)})"
        if outcome.lost is not None:
            return outcome, outcome.lost
        return outcome, None

    def _where(self, fut: Any) -> str:
        try:
            who = self.client.who_has([fut]).get(fut.key) or ()
        except Exception:  # noqa: BLE001
            who = ()
        return f" {who[0]}" if who else ""

    def _bring_home(self, spec: JobSpec, attempt: int, outcome: AttemptOutcome) -> dict[str, Any]:
        """The attempt's files into the sweep directory, checked; then its row (module doc)."""
        assert outcome.row is not None
        final = self.places[spec.index].final
        row = dict(outcome.row, worker=outcome.worker, worker_host=outcome.host, attempt=attempt)
        total = sum(f.size for f in outcome.files)
        free = shutil.disk_usage(final.parent).free
        if too_large(total, free):
            return self._failed(
                spec,
                outcome,
                f"its run folder ({_mb(total)}) does not fit on the sweep's disk ({_mb(free)} free "
                f"in {final.parent}); it stays on {outcome.host}:{outcome.folder}",
                keep=True,
            )
        staging = final.with_name(f"{final.name}.attempt-{attempt}")
        if staging.exists():
            shutil.rmtree(staging)
        staging.mkdir(parents=True)
        try:
            for entry in outcome.files:
                self._pull(outcome, entry, staging)
        except (OSError, ValueError) as exc:
            shutil.rmtree(staging, ignore_errors=True)
            return self._failed(spec, outcome, f"its run folder did not come home: {_short(exc)}")
        except Exception as exc:  # noqa: BLE001  (the worker went away during the pull)
            shutil.rmtree(staging, ignore_errors=True)
            raise WorkerGone(
                f"worker {outcome.worker} went away before its files came home "
                f"({type(exc).__name__}: {_short(exc)})"
            ) from None
        row["files"] = [f.as_dict() for f in outcome.files]
        for key, name in (("recording", "run.mcap"), ("logs", "logs")):
            if row.get(key):
                row[key] = str(final / name)
        if (final / "scenario.toml").exists():
            shutil.copy2(final / "scenario.toml", staging / "scenario.toml")
        (staging / "result.json").write_text(json.dumps(row, allow_nan=False) + "\n", "utf-8")
        if final.exists():
            shutil.rmtree(final)
        staging.rename(final)
        self._forget(outcome)
        return row

    def _pull(self, outcome: AttemptOutcome, entry: FileEntry, staging: Path) -> None:
        src = f"{outcome.folder}/{entry.path}"
        dest = staging / entry.path
        dest.parent.mkdir(parents=True, exist_ok=True)
        h = hashlib.sha256()
        got = 0
        with dest.open("wb") as out:
            while got < entry.size:
                if outcome.worker not in self._run_workers():
                    raise WorkerGone(f"worker {outcome.worker} left the cluster")
                piece = self._piece(
                    outcome.worker,
                    self.client.submit(
                        read_chunk,
                        src,
                        got,
                        min(CHUNK, entry.size - got),
                        key=f"formation-chunk-{uuid.uuid4().hex}",
                        workers=[outcome.worker],
                        allow_other_workers=False,
                        pure=False,
                    ),
                )
                if not piece:
                    raise ValueError(f"{entry.path} ended at {got} of {entry.size} bytes")
                out.write(piece)
                h.update(piece)
                got += len(piece)
        if h.hexdigest() != entry.sha256:
            raise ValueError(
                f"{entry.path}: sha256 {h.hexdigest()[:12]} is not the worker's {entry.sha256[:12]}"
            )

    def _piece(self, worker: str, fut: Any) -> bytes:
        """One piece of a file, from the worker that holds it. A worker that leaves the cluster,
        or does not answer within ``PIECE_TIMEOUT_S``, is gone (``WorkerGone``: the job is run
        again elsewhere). Dask's timeout is a ``TimeoutError``, an ``OSError``: it must not read
        as a damaged file."""
        deadline = time.monotonic() + PIECE_TIMEOUT_S
        while True:
            try:
                piece: bytes = fut.result(timeout=1.0)
                return piece
            except TimeoutError:
                if worker not in self._run_workers():
                    fut.cancel()
                    raise WorkerGone(f"worker {worker} left the cluster") from None
                if time.monotonic() > deadline:
                    fut.cancel()
                    raise WorkerGone(
                        f"worker {worker} sent no piece within {PIECE_TIMEOUT_S:.0f} s"
                    ) from None

    def _failed(
        self, spec: JobSpec, outcome: AttemptOutcome, error: str, keep: bool = False
    ) -> dict[str, Any]:
        if not keep:
            self._forget(outcome)
        row = _lost_row(spec, error)
        row.update(worker=outcome.worker, worker_host=outcome.host)
        return row

    def _forget(self, outcome: AttemptOutcome) -> None:
        if outcome.folder:
            fut = self.client.submit(
                remove_folder,
                outcome.folder,
                key=f"formation-forget-{uuid.uuid4().hex}",
                workers=[outcome.worker],
                allow_other_workers=False,
                pure=False,
            )
            self.forgets.append(fut)

    def stop(self) -> list[Finished]:
        self.client.cancel(self.futures)
        return []

    def close(self) -> None:
        """The workers' copies removed (at most ``FORGET_WAIT_S``), then the client closed."""
        from distributed import wait as dask_wait

        if self.forgets:
            try:
                dask_wait(self.forgets, timeout=FORGET_WAIT_S)
            except Exception:  # noqa: BLE001  (a worker gone: its copy went with it)
                pass
        super().close()


def cluster_note(rows: Sequence[Mapping[str, Any]], wall_s: float) -> str:
    """The summary's line: each worker's jobs, the campaign's wall time against its jobs'."""
    by_worker: dict[str, list[str]] = {}
    total = 0.0
    for r in rows:
        if r.get("worker"):
            by_worker.setdefault(str(r["worker"]), []).append(str(r["job"]))
            total += float(r.get("wall_s") or 0.0)
    where = "; ".join(f"{w}: jobs {', '.join(j)}" for w, j in sorted(by_worker.items()))
    speed = f" ({total / wall_s:.2f}x)" if wall_s > 0 else ""
    return f"cluster: {where}; {wall_s:.1f} s for {total:.1f} s of job wall time{speed}"


def refuse_spanning_runs(campaign: Any, planned: Sequence[Any]) -> None:
    """A cluster job is one host's run: a campaign whose runs span hosts by themselves (an
    inventory, ``[hosts]``) has no sound place on one worker, and is refused."""
    spans = campaign.hosts is not None or any(p.scenario.raw.get("hosts") for p in planned)
    if spans:
        raise UserError(
            f"--cluster: {campaign.source}: its runs span hosts by themselves ([hosts] / an "
            "inventory); a cluster job is one run on one worker's host: drop the hosts, or run "
            "the campaign without --cluster"
        )
