"""The link model: at every tick each graph link, and each follower's leader link, is up or down.

* A link is down while d >= R_out: the radio's range, always on (state ``RANGE``).
* A link is also down while a link fault says so (``world/faults.py``: cut, loss, burst,
  partition, delay; state ``FAULT``).
* A link to a follower that is lost (dead, frozen past the deadline) is down (``LOST``).

One state per edge and tick: when several causes hold at once, RANGE wins over FAULT, which
wins over LOST. So ``link_state == RANGE`` is exactly "d >= R_out", whatever else holds, and a
fault or a loss shows only on an edge within range (docs/results.md).

Links are undirected: a fault takes both directions. The leader is virtual, so only a
``leader_cut`` fault cuts a leader link; ``leader_up`` of a follower that does not hear the
leader (b_i = 0) is True unless a ``leader_cut`` names it, and means nothing.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from formation.contract.radio import FAULT, LOST, RANGE
from formation.contract.scenario import Scenario
from formation.world.faults import FaultModel

# The link state codes, per edge and tick (also the trajectory's ``link_state``), are
# contract/radio.py's: import them from there.


class LinkModel:
    """Evaluates every link once per tick; the world process and the reference share it."""

    def __init__(self, scenario: Scenario) -> None:
        self.edges = list(scenario.topology.edges)
        self.R_out = scenario.law.R_out
        self.n = scenario.n
        self.a = np.array([e[0] - 1 for e in self.edges], dtype=np.intp)
        self.b = np.array([e[1] - 1 for e in self.edges], dtype=np.intp)
        self.faults = FaultModel(
            scenario.faults, self.edges, scenario.n, scenario.run.dt, scenario.run.seed
        )

    def edge_states(
        self, k: int, dist: NDArray[np.float64], active: NDArray[np.bool_]
    ) -> NDArray[np.int8]:
        """Per edge, in the topology's order: UP, or why it is down at tick k.

        Call exactly once per tick (random faults draw from their streams here).
        """
        state = np.zeros(len(self.edges), dtype=np.int8)
        if not self.edges:
            return state
        injected = self.faults.injected_down(k)
        # in order of precedence, the last written wins: LOST < FAULT < RANGE
        state[~(active[self.a] & active[self.b])] = LOST
        state[injected] = FAULT
        state[dist[self.a, self.b] >= self.R_out] = RANGE
        return state

    def leader_up(self, k: int) -> NDArray[np.bool_]:
        """Per follower (index id-1): is its leader link up at tick k? (Only faults cut it.)"""
        return ~self.faults.leader_down(k)
