"""One run-mode job of a cluster campaign, in its own process on a Dask worker's host
(``python -m formation.orchestrator.campaign.run_child SPEC ROW``; docs/experiments.md).

The worker's task (``cluster_task``) starts this process in a session of its own: ``run_job``
then runs in this process's main thread, as ``formation run`` would, so ``api.run``'s SIGTERM
handler installs, its children's PR_SET_PDEATHSIG follows this process (not a worker thread),
and Zenoh's per-process state is this run's alone. A watchdog thread stops the run when the
worker that started it goes away (its parent pid changes): SIGTERM first, SIGKILL 15 s later.
The row goes to ROW (written whole, then renamed), the spec comes from SPEC (a pickle).
"""

from __future__ import annotations

import json
import os
import pickle
import signal
import sys
import threading
import time
from pathlib import Path

WORKER_PID_VAR = "FORMATION_SWEEP_WORKER_PID"
WATCH_EVERY_S = 0.5
KILL_AFTER_S = 15.0


def watch_worker(worker_pid: int) -> None:
    """Stop this run when its worker dies (this process is then re-parented)."""
    while os.getppid() == worker_pid:
        time.sleep(WATCH_EVERY_S)
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(KILL_AFTER_S)
    os._exit(137)


def main(argv: list[str]) -> int:
    from formation.orchestrator.campaign.job import run_job

    spec_path, row_path = Path(argv[0]), Path(argv[1])
    worker = os.environ.get(WORKER_PID_VAR, "")
    if worker.isdigit():
        if os.getppid() != int(worker):
            return 1  # the worker died while this process started
        threading.Thread(target=watch_worker, args=(int(worker),), daemon=True).start()
    spec = pickle.loads(spec_path.read_bytes())
    row = run_job(spec)
    tmp = row_path.with_name(row_path.name + ".tmp")
    tmp.write_text(json.dumps(row, allow_nan=False) + "\n", encoding="utf-8")
    tmp.replace(row_path)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
