"""The world's node logic, free of I/O: true bodies, sensing, the link model, integration.

``inboxes()`` builds what each follower receives for the current tick; ``advance()`` applies the
followers' controls. The world process and the in-process reference both drive this class.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from contract.messages import Inbox
from contract.scenario import Scenario
from world.integrator import integrator
from world.links import LinkModel
from world.sensing import distance_matrix, sensed_indices

Array = NDArray[np.float64]


class WorldCore:
    """Bodies p, v of every follower at tick ``k``, and the estimates they reported for it."""

    def __init__(self, scenario: Scenario, links: LinkModel | None = None) -> None:
        self.scenario = scenario
        self.dt = scenario.run.dt
        self.r_bar = scenario.law.r_bar
        self.integrate = integrator(scenario.run.integrator)
        self.links = links if links is not None else LinkModel(scenario)
        self.n = scenario.n
        self.dim = scenario.dim
        self.k = 0
        self.p = np.array([f.p for f in scenario.followers], dtype=np.float64)
        self.v = np.array([f.v for f in scenario.followers], dtype=np.float64)
        self.p0hat = np.zeros_like(self.p)
        self.v0hat = np.zeros_like(self.v)
        self.hears_leader = np.array([i in scenario.topology.leader_links for i in scenario.ids])
        # For follower i (0-based): its neighbours' 0-based indices and the edge index of each.
        self._nbrs: list[tuple[NDArray[np.intp], NDArray[np.intp]]] = []
        edge_of = {}
        for e, (a, b) in enumerate(scenario.topology.edges):
            edge_of[(a, b)] = edge_of[(b, a)] = e
        for i in scenario.ids:
            js = scenario.topology.neighbours(i)
            self._nbrs.append(
                (
                    np.array([j - 1 for j in js], dtype=np.intp),
                    np.array([edge_of[(i, j)] for j in js], dtype=np.intp),
                )
            )
        self.dist: Array = distance_matrix(self.p)
        self.edges_up: NDArray[np.bool_] = np.zeros(len(scenario.topology.edges), dtype=bool)

    def observe(self) -> NDArray[np.bool_]:
        """Distances and link states of the current tick (kept in ``dist`` and ``edges_up``)."""
        self.dist = distance_matrix(self.p)
        self.edges_up = self.links.edges_up(self.k, self.dist)
        return self.edges_up

    def inboxes(self, p0: Array, v0: Array) -> list[Inbox]:
        """What every follower receives for tick k, given the leader's state at tick k."""
        k = self.k
        up = self.observe()
        dist = self.dist
        leader_up = self.links.leader_up(k)
        leader_row = np.concatenate([p0, v0])
        table = np.concatenate([self.p, self.v, self.p0hat, self.v0hat], axis=1)
        out = []
        for i in range(self.n):
            js, es = self._nbrs[i]
            live = js[up[es]]
            nbrs = np.concatenate([(live + 1)[:, np.newaxis].astype(np.float64), table[live]], axis=1)
            idx = sensed_indices(dist, i, self.r_bar)
            sensed = np.concatenate(
                [(idx + 1)[:, np.newaxis].astype(np.float64), self.p[idx] - self.p[i], self.v[idx] - self.v[i]],
                axis=1,
            )
            leader = leader_row if (self.hears_leader[i] and leader_up[i]) else None
            out.append(Inbox(k=k, seq=k, p=self.p[i], v=self.v[i], nbrs=nbrs, sensed=sensed, leader=leader))
        return out

    def advance(self, u: Array, p0hat_next: Array, v0hat_next: Array) -> None:
        """Apply u (N, m) over one period; record the estimates the followers reported."""
        self.p, self.v = self.integrate(self.p, self.v, u, self.dt)
        self.p0hat = p0hat_next
        self.v0hat = v0hat_next
        self.k += 1
