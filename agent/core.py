"""One follower's node logic, free of I/O: ``AgentCore.answer(inbox) -> Answer``.

The follower process feeds it the world's inbox and its neighbours' data as they come from
Zenoh (``radio``, ``agent/radio.py``); the in-process reference feeds it the very same values
directly. Both therefore run identical code. ``step`` is the law on an inbox whose neighbour
rows are already there (what ``answer`` does after the radio, and what ``replay --verify`` re-runs).
"""

from __future__ import annotations

from dataclasses import dataclass

from formation.agent.law import FollowerInputs, FollowerOutput, Rows, follower_step
from formation.agent.radio import Radio
from formation.contract.integrator import float_integrator
from formation.contract.messages.lockstep import Inbox, NbrData
from formation.contract.scenario import Scenario


@dataclass(slots=True)
class Answer:
    """What follower i produces for tick k: the law's output, the inbox as the law took it (its
    neighbour rows filled in by the radio), and its own data of tick k+1 for its neighbours."""

    out: FollowerOutput
    heard: Inbox
    data: NbrData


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
        self._nbr_taus: dict[
            tuple[int, ...], tuple[list, list]
        ] = {}  # constant offsets, by neighbour set
        max_delay = max((f.ticks for f in scenario.faults if f.kind == "delay"), default=0)
        self.radio = Radio(fid, scenario.topology.neighbours(fid), max_delay)
        self._integrate = float_integrator(scenario.run.integrator)
        # This follower's own data, by the tick it is for, as sent to its neighbours (the last
        # few: a neighbour that rejoins is sent the current one again).
        self.reports: dict[int, NbrData] = {}

    def _taus(self, t: float) -> _LazyTaus:
        """The offsets at t, by follower id (evaluated on first use, once per tick)."""
        if self._constant:  # the same at every t: the cache grows, never changes
            return _LazyTaus(self._offsets, t, self._tau_cache)
        return _LazyTaus(self._offsets, t, {})

    def inputs(self, inbox: Inbox) -> FollowerInputs:
        """FollowerInputs for tick ``inbox.k`` from an inbox and this follower's own state.

        The inbox rows are sequences of floats (lists as decoded from msgpack, or numpy rows):
        ``[j, p, v, p0hat, v0hat]`` per neighbour, ``[j, p_j - p_i, v_j - v_i]`` per sensed
        agent."""
        m = self.dim
        t = inbox.k * self.law.dt
        taus = self._taus(t)
        tau_p, tau_v, dtau_v = taus[self.fid]
        rows = inbox.nbrs
        nbr_p: Rows  # lists built here, or () when no neighbour row came
        nbr_v: Rows
        nbr_p0hat: Rows
        nbr_v0hat: Rows
        nbr_tau_p: Rows
        nbr_tau_v: Rows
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
        ca_rows = inbox.ca_rows
        rel_p: Rows
        rel_v: Rows
        if len(ca_rows):
            rel_p = [row[1 : 1 + m] for row in ca_rows]
            rel_v = [row[1 + m : 1 + 2 * m] for row in ca_rows]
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

    def first_report(self, inbox: Inbox) -> NbrData | None:
        """At this follower's first tick (tick 0, or the tick it rejoins at) it has sent its
        neighbours no data of that tick yet: its data of tick ``inbox.k`` (the inbox's sensed p, v
        and its fresh estimates), to send at once. None on every other tick."""
        if inbox.k in self.reports:
            return None
        return self._report(NbrData(inbox.k, 0, self.fid, inbox.p, inbox.v, self.p0hat, self.v0hat))

    def answer(
        self, inbox: Inbox, unheard: tuple[int, ...] = (), gone: tuple[int, ...] = ()
    ) -> Answer:
        """Tick ``inbox.k``: the radio applies the inbox's link states to the neighbours' data
        (``unheard``: with network links, the neighbours whose data did not arrive in time;
        ``gone``: those whose process left before it sent it), the law steps, and this
        follower's data of tick k+1 is made for its neighbours: p, v of tick k+1 integrated here
        with the run's integrator from its true state (its sensed one, unless noise is on) and
        u(k), plus the noise the world drew for its tick k+1 sensing; the estimates of tick k+1.
        The same values the world will sense and hold for it."""
        heard = self.radio.deliver(inbox, unheard, gone)
        out = self.step(heard)
        p = inbox.p if inbox.true_p is None else inbox.true_p
        v = inbox.v if inbox.true_v is None else inbox.true_v
        p_next, v_next = self._integrate(p, v, out.u, self.law.dt)
        if inbox.noise_p is not None:
            assert inbox.noise_v is not None
            p_next = [a + b for a, b in zip(p_next, inbox.noise_p, strict=False)]
            v_next = [a + b for a, b in zip(v_next, inbox.noise_v, strict=False)]
        data = self._report(
            NbrData(inbox.k + 1, 0, self.fid, p_next, v_next, out.p0hat_next, out.v0hat_next)
        )
        return Answer(out, heard, data)

    def _report(self, data: NbrData) -> NbrData:
        reports = self.reports
        reports[data.k] = data
        for t in [t for t in reports if t < data.k - 2]:
            del reports[t]
        return data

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

    def __getitem__(
        self, fid: int
    ) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        got = self._known.get(fid)
        if got is None:
            got = self._known[fid] = self._offsets[fid - 1].at(self._t)
        return got
