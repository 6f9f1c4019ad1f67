"""Orchestration: the Python API (``simulate``, ``run``), the distributed run, launch, placement,
fault execution, recording options, certificates, benchmarks and the scenario generator.

``from orchestrator import simulate, run`` loads the API on first use (a module ``__getattr__``),
so that importing any submodule of the package loads nothing else.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from orchestrator.api import RunResult, run, simulate

__all__ = ["RunResult", "run", "simulate"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from orchestrator import api

        return getattr(api, name)
    raise AttributeError(f"module 'orchestrator' has no attribute {name!r}")
