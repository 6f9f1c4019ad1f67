"""The world's node logic, free of I/O: true bodies, sensing, the link model, integration.

``inboxes()`` builds what each active follower receives for the current tick; ``advance()``
applies the followers' controls (zero for a lost follower, whose body drifts). The world process
and the in-process reference both drive this class, so they agree to the bit.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from numpy.typing import NDArray

from contract.integrator import integrator
from contract.messages import Inbox
from contract.scenario import Scenario
from world.links import UP, LinkModel
from world.sensing import distance_matrix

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
        self.active = np.ones(self.n, dtype=bool)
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
        # The same, as Python lists: (neighbour index, edge index) pairs, in id order.
        self._nbr_lists = [list(zip(js.tolist(), es.tolist())) for js, es in self._nbrs]
        self._id_column = np.arange(1.0, self.n + 1.0)[:, np.newaxis]  # follower ids as floats
        self.dist: Array = distance_matrix(self.p)
        self.edge_state: NDArray[np.int8] = np.zeros(len(scenario.topology.edges), dtype=np.int8)
        self.leader_up: NDArray[np.bool_] = np.ones(self.n, dtype=bool)
        # What the followers sent at earlier ticks, for delayed links: (tick table, edge states).
        self._history: deque[tuple[Array, NDArray[np.int8]]] = deque(maxlen=self.links.faults.max_delay)

    @property
    def edges_up(self) -> NDArray[np.bool_]:
        return self.edge_state == UP

    def observe(self) -> NDArray[np.int8]:
        """Distances and link states of the current tick (kept in ``dist`` and ``edge_state``)."""
        self.dist = distance_matrix(self.p)
        self.edge_state = self.links.edge_states(self.k, self.dist, self.active)
        self.leader_up = self.links.leader_up(self.k)
        return self.edge_state

    def inboxes(self, p0: Array, v0: Array) -> list[Inbox | None]:
        """What every follower receives for tick k (None for a lost one), given the leader's
        state at tick k. Call once per tick, before ``advance``.

        The rows are built as Python lists of floats, the form they travel in (msgpack): the
        world process packs them as they are and the reference hands them to the followers'
        cores as they are; either way the follower sees the same float64 values.
        """
        k = self.k
        state = self.observe()
        faults = self.links.faults
        sigma_p, sigma_v = faults.noise_sigmas(k)
        noisy = sigma_p > 0.0 or sigma_v > 0.0
        p_meas, v_meas = self.p, self.v
        if noisy:  # what each follower senses of itself (and reports to its neighbours)
            p_meas = self.p + faults.noise(self.p.shape, sigma_p)
            v_meas = self.v + faults.noise(self.v.shape, sigma_v)
        table = np.concatenate([p_meas, v_meas, self.p0hat, self.v0hat], axis=1)
        # Row j as a neighbour sends it, [j+1, p, v, p0hat, v0hat]: built once, shared by every
        # inbox it goes into (nobody mutates a row).
        id_rows = np.concatenate([self._id_column, table], axis=1).tolist()
        p_list, v_list = p_meas.tolist(), v_meas.tolist()
        up = (state == UP).tolist()
        delays = faults.delays(k) if faults.max_delay else {}
        sensed = self._sensed_rows(noisy, sigma_p, sigma_v)
        leader_row = np.concatenate([p0, v0]).tolist()
        leader_up = (self.hears_leader & self.leader_up).tolist()
        out: list[Inbox | None] = []
        for i in range(self.n):
            if not self.active[i]:
                out.append(None)
                continue
            delayed: list[tuple[int, int]] = []
            if not delays:
                nbrs = [id_rows[j] for j, e in self._nbr_lists[i] if up[e]]
            else:
                js, es = self._nbrs[i]
                nbr_array, delayed = self._delayed_rows(js, es, state, table, delays)
                nbrs = nbr_array.tolist()
            out.append(
                Inbox(k=k, seq=k, p=p_list[i], v=v_list[i], nbrs=nbrs, sensed=sensed[i],
                      leader=leader_row if leader_up[i] else None, delayed=tuple(delayed))
            )
        if faults.max_delay:
            self._history.append((table, state.copy()))
        return out

    def _sensed_rows(self, noisy: bool, sigma_p: float, sigma_v: float) -> list[list[list[float]]]:
        """Per follower, its rows [j, p_j - p_i, v_j - v_i] for every agent within r_bar, by id.

        Lost followers sense nothing (and draw no noise); their bodies are still sensed."""
        out: list[list[list[float]]] = [[] for _ in range(self.n)]
        near = self.dist <= self.r_bar
        np.fill_diagonal(near, False)
        near &= self.active[:, np.newaxis]
        ii, jj = np.nonzero(near)  # row-major: by i, then by j
        if ii.size == 0:
            return out
        rel_p = self.p[jj] - self.p[ii]
        rel_v = self.v[jj] - self.v[ii]
        if noisy:  # what follower i senses of the others, for CA: drawn follower by follower
            starts = np.searchsorted(ii, np.arange(self.n))
            ends = np.searchsorted(ii, np.arange(self.n), side="right")
            for i in range(self.n):
                a, b = int(starts[i]), int(ends[i])
                if b > a:
                    rel_p[a:b] = rel_p[a:b] + self.links.faults.noise((b - a, self.dim), sigma_p)
                    rel_v[a:b] = rel_v[a:b] + self.links.faults.noise((b - a, self.dim), sigma_v)
        table = np.concatenate([(jj + 1)[:, np.newaxis].astype(np.float64), rel_p, rel_v], axis=1).tolist()
        for i, row in zip(ii.tolist(), table):
            out[i].append(row)
        return out

    def _delayed_rows(self, js: NDArray[np.intp], es: NDArray[np.intp], state: NDArray[np.int8],
                      table: Array, delays: dict[int, int]) -> tuple[Array, list[tuple[int, int]]]:
        """Neighbour rows when some links are delayed: a delayed link carries the sender's
        tick k-n data, and only if the link was up at tick k-n as well as now (docs/model.md)."""
        rows = []
        delayed: list[tuple[int, int]] = []
        for j, e in zip(js, es):
            if state[e] != UP:
                continue
            lag = delays.get(int(e), 0)
            if lag == 0:
                rows.append(np.concatenate([[j + 1.0], table[j]]))
                continue
            if lag > len(self._history):
                continue  # no message that old exists yet: nothing arrives
            old_table, old_state = self._history[-lag]
            if old_state[e] != UP:
                continue  # the link was down when that older message was sent
            rows.append(np.concatenate([[j + 1.0], old_table[j]]))
            delayed.append((int(j) + 1, lag))
        nbrs = np.array(rows) if rows else np.zeros((0, 1 + 4 * self.dim))
        return nbrs, delayed

    def advance(self, u: Array, p0hat_next: Array, v0hat_next: Array) -> None:
        """Apply u (N, m) over one period (rows of lost followers must be 0); record the
        estimates the followers reported (a lost follower's stay as they were)."""
        self.p, self.v = self.integrate(self.p, self.v, u, self.dt)
        if self.active.all():
            self.p0hat, self.v0hat = p0hat_next, v0hat_next
        else:
            self.p0hat = np.where(self.active[:, np.newaxis], p0hat_next, self.p0hat)
            self.v0hat = np.where(self.active[:, np.newaxis], v0hat_next, self.v0hat)
        self.k += 1

    def lose(self, fid: int) -> None:
        """Follower fid is lost from the current tick on: no inbox, links down, body drifts."""
        self.active[fid - 1] = False

    def rejoin(self, fid: int, p0hat: Array, v0hat: Array) -> None:
        """Follower fid is back from the current tick on, with the estimates it brought."""
        self.active[fid - 1] = True
        self.p0hat[fid - 1] = p0hat
        self.v0hat[fid - 1] = v0hat
