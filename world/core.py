"""The world's node logic, free of I/O: true bodies, sensing, the link model, integration.

``inboxes()`` builds what each active follower receives from the world for the current tick
(what is its own: its sensing, the states of its links); ``advance()`` applies the followers'
controls (zero for a lost follower, whose body drifts). The world process and the in-process
reference both drive this class, so they agree to the bit. The followers' data for each other
does not pass here: it goes from neighbour to neighbour (docs/architecture.md).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from formation.contract.geometry import distance_matrix
from formation.contract.integrator import integrator
from formation.contract.messages.lockstep import Inbox
from formation.contract.radio import TOO_OLD, UP
from formation.contract.scenario import Scenario
from formation.world.links import LinkModel

Array = NDArray[np.float64]
# a vector as it comes: a list (decoded from a message) or a numpy row
AnyVector = Sequence[float] | Array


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
        # For follower i (0-based): (neighbour index, edge index) pairs, its neighbours in id order.
        edge_of = {}
        for e, (a, b) in enumerate(scenario.topology.edges):
            edge_of[(a, b)] = edge_of[(b, a)] = e
        self._nbr_lists = [
            [(j - 1, edge_of[(i, j)]) for j in scenario.topology.neighbours(i)]
            for i in scenario.ids
        ]
        self.dist: Array = distance_matrix(self.p)
        self.edge_state: NDArray[np.int8] = np.zeros(len(scenario.topology.edges), dtype=np.int8)
        self.leader_up: NDArray[np.bool_] = np.ones(self.n, dtype=bool)
        # The link states of earlier ticks, for delayed links; the leader's state and the leader
        # links' of earlier ticks, for delayed leader links.
        self._history: deque[NDArray[np.int8]] = deque(maxlen=self.links.faults.max_delay)
        self._leader_history: deque[tuple[list[float], list[bool]]] = deque(
            maxlen=self.links.faults.max_delay
        )
        # The noise of the followers' own sensing, drawn one tick ahead: (tick, p noise, v noise).
        self._noise: tuple[int, Array, Array] | None = None
        self._was_active = self.active.copy()  # at the last inboxes(): who is back at this tick

    @property
    def edges_up(self) -> NDArray[np.bool_]:
        return self.edge_state == UP

    def observe(self) -> NDArray[np.int8]:
        """Distances and link states of the current tick (kept in ``dist`` and ``edge_state``)."""
        self.dist = distance_matrix(self.p)
        self.edge_state = self.links.edge_states(self.k, self.dist, self.active)
        self.leader_up = self.links.leader_up(self.k)
        return self.edge_state

    def _own_noise(self, k: int, sigma_p: float, sigma_v: float) -> tuple[Array, Array]:
        """The noise of every follower's sensing of itself at tick k: drawn at tick k - 1 (after
        that tick's CA noise, the order the draws have always had), or now at the first tick."""
        held = self._noise
        if held is not None and held[0] == k:
            return held[1], held[2]
        faults = self.links.faults
        return faults.noise(self.p.shape, sigma_p), faults.noise(self.v.shape, sigma_v)

    def inboxes(self, p0: AnyVector, v0: AnyVector) -> list[Inbox | None]:
        """What every follower receives from the world for tick k (None for a lost one), given the
        leader's state at tick k. Call once per tick, before ``advance``.

        Per follower: its sensed p, v; its CA sensing; one link code per graph neighbour
        (``contract/radio.py``: up, or why the neighbour's data does not reach it) and the delay of
        each delayed link; the leader's state if it hears it; the neighbours that rejoin now. With
        noise on at tick k its true p, v; with noise on at tick k+1 the noise drawn for its sensing
        then (docs/architecture.md: it reports its tick k+1 state to its neighbours as they would
        sense it). Vectors are Python lists of floats, the form they travel in (msgpack); the
        world process packs them as they are and the reference hands them to the followers' cores
        as they are.
        """
        k = self.k
        state = self.observe()
        faults = self.links.faults
        sigma_p, sigma_v = faults.noise_sigmas(k)
        noisy = sigma_p > 0.0 or sigma_v > 0.0
        p_meas, v_meas = self.p, self.v
        if noisy:  # what each follower senses of itself (and reports to its neighbours)
            noise_p, noise_v = self._own_noise(k, sigma_p, sigma_v)
            p_meas = self.p + noise_p
            v_meas = self.v + noise_v
        p_list, v_list = p_meas.tolist(), v_meas.tolist()
        codes = state.tolist()
        delays = faults.delays(k) if faults.max_delay else {}
        ca_rows = self._ca_rows(noisy, sigma_p, sigma_v)
        ahead_p, ahead_v = faults.noise_sigmas(k + 1)
        next_noise: tuple[list, list] | None = None
        if ahead_p > 0.0 or ahead_v > 0.0:  # drawn now: after this tick's CA noise, as always
            n_p, n_v = faults.noise(self.p.shape, ahead_p), faults.noise(self.v.shape, ahead_v)
            self._noise = (k + 1, n_p, n_v)
            next_noise = (n_p.tolist(), n_v.tolist())
        true_p = self.p.tolist() if noisy else None
        true_v = self.v.tolist() if noisy else None
        back = (self.active & ~self._was_active).tolist()  # rejoined at this tick
        self._was_active = self.active.copy()
        leader_row = np.concatenate([p0, v0]).tolist()
        leader_up = (self.hears_leader & self.leader_up).tolist()
        leader_lags = faults.leader_delays(k) if faults.max_delay else {}
        leader_rows = self._leader_rows(leader_row, leader_up, leader_lags)
        out: list[Inbox | None] = []
        for i in range(self.n):
            if not self.active[i]:
                out.append(None)
                continue
            delayed: list[tuple[int, int]] = []
            if not delays:
                links = tuple([codes[e] for _j, e in self._nbr_lists[i]])
            else:
                links, delayed = self._delayed_links(i, state, delays)
            out.append(
                Inbox(
                    k=k,
                    seq=k,
                    p=p_list[i],
                    v=v_list[i],
                    nbrs=(),
                    ca_rows=ca_rows[i],
                    leader=leader_rows[i],
                    delayed=tuple(delayed),
                    links=links,
                    true_p=None if true_p is None else true_p[i],
                    true_v=None if true_v is None else true_v[i],
                    noise_p=None if next_noise is None else next_noise[0][i],
                    noise_v=None if next_noise is None else next_noise[1][i],
                    rejoined=tuple([j + 1 for j, _e in self._nbr_lists[i] if back[j]])
                    if any(back)
                    else (),
                )
            )
        if faults.max_delay:
            self._history.append(state.copy())
            self._leader_history.append((leader_row, leader_up))
        return out

    def _leader_rows(
        self, row: list[float], up: list[bool], delays: dict[int, int]
    ) -> list[list[float] | None]:
        """Per follower, the leader's state its inbox carries: this tick's over a live leader
        link; over one delayed by n the state of tick k-n, and only if the link was up then as
        well as now (before tick n nothing: no state that old exists); None when not heard."""
        out: list[list[float] | None] = [row if heard else None for heard in up]
        for i, lag in delays.items():
            if not up[i]:
                continue
            if lag > len(self._leader_history):
                out[i] = None
            else:
                old_row, old_up = self._leader_history[-lag]
                out[i] = old_row if old_up[i] else None
        return out

    def _ca_rows(self, noisy: bool, sigma_p: float, sigma_v: float) -> list[list[list[float]]]:
        """Per follower, its CA sensing: rows [j, p_j - p_i, v_j - v_i] for every agent within
        r_bar, by id.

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
        table = np.concatenate(
            [(jj + 1)[:, np.newaxis].astype(np.float64), rel_p, rel_v], axis=1
        ).tolist()
        for i, row in zip(ii.tolist(), table, strict=False):
            out[i].append(row)
        return out

    def _delayed_links(
        self, i: int, state: NDArray[np.int8], delays: dict[int, int]
    ) -> tuple[tuple[int, ...], list[tuple[int, int]]]:
        """Follower i's link codes when some links are delayed: a link delayed by n carries the
        sender's tick k-n data, and only if the link was up at tick k-n as well as now
        (docs/model.md); else the cause it was down then (or, before tick n, ``TOO_OLD``)."""
        codes: list[int] = []
        delayed: list[tuple[int, int]] = []
        for j, e in self._nbr_lists[i]:
            code = int(state[e])
            lag = delays.get(e, 0)
            if code == UP and lag:
                if lag > len(self._history):
                    code = TOO_OLD  # no message that old exists yet: nothing arrives
                else:
                    code = int(self._history[-lag][e])  # down when that older message was sent?
                    if code == UP:
                        delayed.append((j + 1, lag))
            codes.append(code)
        return tuple(codes), delayed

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

    def rejoin(self, fid: int, p0hat: AnyVector, v0hat: AnyVector) -> None:
        """Follower fid is back from the current tick on, with the estimates it brought."""
        self.active[fid - 1] = True
        self.p0hat[fid - 1] = p0hat
        self.v0hat[fid - 1] = v0hat
