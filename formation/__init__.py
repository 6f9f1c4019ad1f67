"""formation: time-varying formation tracking with collision avoidance and connectivity
preservation, one OS process per follower over Zenoh (docs/architecture.md).

The distribution installs this one import name. Its subpackages are the layers, kept at the
repository's root and linked here (docs/architecture.md, "One import name"):
``formation.contract``, ``formation.transport``, the nodes ``formation.agent``,
``formation.leader``, ``formation.world`` and ``formation.recorder``, ``formation.simulation``,
``formation.analysis``, ``formation.orchestrator`` and ``formation.cli``.

``from formation import simulate, run, sweep`` loads the API on first use, as
``formation.orchestrator`` does, so that ``python -m formation.agent`` loads nothing of it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from formation.orchestrator.api import RunResult, run, simulate
    from formation.orchestrator.campaign import sweep

__all__ = ["RunResult", "run", "simulate", "sweep"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from formation import orchestrator

        return getattr(orchestrator, name)
    raise AttributeError(f"module 'formation' has no attribute {name!r}")
