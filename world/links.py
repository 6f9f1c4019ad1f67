"""The link model: at every tick each graph link, and each follower's leader link, is up or down.

Here: the radio's range (a link is down while d >= R_out, always on). Injected faults add to it
(``docs/faults.md``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from contract.scenario import Scenario
from world.sensing import range_up


class LinkModel:
    """Range-only link model; ``edges_up`` and ``leader_up`` are evaluated once per tick."""

    def __init__(self, scenario: Scenario) -> None:
        self.edges = list(scenario.topology.edges)
        self.R_out = scenario.law.R_out
        self.n = scenario.n

    def edges_up(self, k: int, dist: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Per edge of the topology, in its order: may the link carry tick k's data?"""
        return range_up(dist, self.edges, self.R_out)

    def leader_up(self, k: int) -> NDArray[np.bool_]:
        """Per follower (index id-1): is its leader link up at tick k? (Only faults cut it.)"""
        return np.ones(self.n, dtype=bool)
