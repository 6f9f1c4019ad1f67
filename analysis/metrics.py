"""The metrics computed from a run's trajectory (``contract.trajectory``).

Row k of every array holds the values at tick k (t = k dt); states exist at ticks 0..K, controls
at ticks 0..K-1. Metrics look at ticks 0..K (PAPER-NOTES).

``compute_metrics`` is the one entry point. The closest pair and the collision ticks need every
pair at every tick; two searches give the same numbers (``tests/test_fastref.py``): ``blocks``,
(chunk, N, N) distance blocks, memory O(chunk N^2), and ``cells``, a grid search of the pairs
within max(best so far, 2r) (``contract.geometry.close_pairs``), memory O(N) per tick, which
``compute_metrics`` picks above ``CELLS_ABOVE_N`` followers. Everything else (link lengths,
final errors, the control jump, the fault metrics) is one helper each, shared by both.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from contract.geometry import close_pairs, closest_pair
from contract.scenario import Scenario
from contract.trajectory import Trajectory
from world.sensing import squared_norms

Array = NDArray[np.float64]

CELLS_ABOVE_N = 64  # compute_metrics searches pairs by cells above this many followers
PAIR_SEARCHES = ("auto", "blocks", "cells")


def pair_distances(p: Array) -> Array:
    """(..., N, N) distances for positions (..., N, m), computed as ||p_j - p_i||."""
    rel = p[..., np.newaxis, :, :] - p[..., :, np.newaxis, :]
    return np.sqrt(squared_norms(rel))


def offsets_at(scenario: Scenario, t: float) -> tuple[Array, Array]:
    """tau_p and tau_v of every follower at t, shape (N, m) each."""
    taus = [f.tau.at(t) for f in scenario.followers]
    return np.array([x[0] for x in taus]), np.array([x[1] for x in taus])


@dataclass
class Metrics:
    """The figures every run reports (``--json``). Follower ids are 1-based."""

    ticks: int
    min_pair_distance: float
    min_pair: list[int]
    min_pair_tick: int
    collision_ticks: int
    max_link_length: float
    link_cut_ticks: int
    final_pos_error: float
    final_vel_error: float
    max_control_jump: float
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        out = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "extra"}
        out.update(self.extra)
        return out


RECONVERGE_TOL = 0.1  # floor of the band an estimate must be back in to count as re-converged


def compute_metrics(
    traj: Trajectory, scenario: Scenario, events: Sequence[Mapping[str, Any]] = (),
    chunk: int = 256, pair_search: str = "auto",
) -> Metrics:
    """Metrics over ticks 0..K of a trajectory, in chunks of ticks.

    ``events`` are the run's loss / rejoin events (the world's, or the reference's).
    ``pair_search``: "blocks" ((chunk, N, N) distance blocks), "cells" (a grid search, O(N)
    memory per tick, so a 1,000-follower run fits in memory) or "auto" (cells above
    ``CELLS_ABOVE_N`` followers); the same numbers either way (tests/test_fastref.py).
    """
    if pair_search not in PAIR_SEARCHES:
        raise ValueError(f"pair_search={pair_search!r}: expected one of {', '.join(PAIR_SEARCHES)}")
    n = traj.p.shape[1]
    law = scenario.law
    two_r = 2.0 * law.r
    if pair_search == "cells" or (pair_search == "auto" and n > CELLS_ABOVE_N):
        dmin, pair, pair_tick, collision_ticks = pair_metrics(traj.p, two_r)
    else:
        dmin, pair, pair_tick, collision_ticks = block_pair_metrics(traj.p, two_r, chunk)
    max_link, cut = link_metrics(traj.p, scenario.topology.edges, law.R_out)
    final_pos, final_vel = final_errors(traj, scenario)
    return Metrics(
        extra=extra_metrics(traj, scenario, events),
        ticks=traj.ticks,
        min_pair_distance=dmin,
        min_pair=pair,
        min_pair_tick=pair_tick,
        collision_ticks=collision_ticks,
        max_link_length=max_link,
        link_cut_ticks=cut,
        final_pos_error=final_pos,
        final_vel_error=final_vel,
        max_control_jump=max_control_jump(traj),
    )


def block_pair_metrics(positions: Array, two_r: float,
                       chunk: int = 256) -> tuple[float, list[int], int, int]:
    """(min pair distance, [i, j] 1-based, its tick, ticks with a pair closer than 2r) over
    positions (K+1, N, m), from (chunk, N, N) distance blocks: the smallest distance, at its
    earliest tick, first pair in (i, j) order (inf, [0, 0], 0, 0 for fewer than 2 followers)."""
    n = positions.shape[1]
    if n < 2:
        return math.inf, [0, 0], 0, 0
    iu, ju = np.triu_indices(n, k=1)
    best = (math.inf, (0, 0), 0)
    collision_ticks = 0
    for start in range(0, positions.shape[0], chunk):
        pairs = pair_distances(positions[start : start + chunk])[:, iu, ju]
        flat = int(np.argmin(pairs))
        k, q = divmod(flat, pairs.shape[1])
        if pairs[k, q] < best[0]:
            best = (float(pairs[k, q]), (int(iu[q]) + 1, int(ju[q]) + 1), start + k)
        collision_ticks += int(np.count_nonzero((pairs < two_r).any(axis=1)))
    return best[0], list(best[1]), best[2], collision_ticks


def link_metrics(positions: Array, edges: Sequence[tuple[int, int]], R_out: float,
                 chunk: int = 512) -> tuple[float, int]:
    """(the longest graph edge over ticks 0..K, edge-ticks at or beyond R_out) of positions
    (K+1, N, m); the edges are 1-based pairs, their lengths ||p_b - p_a||."""
    e = np.array(edges, dtype=np.intp).reshape(-1, 2) - 1
    max_link = 0.0
    cut = 0
    if len(e):
        for start in range(0, positions.shape[0], chunk):
            block = positions[start : start + chunk]
            rel = block[:, e[:, 1]] - block[:, e[:, 0]]
            links = np.sqrt(np.sum(rel * rel, axis=-1))
            max_link = max(max_link, float(links.max()))
            cut += int(np.count_nonzero(links >= R_out))
    return max_link, cut


def final_errors(traj: Trajectory, scenario: Scenario) -> tuple[float, float]:
    """sum_i ||e_pi|| and sum_i ||e_vi|| at the last tick (eq. 3)."""
    tau_p, tau_v = offsets_at(scenario, float(traj.t[-1]))
    e_p = traj.p[-1] - traj.p0[-1] - tau_p
    e_v = traj.v[-1] - traj.v0[-1] - tau_v
    return (float(np.sum(np.sqrt(np.sum(e_p * e_p, axis=-1)))),
            float(np.sum(np.sqrt(np.sum(e_v * e_v, axis=-1)))))


def max_control_jump(traj: Trajectory, chunk: int = 512) -> float:
    """The largest |u_i[k+1] - u_i[k]| component over all ticks and followers (chunked)."""
    jump = 0.0
    for start in range(0, max(traj.u.shape[0] - 1, 0), chunk):
        block = traj.u[start : start + chunk + 1]
        jump = max(jump, float(np.max(np.abs(np.diff(block, axis=0)))))
    return jump


def extra_metrics(traj: Trajectory, scenario: Scenario, events: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The fault metrics: link down ticks by cause, losses and rejoins, re-convergence."""
    extra: dict[str, Any] = {
        "link_down_ticks": link_down_ticks(traj),
        "followers_lost": [
            {"follower": e["follower"], "tick": e["k"], "cause": e.get("cause", "")}
            for e in events if e.get("event") == "lost"
        ],
        "followers_rejoined": [
            {"follower": e["follower"], "tick": e["k"]} for e in events if e.get("event") == "rejoin"
        ],
    }
    reconverge = reconvergence(traj, scenario)
    if reconverge:
        extra["estimator_reconverge_s"] = reconverge
    return extra


def link_down_ticks(traj: Trajectory) -> dict[str, int]:
    """Edge-ticks down, by cause: range (d >= R_out), injected (a fault), lost (an endpoint)."""
    state = traj.link_state
    return {"range": int(np.count_nonzero(state == 1)), "injected": int(np.count_nonzero(state == 2)),
            "lost": int(np.count_nonzero(state == 3))}


def estimator_errors(traj: Trajectory) -> Array:
    """Per tick and follower, ||p0hat_i - p0|| + ||v0hat_i - v0|| (K+1, N)."""
    ep = traj.p0hat - traj.p0[:, np.newaxis, :]
    ev = traj.v0hat - traj.v0[:, np.newaxis, :]
    return np.sqrt(np.sum(ep * ep, axis=-1)) + np.sqrt(np.sum(ev * ev, axis=-1))


def reconvergence(traj: Trajectory, scenario: Scenario) -> list[dict[str, Any]]:
    """For each partition that heals: per follower, the time from the heal until its estimate
    error ||p0hat_i - p0|| + ||v0hat_i - v0|| is back, for good, inside its band before the
    partition (twice its largest error over the second before t0, at least RECONVERGE_TOL);
    None if it never is before the run ends. The sign() estimator chatters in an O(dt) band,
    so "converged" means "back in that band", not zero."""
    from contract.faults import first_tick

    out = []
    dt = scenario.run.dt
    err = estimator_errors(traj)
    last = err.shape[0] - 1
    for f in scenario.faults:
        if f.kind != "partition" or not math.isfinite(f.t1):
            continue
        heal = first_tick(f.t1, dt)
        if heal > last:
            continue
        per: dict[str, float | None] = {}
        start = first_tick(f.t0, dt)
        during = err[start : heal + 1]
        before = err[max(0, start - round(1.0 / dt)) : start]
        for i in range(err.shape[1]):
            band = max(RECONVERGE_TOL, 2.0 * float(before[:, i].max())) if before.size else RECONVERGE_TOL
            above = np.flatnonzero(err[heal:, i] >= band)
            if above.size == 0:
                per[str(i + 1)] = 0.0
            elif above[-1] == last - heal:
                per[str(i + 1)] = None
            else:
                per[str(i + 1)] = round(float((above[-1] + 1) * dt), 9)
        out.append({"fault": f.index, "healed_at_s": heal * dt,
                    "max_error_during": {str(i + 1): round(float(during[:, i].max()), 6)
                                         for i in range(err.shape[1])},
                    "band_before": {str(i + 1): round(max(RECONVERGE_TOL, 2.0 * float(before[:, i].max())), 6)
                                    if before.size else RECONVERGE_TOL for i in range(err.shape[1])},
                    "reconverge_s": per})
    return out


def tracking_errors(traj: Trajectory, scenario: Scenario) -> tuple[Array, Array]:
    """Per tick and follower ||e_p|| and ||e_v|| (K+1, N), the true errors of eq. (3)."""
    taus = [offsets_at(scenario, float(t)) for t in traj.t]
    tau_p = np.array([x[0] for x in taus])
    tau_v = np.array([x[1] for x in taus])
    e_p = traj.p - traj.p0[:, np.newaxis, :] - tau_p
    e_v = traj.v - traj.v0[:, np.newaxis, :] - tau_v
    return np.sqrt(np.sum(e_p * e_p, axis=-1)), np.sqrt(np.sum(e_v * e_v, axis=-1))


# --------------------------------------------------------------------------------------------
# The closest pair without N x N matrices
# --------------------------------------------------------------------------------------------


def pair_metrics(positions: Array, two_r: float,
                 chunk_points: int = 1 << 16) -> tuple[float, list[int], int, int]:
    """``block_pair_metrics`` by cells: the same four figures, by the same rule (the smallest
    distance, at its earliest tick, first pair in (i, j) order). Tick 0 is searched over all
    pairs (``contract.geometry.closest_pair``) to start the bound; after that only the pairs
    within max(best so far, 2r) are looked at, by a grid over a chunk of ticks at a time."""
    ticks1, n, m = positions.shape
    if n < 2:
        return math.inf, [0, 0], 0, 0
    d0, i0, j0 = closest_pair(positions[0])
    best = (d0, 0, i0, j0)
    colliding = {0} if d0 < two_r else set()
    step = max(1, chunk_points // n)
    for start in range(1, ticks1, step):
        block = positions[start : start + step]
        kk = block.shape[0]
        radius = max(best[0], two_r)
        group = np.repeat(np.arange(kk, dtype=np.int64), n)
        a, b, d = close_pairs(block.reshape(kk * n, m), radius, group)
        if d.shape[0] == 0:
            continue
        tick = a // n
        i, j = a % n, b % n
        colliding.update((start + tick[d < two_r]).tolist())
        o = np.lexsort((j, i, tick, d))[0]
        if d[o] < best[0]:
            best = (float(d[o]), start + int(tick[o]), int(i[o]), int(j[o]))
    return best[0], [best[2] + 1, best[3] + 1], best[1], len(colliding)
