"""One follower's node logic, free of I/O: ``AgentCore.step(inbox) -> FollowerOutput``.

The follower process feeds it the inbox messages it receives from Zenoh; the in-process
reference feeds it the very same Inbox values directly. Both therefore run identical code.
"""

from __future__ import annotations

from agent.law import FollowerInputs, FollowerOutput, follower_step
from contract.messages import Inbox
from contract.scenario import Scenario


class AgentCore:
    """Follower ``fid`` (1-based): its estimator state and the law, one tick at a time."""

    def __init__(self, scenario: Scenario, fid: int, start_tick: int | None = 0) -> None:
        """``start_tick`` None: a (re)joining follower takes the tick of its first inbox."""
        if not 1 <= fid <= scenario.n:
            raise ValueError(f"follower id {fid} is not in 1..{scenario.n}")
        self.scenario = scenario
        self.law = scenario.law
        self.fid = fid
        self.dim = scenario.dim
        self.tick = start_tick
        # A (re)started follower has a fresh estimator: p0hat = v0hat = 0 (docs/model.md).
        self.p0hat: list[float] = [0.0] * self.dim
        self.v0hat: list[float] = [0.0] * self.dim
        self._offsets = [f.tau for f in scenario.followers]
        # Only this follower's and its graph neighbours' offsets are ever needed.
        wanted = {fid, *scenario.topology.neighbours(fid)}
        self._constant = all(self._offsets[i - 1].is_constant for i in wanted)
        self._tau_cache = {i: self._offsets[i - 1].at(0.0) for i in wanted}
        self._nbr_taus: dict[tuple[int, ...], tuple[list, list]] = {}  # constant offsets, by neighbour set

    def _taus(self, t: float) -> _LazyTaus:
        """The offsets at t, by follower id (evaluated on first use, once per tick)."""
        if self._constant:  # the same at every t: the cache grows, never changes
            return _LazyTaus(self._offsets, t, self._tau_cache)
        return _LazyTaus(self._offsets, t, {})

    def inputs(self, inbox: Inbox) -> FollowerInputs:
        """FollowerInputs for tick ``inbox.k`` from an inbox and this follower's own state.

        The inbox rows are sequences of floats (lists as decoded from msgpack, or numpy rows):
        ``[j, p, v, p0hat, v0hat]`` per neighbour, ``[j, p_j - p_i, v_j - v_i]`` per sensed agent."""
        m = self.dim
        t = inbox.k * self.law.dt
        taus = self._taus(t)
        tau_p, tau_v, dtau_v = taus[self.fid]
        rows = inbox.nbrs
        if len(rows):
            m1, m2, m3, m4 = 1 + m, 1 + 2 * m, 1 + 3 * m, 1 + 4 * m
            id_list, nbr_p, nbr_v, nbr_p0hat, nbr_v0hat = [], [], [], [], []
            for row in rows:
                id_list.append(int(row[0]))
                nbr_p.append(row[1:m1])
                nbr_v.append(row[m1:m2])
                nbr_p0hat.append(row[m2:m3])
                nbr_v0hat.append(row[m3:m4])
            ids = tuple(id_list)
            if inbox.delayed:
                # A delayed row is the sender's tick k-n data: its offsets are those of tick k-n.
                lag = dict(inbox.delayed)
                old = {n: self._taus((inbox.k - n) * self.law.dt) for n in set(lag.values())}
                nbr_taus = [old[lag[j]][j] if j in lag else taus[j] for j in ids]
                nbr_tau_p = [x[0] for x in nbr_taus]
                nbr_tau_v = [x[1] for x in nbr_taus]
            elif self._constant:  # the same offsets for the same neighbours at every tick
                got = self._nbr_taus.get(ids)
                if got is None:
                    nbr_taus = [taus[j] for j in ids]
                    got = self._nbr_taus[ids] = ([x[0] for x in nbr_taus], [x[1] for x in nbr_taus])
                nbr_tau_p, nbr_tau_v = got
            else:
                nbr_taus = [taus[j] for j in ids]
                nbr_tau_p = [x[0] for x in nbr_taus]
                nbr_tau_v = [x[1] for x in nbr_taus]
        else:
            ids = ()
            nbr_p = nbr_v = nbr_p0hat = nbr_v0hat = nbr_tau_p = nbr_tau_v = ()
        sensed = inbox.sensed
        if len(sensed):
            rel_p = [row[1 : 1 + m] for row in sensed]
            rel_v = [row[1 + m : 1 + 2 * m] for row in sensed]
        else:
            rel_p = rel_v = ()
        leader = inbox.leader
        return FollowerInputs(
            p=inbox.p,
            v=inbox.v,
            p0hat=self.p0hat,
            v0hat=self.v0hat,
            tau_p=tau_p,
            tau_v=tau_v,
            dtau_v=dtau_v,
            nbr_ids=ids,
            nbr_p=nbr_p,
            nbr_v=nbr_v,
            nbr_p0hat=nbr_p0hat,
            nbr_v0hat=nbr_v0hat,
            nbr_tau_p=nbr_tau_p,
            nbr_tau_v=nbr_tau_v,
            leader_p0=None if leader is None else leader[:m],
            leader_v0=None if leader is None else leader[m : 2 * m],
            sensed_rel_p=rel_p,
            sensed_rel_v=rel_v,
        )

    def step(self, inbox: Inbox) -> FollowerOutput:
        """Compute tick ``inbox.k`` (which must be the next tick) and advance the estimator."""
        if self.tick is None:
            self.tick = inbox.k
        if inbox.k != self.tick:
            raise ValueError(f"follower {self.fid}: got tick {inbox.k}, expected {self.tick}")
        out = follower_step(self.inputs(inbox), self.law)
        self.p0hat = out.p0hat_next
        self.v0hat = out.v0hat_next
        self.tick += 1
        return out


class _LazyTaus:
    """tau(t) by follower id, computed on first use (Offset.at is the only formula)."""

    def __init__(self, offsets: list, t: float, known: dict) -> None:
        self._offsets = offsets
        self._t = t
        self._known = known

    def __getitem__(self, fid: int) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        got = self._known.get(fid)
        if got is None:
            got = self._known[fid] = self._offsets[fid - 1].at(self._t)
        return got
