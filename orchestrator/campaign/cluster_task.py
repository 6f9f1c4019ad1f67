"""The Dask task of a run-mode cluster job, on the worker (docs/experiments.md, "Run mode on a
cluster"): take the host's run lock, run the job as its own process (``run_child``) into a
worker-local attempt folder, and hand back a small ``AttemptOutcome``: the row, and every file's
size and sha256 (never a file's bytes: the sweep pulls them with ``read_chunk`` tasks).

* **One run per host**: ``fcntl.flock`` on ``<tmp>/formation-run.lock`` (``host_lock``), so two
  ``run=1`` workers on one host (``--nworkers 2``) never run two distributed runs at once.
* **No process left behind**: the child runs in its own session; the task kills its group when
  the future is cancelled (the worker's task state leaves "executing") and in its ``finally``;
  ``cluster_plugin.RunGroupPlugin`` does the same for every live child when the worker closes;
  the child's own watchdog stops it when the worker is SIGKILLed.
* **A task the scheduler reran** after its worker died (its ``allowed-failures``) sees its claim
  taken (the scheduler's metadata under the task's key) and hands back ``lost`` at once: the
  sweep's own retry, on another worker, is the only second attempt.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import pickle
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from formation.orchestrator.campaign.job import JobSpec
from formation.orchestrator.campaign.run_child import WORKER_PID_VAR

LOCK_NAME = "formation-run.lock"
ATTEMPTS_DIR = "formation-sweep-runs"
POLL_S = 0.5
TERM_GRACE_S = 10.0
HASH_CHUNK = 1 << 20
_LIVE: set[subprocess.Popen[bytes]] = set()  # this worker's running jobs' processes


@dataclass(frozen=True)
class FileEntry:
    """One file of a job's run folder: its path under the folder, size and sha256."""

    path: str
    size: int
    sha256: str

    def as_dict(self) -> dict[str, Any]:
        return {"path": self.path, "bytes": self.size, "sha256": self.sha256}


@dataclass(frozen=True)
class AttemptOutcome:
    """What one attempt of a job hands back: its row (None when ``lost``), where it ran, and its
    run folder's files, still on the worker."""

    row: dict[str, Any] | None
    worker: str
    host: str
    folder: str
    files: tuple[FileEntry, ...]
    lost: str | None = None  # a rerun of a task whose worker died: why it did not run again


def lock_dir() -> Path:
    """The host lock's directory: ``$FORMATION_RUN_LOCK_DIR``, else the system's temp dir."""
    return Path(os.environ.get("FORMATION_RUN_LOCK_DIR") or tempfile.gettempdir())


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def folder_files(folder: Path) -> tuple[FileEntry, ...]:
    """Every file under ``folder``, sorted, with its size and sha256 (read in 1 MiB chunks)."""
    out = []
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        out.append(
            FileEntry(path.relative_to(folder).as_posix(), path.stat().st_size, sha256_of(path))
        )
    return tuple(out)


def run_on_worker(spec: JobSpec, attempt: int, sweep_id: str) -> AttemptOutcome:
    """The task: run ``spec`` on this worker's host (see the module's docstring)."""
    from distributed import get_client, get_worker

    worker = get_worker()
    key = _task_key(worker)
    client = get_client()
    claim = ["formation-claim", key]
    before = client.get_metadata(claim, default=None)
    host = socket.gethostname()
    if before is not None:
        return AttemptOutcome(None, before, "", "", (), lost=f"worker {before} died mid-run")
    client.set_metadata(claim, worker.address)
    base = Path(tempfile.gettempdir()) / ATTEMPTS_DIR / sweep_id
    name = f"{spec.index:04d}-{spec.key[:12]}.attempt-{attempt}"
    folder = base / name
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    spec_path, row_path, out_path = (base / f"{name}.{s}" for s in ("spec", "row.json", "out"))
    local = replace(spec, record_path=str(folder / "run.mcap") if spec.record_path else None)
    spec_path.write_bytes(pickle.dumps(local))
    with host_lock(lambda: _cancelled(worker, key)) as got:
        if not got:
            return AttemptOutcome(None, worker.address, host, str(folder), (), lost="cancelled")
        code = _run_child(spec_path, row_path, out_path, lambda: _cancelled(worker, key))
    if code is None:
        return AttemptOutcome(None, worker.address, host, str(folder), (), lost="cancelled")
    try:
        row = json.loads(row_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        row = _no_row(spec, code, out_path)
    return AttemptOutcome(row, worker.address, host, str(folder), folder_files(folder))


@contextlib.contextmanager
def host_lock(cancelled: Any) -> Iterator[bool]:
    """Hold this host's run lock (flock: released by the kernel when the holder dies); False when
    the task was cancelled while it waited."""
    path = lock_dir() / LOCK_NAME
    with path.open("a") as f:
        while True:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if cancelled():
                    yield False
                    return
                time.sleep(POLL_S)
        try:
            yield True
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _run_child(spec_path: Path, row_path: Path, out_path: Path, cancelled: Any) -> int | None:
    """Run the job's process to its end (its exit code), or None when the task was cancelled."""
    env = dict(os.environ, **{WORKER_PID_VAR: str(os.getpid())})
    with out_path.open("wb") as out:
        child = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "formation.orchestrator.campaign.run_child",
                str(spec_path),
                str(row_path),
            ],
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
    _LIVE.add(child)
    try:
        while True:
            try:
                return child.wait(timeout=POLL_S)
            except subprocess.TimeoutExpired:
                if cancelled():
                    return None
    finally:
        stop_group(child)
        _LIVE.discard(child)


def stop_group(child: subprocess.Popen[bytes]) -> None:
    """SIGTERM the job's process group (the run's orchestrator: its own children die with it),
    SIGKILL the group when it has not ended after ``TERM_GRACE_S``."""
    if child.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(child.pid, signal.SIGTERM)
        try:
            child.wait(timeout=TERM_GRACE_S)
        except subprocess.TimeoutExpired:
            pass
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(child.pid, signal.SIGKILL)  # anything of the group still there
    with contextlib.suppress(subprocess.TimeoutExpired):
        child.wait(timeout=1.0)


def _task_key(worker: Any) -> str:
    from distributed.worker import thread_state  # the worker's thread knows its task

    return str(getattr(thread_state, "key", "") or f"formation-{os.getpid()}")


def _cancelled(worker: Any, key: str) -> bool:
    """The future was cancelled or released: this worker's task is no longer executing it."""
    ts = worker.state.tasks.get(key)
    return ts is None or ts.state not in ("executing", "long-running")


def _no_row(spec: JobSpec, code: int, out_path: Path) -> dict[str, Any]:
    from formation.orchestrator.campaign.executors import _lost_row

    try:
        lines = out_path.read_text(encoding="utf-8", errors="replace").strip().splitlines()
    except OSError:
        lines = []
    last = lines[-1][:300] if lines else "no output"
    return _lost_row(spec, f"the job's process ended with exit {code} and no row ({last})")


def read_chunk(path: str, offset: int, size: int) -> bytes:
    """A task pinned to the job's worker: ``size`` bytes of a run file from ``offset``."""
    with open(path, "rb") as f:
        f.seek(offset)
        return f.read(size)


def remove_folder(folder: str) -> None:
    """A task pinned to the job's worker: its attempt folder and side files, once home."""
    path = Path(folder)
    shutil.rmtree(path, ignore_errors=True)
    for suffix in ("spec", "row.json", "out"):
        path.with_name(f"{path.name}.{suffix}").unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        path.parent.rmdir()  # the sweep's folder on this worker, once its last job is home


def kill_live_groups() -> None:
    for child in list(_LIVE):
        stop_group(child)
