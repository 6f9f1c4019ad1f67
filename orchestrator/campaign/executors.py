"""Where a sweep's jobs run: in this process, in a pool of local processes, or on a Dask cluster.

Each executor takes the job specs and yields (spec, row) as jobs finish, in any order; ``stop``
(after Ctrl-C) cancels what has not started and hands back what finishes meanwhile. The Dask
executor is the only code that imports ``distributed`` (the ``cluster`` extra); it checks first
that every worker runs the same sources as this process (a job's row must come from the code
its key names).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

from formation.contract.errors import UserError
from formation.orchestrator.campaign.job import JobSpec, run_job, worker_sources
from formation.transport.lifetime import PARENT_PID_VAR, die_with_parent

Finished = tuple[JobSpec, dict[str, Any]]
WORKER_WAIT_S = 30.0  # how long --cluster waits for a first worker


def default_jobs(mode: str) -> int:
    """The CPU count in simulate mode; 1 in run mode (a distributed run fills the machine)."""
    return (os.cpu_count() or 1) if mode == "simulate" else 1


class InlineExecutor:
    """One job after the other, in this process (``--jobs 1``)."""

    where = "on this machine, in the sweep's own process (1 job at a time)"

    def run(self, specs: Sequence[JobSpec]) -> Iterator[Finished]:
        for spec in specs:
            yield spec, run_job(spec)

    def stop(self) -> list[Finished]:
        return []

    def close(self) -> None:
        pass


def _init_worker(sweep_pid: int) -> None:
    """A pool worker dies with the sweep, even a SIGKILLed one (``die_with_parent``: its runs'
    children die with it in turn), and leaves Ctrl-C to the sweep, which lets running jobs
    finish (their results are kept, so ``--resume`` does not run them again)."""
    os.environ[PARENT_PID_VAR] = str(sweep_pid)  # the sweep gone before this call: exit now
    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class PoolExecutor:
    """``jobs`` local worker processes (spawned: no state of this process leaks into a job). At
    most ``jobs`` are handed to the pool at a time, so that after Ctrl-C only the running jobs
    finish (the pool would otherwise have queued more to its workers already)."""

    def __init__(self, jobs: int) -> None:
        self.where = f"on this machine, {jobs} worker processes"
        self.jobs = jobs
        self.pool = ProcessPoolExecutor(
            max_workers=jobs,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(os.getpid(),),
        )
        self.futures: dict[Future[dict[str, Any]], JobSpec] = {}
        self.yielded: set[int] = set()

    def run(self, specs: Sequence[JobSpec]) -> Iterator[Finished]:
        queue = list(reversed(specs))
        running: set[Future[dict[str, Any]]] = set()
        while queue or running:
            while queue and len(running) < self.jobs:
                spec = queue.pop()
                fut = self.pool.submit(run_job, spec)
                self.futures[fut] = spec
                running.add(fut)
            done, running = wait(running, return_when=FIRST_COMPLETED)
            for fut in sorted(done, key=lambda f: self.futures[f].index):
                yield self._finished(fut)

    def _finished(self, fut: Future[dict[str, Any]]) -> Finished:
        spec = self.futures[fut]
        self.yielded.add(spec.index)
        try:
            return spec, fut.result()
        except Exception as exc:  # noqa: BLE001  (a worker that died: its job's row says so)
            return spec, _lost_row(spec, f"the worker process died ({type(exc).__name__}: {exc})")

    def stop(self) -> list[Finished]:
        self.pool.shutdown(wait=True, cancel_futures=True)
        return [
            self._finished(f)
            for f, s in self.futures.items()
            if s.index not in self.yielded and f.done() and not f.cancelled()
        ]

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor:
    """The jobs as tasks of a Dask distributed scheduler (``--cluster tcp://HOST:8786``): the same
    ``run_job`` on whichever worker the scheduler picks."""

    def __init__(self, address: str, expected_sources: str) -> None:
        try:
            from distributed import Client
        except ImportError:
            raise UserError(
                "--cluster needs dask's distributed scheduler client: "
                "pip install 'formation-swarm[cluster]' (or pip install distributed)"
            ) from None
        try:
            self.client = Client(address, timeout="10s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise UserError(
                f"--cluster {address}: cannot reach a Dask scheduler there ({_short(exc)})"
            ) from None
        self.futures: list[Any] = []
        try:
            self.client.wait_for_workers(1, timeout=WORKER_WAIT_S)
        except (TimeoutError, OSError) as exc:
            self.client.close()
            raise UserError(
                f"--cluster {address}: no worker joined the scheduler within {WORKER_WAIT_S:g} s "
                f"({_short(exc)}); start one with: dask worker {address}"
            ) from None
        sources = self.client.run(worker_sources, on_error="return")
        broken = {w: s for w, s in sources.items() if isinstance(s, BaseException)}
        if broken:
            self.client.close()
            worker, why = next(iter(broken.items()))
            raise UserError(
                f"--cluster {address}: worker {worker} cannot run the project's code "
                f"({type(why).__name__}: {_short(why)}); install formation-swarm there"
            )
        self.where = f"on the Dask cluster {address}, {len(sources)} workers"
        other = {w: s for w, s in sources.items() if s != expected_sources}
        if other:
            self.client.close()
            worker, theirs = next(iter(other.items()))
            raise UserError(
                f"--cluster {address}: worker {worker} runs other sources ({theirs}) than this "
                f"sweep ({expected_sources}); install the same code on every worker"
            )

    def run(self, specs: Sequence[JobSpec]) -> Iterator[Finished]:
        from distributed import as_completed as dask_completed

        by_key = {}
        for spec in specs:
            fut = self.client.submit(
                run_job, spec, key=f"formation-job-{spec.index}-{spec.key}", pure=False
            )
            by_key[fut.key] = spec
            self.futures.append(fut)
        for fut in dask_completed(self.futures):
            spec = by_key[fut.key]
            try:
                row = fut.result()
            except Exception as exc:  # noqa: BLE001  (a task the cluster gave up on: its row says why)
                row = _lost_row(
                    spec, f"the cluster did not run it ({type(exc).__name__}: {_short(exc)})"
                )
            yield spec, row

    def stop(self) -> list[Finished]:
        self.client.cancel(self.futures)
        return []

    def close(self) -> None:
        self.client.close()


def _lost_row(spec: JobSpec, error: str) -> dict[str, Any]:
    from formation.contract.scenario import scenario_from_dict
    from formation.orchestrator.api import failure_row

    scenario = scenario_from_dict(
        spec.raw, source=spec.source, overrides=spec.overrides, faults=spec.faults
    )
    return failure_row(scenario, spec.mode, spec.mode, 1, error, overrides=list(spec.overrides))


def _short(exc: BaseException) -> str:
    return " ".join(str(exc).split())[:200] or type(exc).__name__


def make_executor(jobs: int, cluster: str | None, expected_sources: str) -> Any:
    if cluster is not None:
        return DaskExecutor(cluster, expected_sources)
    if jobs <= 1:
        return InlineExecutor()
    return PoolExecutor(jobs)
