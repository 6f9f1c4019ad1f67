"""The Dask worker plugin of run-mode cluster jobs: a closing worker stops every run it started
(``cluster_task.kill_live_groups``). Its own module: the only one of the sweep's side that needs
``distributed`` at import (the ``cluster`` extra)."""

from __future__ import annotations

from typing import Any

from distributed import WorkerPlugin

from formation.orchestrator.campaign.cluster_task import kill_live_groups


class RunGroupPlugin(WorkerPlugin):
    name = "formation-run-groups"

    def teardown(self, worker: Any) -> None:
        kill_live_groups()
