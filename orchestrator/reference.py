"""The in-process reference run: every follower's law, the leader and the world in one loop.

It calls the very functions the processes call (``agent.law.follower_step``,
``leader.profiles.leader_step``, ``world.integrator``, ``world.sensing``), in the tick order of
PAPER-NOTES, so a distributed run must equal it to the bit.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from agent.law import FollowerInputs, follower_step
from contract.scenario import Scenario
from leader.profiles import leader_step
from orchestrator.results import Trajectory
from world.integrator import integrator
from world.sensing import distance_matrix, range_up, sense

Progress = Callable[[int, int], None]


def initial_state(scenario: Scenario) -> tuple[np.ndarray, ...]:
    """(P, V, P0hat, V0hat, p0, v0) at tick 0: estimators start at 0 (PAPER-NOTES)."""
    p = np.array([f.p for f in scenario.followers], dtype=np.float64)
    v = np.array([f.v for f in scenario.followers], dtype=np.float64)
    p0 = np.array(scenario.leader.p, dtype=np.float64)
    v0 = np.array(scenario.leader.v, dtype=np.float64)
    return p, v, np.zeros_like(p), np.zeros_like(v), p0, v0


def edge_index(scenario: Scenario) -> dict[tuple[int, int], int]:
    """Map (i, j) and (j, i) (1-based) to the edge's position in the topology's edge list."""
    out: dict[tuple[int, int], int] = {}
    for e, (a, b) in enumerate(scenario.topology.edges):
        out[(a, b)] = e
        out[(b, a)] = e
    return out


def simulate_reference(scenario: Scenario, progress: Progress | None = None) -> Trajectory:
    """Run the scenario in this process and return its trajectory."""
    law = scenario.law
    dt = scenario.run.dt
    ticks = scenario.run.ticks
    n = scenario.n
    integrate = integrator(scenario.run.integrator)
    edges = list(scenario.topology.edges)
    eidx = edge_index(scenario)
    neighbours = [scenario.topology.neighbours(i) for i in scenario.ids]
    hears_leader = [i in scenario.topology.leader_links for i in scenario.ids]
    traj = Trajectory.empty(ticks, n, scenario.dim, edges)
    p, v, p0hat, v0hat, p0, v0 = initial_state(scenario)
    empty = np.zeros((0, scenario.dim))
    constant_taus = all(f.tau.is_constant for f in scenario.followers)
    taus = [f.tau.at(0.0) for f in scenario.followers]

    for k in range(ticks + 1):
        t = k * dt
        dist = distance_matrix(p)
        up = range_up(dist, edges, law.R_out)
        traj.t[k] = t
        traj.p[k], traj.v[k], traj.p0hat[k], traj.v0hat[k] = p, v, p0hat, v0hat
        traj.p0[k], traj.v0[k] = p0, v0
        traj.link_up[k] = up
        if k == ticks:
            break
        if not constant_taus:
            taus = [f.tau.at(t) for f in scenario.followers]
        u = np.empty_like(p)
        p0hat_next = np.empty_like(p0hat)
        v0hat_next = np.empty_like(v0hat)
        for i in range(n):
            live = [j - 1 for j in neighbours[i] if up[eidx[(i + 1, j)]]]
            _, rel_p, rel_v = sense(p, v, dist, i, law.r_bar)
            tau_p, tau_v, dtau_v = taus[i]
            inp = FollowerInputs(
                p=p[i],
                v=v[i],
                p0hat=p0hat[i],
                v0hat=v0hat[i],
                tau_p=tau_p,
                tau_v=tau_v,
                dtau_v=dtau_v,
                nbr_ids=tuple(j + 1 for j in live),
                nbr_p=p[live] if live else empty,
                nbr_v=v[live] if live else empty,
                nbr_p0hat=p0hat[live] if live else empty,
                nbr_v0hat=v0hat[live] if live else empty,
                nbr_tau_p=np.array([taus[j][0] for j in live]) if live else empty,
                nbr_tau_v=np.array([taus[j][1] for j in live]) if live else empty,
                leader_p0=p0 if hears_leader[i] else None,
                leader_v0=v0 if hears_leader[i] else None,
                sensed_rel_p=rel_p,
                sensed_rel_v=rel_v,
            )
            out = follower_step(inp, law)
            u[i] = out.u
            p0hat_next[i] = out.p0hat_next
            v0hat_next[i] = out.v0hat_next
        traj.u[k] = u
        p, v = integrate(p, v, u, dt)
        p0hat, v0hat = p0hat_next, v0hat_next
        p0, v0, u0 = leader_step(scenario.leader.input, t, p0, v0, dt, integrate)
        traj.u0[k] = u0
        if progress is not None:
            progress(k + 1, ticks)
    return traj
