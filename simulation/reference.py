"""The in-process reference run: the world, the leader and every follower in one loop.

It drives the very node cores the processes drive (``world.core.WorldCore``,
``leader.core.LeaderCore``, ``agent.core.AgentCore``) with the same values the processes
exchange, in the world's one tick sequence (``world/tick.py``, the order of docs/model.md, "One
tick"), so a distributed run equals it to the bit, faults included. Process faults take the meaning
``docs/faults.md`` gives them:

* kill of follower i at tick k: gone before tick k (no inbox, links down from k, u_i(k) = 0);
* freeze of follower i at tick k longer than ``run.loss_deadline_s``: it got tick k's inbox but
  never answered: u_i(k) = 0 and its links are down from tick k+1; a shorter freeze changes
  nothing but the wall time;
* restart of a lost follower at tick k: back before tick k with a fresh estimator;
* under ``on_agent_loss = "abort"`` the first loss ends the run at that tick.
Faults of the world or the leader process exist only in distributed runs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from formation.agent.core import AgentCore
from formation.contract.messages.lockstep import Inbox, NbrData
from formation.contract.scenario import Scenario
from formation.contract.trajectory import Trajectory
from formation.leader.core import LeaderCore
from formation.world.core import WorldCore
from formation.world.tick import Answers, TickSteps, run_ticks

Progress = Callable[[int, int], None]
InboxHook = Callable[[int, list[Inbox | None]], None]


@dataclass
class ReferenceOutcome:
    trajectory: Trajectory
    events: list[dict[str, Any]] = field(default_factory=list)
    aborted: str | None = None


def simulate_reference(scenario: Scenario, progress: Progress | None = None) -> Trajectory:
    """Run the scenario in this process and return its trajectory."""
    return run_reference(scenario, progress).trajectory


def run_reference(
    scenario: Scenario, progress: Progress | None = None, on_inboxes: InboxHook | None = None
) -> ReferenceOutcome:
    """Run the scenario in this process: its trajectory, its loss/rejoin events, and whether a
    loss aborted it (the trajectory then ends at that tick).

    ``on_inboxes(k, inboxes)``, if given, sees what every follower's law took at tick k (None for
    a lost one): the world's inbox (what it sensed, noise included) with the rows of the
    neighbours' data that crossed a live link, delays included (the tests of the fault effects
    compare them with the true trajectory)."""
    world = WorldCore(scenario)
    edges = list(scenario.topology.edges)
    traj = Trajectory.empty(scenario.run.ticks, scenario.n, scenario.dim, edges)
    steps = InProcess(scenario, world, progress, on_inboxes)
    try:
        run_ticks(world, traj, steps)
    except _Aborted:
        last = steps.events[-1]
        message = f"follower {last['follower']} lost at tick {world.k}: {last['cause']}"
        return ReferenceOutcome(
            trajectory=traj.truncated(world.k), events=steps.events, aborted=message
        )
    return ReferenceOutcome(trajectory=traj, events=steps.events)


class _Aborted(Exception):
    """A loss under ``on_agent_loss = "abort"``: the run ends at this tick."""


class InProcess(TickSteps):
    """The tick sequence's steps in one process: the leader's and every follower's core called
    directly, the process faults as ``docs/faults.md`` gives them (the module's docstring)."""

    def __init__(
        self,
        scenario: Scenario,
        world: WorldCore,
        progress: Progress | None,
        on_inboxes: InboxHook | None,
    ) -> None:
        self.scenario = scenario
        self.world = world
        self.progress = progress
        self.on_inboxes = on_inboxes
        self.ticks = scenario.run.ticks
        self.abort = scenario.run.on_agent_loss == "abort"
        self.deadline = scenario.run.loss_deadline_s
        self.leader = LeaderCore(scenario)
        self.agents: list[AgentCore] = [AgentCore(scenario, i) for i in scenario.ids]
        self.events: list[dict[str, Any]] = []
        self.frozen: list[int] = []
        self.u = np.zeros_like(world.p)
        self.p0hat_next = np.zeros_like(world.p)
        self.v0hat_next = np.zeros_like(world.p)

    def leader_at(self, k: int) -> LeaderCore:
        while self.leader.tick < k:
            self.leader.advance()
        return self.leader

    def process_changes(self, k: int) -> None:
        world, events = self.world, self.events
        self.frozen = frozen = []
        for action in world.links.faults.process_actions(k):
            if action.role != "agent" or action.fid is None:
                continue
            fid = action.fid
            if action.kind == "kill" and world.active[fid - 1]:
                world.lose(fid)
                events.append({"k": k, "event": "lost", "follower": fid, "cause": "killed (fault)"})
            elif (
                action.kind == "freeze"
                and world.active[fid - 1]
                and action.duration > self.deadline
            ):
                frozen.append(fid)
            elif action.kind == "restart" and not world.active[fid - 1]:
                agent = self.agents[fid - 1] = AgentCore(self.scenario, fid, start_tick=k)
                world.rejoin(fid, agent.p0hat, agent.v0hat)
                events.append({"k": k, "event": "rejoin", "follower": fid})
                # its neighbours send it again their data of this tick (sent before it was back)
                for j in self.scenario.topology.neighbours(fid):
                    data = self.agents[j - 1].reports.get(k)
                    if world.active[j - 1] and data is not None:
                        self._receive(fid, j, data)
        if self.abort and events and events[-1]["event"] == "lost":
            raise _Aborted

    def _receive(self, fid: int, src: int, data: NbrData) -> None:
        """Follower fid's radio receives neighbour src's data (as its process would)."""
        cause = self.agents[fid - 1].radio.receive(src, data, self.agents[fid - 1].tick)
        assert cause is None, f"follower {fid} dropped {src}'s data of tick {data.k}: {cause}"

    def _send(self, src: int, data: NbrData) -> None:
        """Follower src's data to every graph neighbour that is there to receive it."""
        active = self.world.active
        for j in self.scenario.topology.neighbours(src):
            if active[j - 1]:
                self._receive(j, src, data)

    def answers(self, k: int, inboxes: list[Inbox | None]) -> Answers:
        u, p0hat_next, v0hat_next = self.u, self.p0hat_next, self.v0hat_next
        u[:] = 0.0
        agents = self.agents
        for i, box in enumerate(inboxes):  # tick 0, a rejoin: its data of tick k, sent at once
            if box is not None and (first := agents[i].first_report(box)) is not None:
                self._send(i + 1, first)
        heard: list[Inbox | None] = [None] * len(agents)
        for i, agent in enumerate(agents):
            box = inboxes[i]
            if box is None:
                continue
            ans = agent.answer(box)
            heard[i] = ans.heard
            u[i] = ans.out.u
            p0hat_next[i] = ans.out.p0hat_next
            v0hat_next[i] = ans.out.v0hat_next
            if i + 1 not in self.frozen:  # a frozen follower sends nothing
                self._send(i + 1, ans.data)
        if self.on_inboxes is not None:
            self.on_inboxes(k, heard)
        for fid in self.frozen:  # it got tick k's inbox but never answered
            u[fid - 1] = 0.0
            self.world.lose(fid)
            cause = f"no control within the {self.deadline:g} s deadline (frozen, fault)"
            self.events.append({"k": k, "event": "lost", "follower": fid, "cause": cause})
        if self.abort and self.frozen:
            raise _Aborted
        return Answers(u.copy(), p0hat_next.copy(), v0hat_next.copy())

    def end_tick(self, k: int) -> None:
        if self.progress is not None:
            self.progress(k + 1, self.ticks)
