"""The orchestrator: the ``formation`` CLI, the Python API and the in-process reference run."""

from orchestrator.api import RunResult, run, simulate

__all__ = ["RunResult", "run", "simulate"]
