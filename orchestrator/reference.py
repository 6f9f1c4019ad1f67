"""The in-process reference run: the world, the leader and every follower in one loop.

It drives the very node cores the processes drive (``world.core.WorldCore``,
``leader.core.LeaderCore``, ``agent.core.AgentCore``) with the same values the processes
exchange, in the tick order of PAPER-NOTES, so a distributed run equals it to the bit.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from agent.core import AgentCore
from contract.scenario import Scenario
from leader.core import LeaderCore
from orchestrator.results import Trajectory
from world.core import WorldCore

Progress = Callable[[int, int], None]


def simulate_reference(scenario: Scenario, progress: Progress | None = None) -> Trajectory:
    """Run the scenario in this process and return its trajectory."""
    ticks = scenario.run.ticks
    dt = scenario.run.dt
    world = WorldCore(scenario)
    leader = LeaderCore(scenario)
    agents = [AgentCore(scenario, i) for i in scenario.ids]
    traj = Trajectory.empty(ticks, scenario.n, scenario.dim, list(scenario.topology.edges))
    u = np.empty_like(world.p)
    p0hat_next = np.empty_like(world.p)
    v0hat_next = np.empty_like(world.p)
    for k in range(ticks + 1):
        traj.t[k] = k * dt
        traj.p[k], traj.v[k] = world.p, world.v
        traj.p0hat[k], traj.v0hat[k] = world.p0hat, world.v0hat
        traj.p0[k], traj.v0[k] = leader.p0, leader.v0
        if k == ticks:
            traj.link_up[k] = world.observe()
            break
        inboxes = world.inboxes(leader.p0, leader.v0)
        traj.link_up[k] = world.edges_up
        for i, agent in enumerate(agents):
            out = agent.step(inboxes[i])
            u[i] = out.u
            p0hat_next[i] = out.p0hat_next
            v0hat_next[i] = out.v0hat_next
        traj.u[k] = u
        world.advance(u.copy(), p0hat_next.copy(), v0hat_next.copy())
        traj.u0[k] = leader.advance()
        if progress is not None:
            progress(k + 1, ticks)
    return traj

