"""Running a campaign (``formation sweep``, ``orchestrator.sweep``; docs/experiments.md).

* ``sweep``: plan the jobs, skip those done (``--resume``), run the rest, write the sweep
  directory, check the expectations;
* ``job``: one job, as every executor runs it (``run_job``, a plain picklable spec in, a row out);
* ``executors``: in this process, a pool of local processes, or a Dask cluster;
* ``progress``: the display over jobs, with an ETA (a terminal, Jupyter, a log).

The campaign file itself is ``contract.campaign``; the statistics and figures ``analysis.sweep``.
"""

from formation.orchestrator.campaign.sweep import SweepOutcome, run_sweep, sweep

__all__ = ["SweepOutcome", "run_sweep", "sweep"]
