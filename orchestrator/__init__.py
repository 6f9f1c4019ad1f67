"""Orchestration: the Python API (``simulate``, ``run``, ``sweep``), the distributed run and its
monitor, campaigns, launch, placement, the network plan, access control, fault execution,
recording options, certificates, benchmarks and the scenario generator.

``from formation.orchestrator import simulate, run, sweep`` loads the API on first use (a module
``__getattr__``), so that importing any submodule of the package loads nothing else.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from formation.orchestrator.api import RunResult, run, simulate
    from formation.orchestrator.campaign import sweep

__all__ = ["RunResult", "run", "simulate", "sweep"]


def __getattr__(name: str) -> Any:
    if name == "sweep":
        from formation.orchestrator.campaign import sweep

        return sweep
    if name in __all__:
        from formation.orchestrator import api

        return getattr(api, name)
    raise AttributeError(f"module 'formation.orchestrator' has no attribute {name!r}")
