"""The in-process reference run: the world, the leader and every follower in one loop.

It drives the very node cores the processes drive (``world.core.WorldCore``,
``leader.core.LeaderCore``, ``agent.core.AgentCore``) with the same values the processes
exchange, in the tick order of PAPER-NOTES, so a distributed run equals it to the bit, faults
included. Process faults take the meaning ``docs/faults.md`` gives them:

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

from agent.core import AgentCore
from contract.messages import Inbox
from contract.scenario import Scenario
from contract.trajectory import Trajectory
from leader.core import LeaderCore
from world.core import WorldCore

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


def run_reference(scenario: Scenario, progress: Progress | None = None,
                  on_inboxes: InboxHook | None = None) -> ReferenceOutcome:
    """Run the scenario in this process: its trajectory, its loss/rejoin events, and whether a
    loss aborted it (the trajectory then ends at that tick).

    ``on_inboxes(k, inboxes)``, if given, sees what every follower received at tick k (None for
    a lost one): what it sensed, noise included, and its neighbours' rows, delays included (the
    tests of the fault effects compare them with the true trajectory)."""
    ticks = scenario.run.ticks
    dt = scenario.run.dt
    abort = scenario.run.on_agent_loss == "abort"
    deadline = scenario.run.loss_deadline_s
    world = WorldCore(scenario)
    faults = world.links.faults
    leader = LeaderCore(scenario)
    agents: list[AgentCore] = [AgentCore(scenario, i) for i in scenario.ids]
    traj = Trajectory.empty(ticks, scenario.n, scenario.dim, list(scenario.topology.edges))
    events: list[dict[str, Any]] = []
    u = np.zeros_like(world.p)
    p0hat_next = np.zeros_like(world.p)
    v0hat_next = np.zeros_like(world.p)
    for k in range(ticks + 1):
        traj.record_state(k, k * dt, world, leader.p0, leader.v0)
        if k == ticks:
            traj.record_links(k, world.observe(), world.leader_up, world.active)
            break
        frozen: list[int] = []
        for action in faults.process_actions(k):
            if action.role != "agent" or action.fid is None:
                continue
            fid = action.fid
            if action.kind == "kill" and world.active[fid - 1]:
                world.lose(fid)
                events.append({"k": k, "event": "lost", "follower": fid, "cause": "killed (fault)"})
            elif action.kind == "freeze" and world.active[fid - 1] and action.duration > deadline:
                frozen.append(fid)
            elif action.kind == "restart" and not world.active[fid - 1]:
                agents[fid - 1] = AgentCore(scenario, fid, start_tick=k)
                world.rejoin(fid, agents[fid - 1].p0hat, agents[fid - 1].v0hat)
                events.append({"k": k, "event": "rejoin", "follower": fid})
        if abort and events and events[-1]["event"] == "lost":
            return _aborted(traj, k, events, world)
        inboxes = world.inboxes(leader.p0, leader.v0)
        if on_inboxes is not None:
            on_inboxes(k, inboxes)
        traj.record_links(k, world.edge_state, world.leader_up, world.active)
        u[:] = 0.0
        for i, agent in enumerate(agents):
            box = inboxes[i]
            if box is None:
                continue
            out = agent.step(box)
            u[i] = out.u
            p0hat_next[i] = out.p0hat_next
            v0hat_next[i] = out.v0hat_next
        for fid in frozen:
            u[fid - 1] = 0.0
            world.lose(fid)
            events.append({"k": k, "event": "lost", "follower": fid,
                           "cause": f"no control within the {deadline:g} s deadline (frozen, fault)"})
        if abort and frozen:
            return _aborted(traj, k, events, world)
        traj.u[k] = u
        world.advance(u.copy(), p0hat_next.copy(), v0hat_next.copy())
        traj.u0[k] = leader.advance()
        if progress is not None:
            progress(k + 1, ticks)
    return ReferenceOutcome(trajectory=traj, events=events)


def _aborted(traj: Trajectory, k: int, events: list[dict[str, Any]], world: WorldCore) -> ReferenceOutcome:
    last = events[-1]
    message = f"follower {last['follower']} lost at tick {k}: {last['cause']}"
    return ReferenceOutcome(trajectory=traj.truncated(k), events=events, aborted=message)
