"""The orchestrator: the ``formation`` CLI, the Python API and the in-process reference run."""

from orchestrator.api import RunResult, simulate

__all__ = ["RunResult", "simulate"]
