"""The metrics computed from a run's trajectory (``contract.trajectory``).

Row k of every array holds the values at tick k (t = k dt); states exist at ticks 0..K, controls
at ticks 0..K-1. Metrics look at ticks 0..K. Every field is defined in docs/results.md.

``compute_metrics`` is the one entry point. The closest pair and the collision ticks need every
pair at every tick; two searches give the same numbers (``tests/test_batch_engine.py``): ``blocks``,
(chunk, N, N) distance blocks, memory O(chunk N^2), and ``cells``, a grid search of the pairs
within max(best so far, 2r) (``contract.geometry.close_pairs``), memory O(N) per tick, which
``compute_metrics`` picks above ``CELLS_ABOVE_N`` followers. Everything else (link lengths,
final errors, the control jump, the fault metrics, the connectivity of the followers' graph) is
one helper each, shared by both.

Memory: nothing spans the whole run but the trend's two series over its last half
(``growth``: 16 B a tick there, kept whole because its least-squares sums are numpy's pairwise
mean and BLAS's dot, whose order a block-wise sum would change). Everything else is computed in
blocks of ``block_ticks`` ticks (``BLOCK_VALUES`` floats of a (ticks, N, m) array, at most
``BLOCK_TICKS`` ticks): per-tick values are computed element by element (the same operations on
a block as on the whole array, so the same bits), and blocks are combined only by max, min, OR,
integer counts and "the last tick that...", which do not depend on how the ticks are cut
(``tests/test_metrics_blocks.py`` holds every figure equal for several block sizes).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation.contract.geometry import close_pairs, closest_pair, distance_matrix, pair_lengths
from formation.contract.radio import FAULT, LOST, RANGE, UP
from formation.contract.scenario import Scenario
from formation.contract.trajectory import Trajectory

Array = NDArray[np.float64]

CELLS_ABOVE_N = 64  # compute_metrics searches pairs by cells above this many followers
BLOCK_TICKS = 4096  # at most this many ticks a block (the module's docstring: memory)
BLOCK_VALUES = 1 << 17  # ... and at most this many floats of a (ticks, N, m) array: 1 MiB
PAIR_SEARCHES = ("auto", "blocks", "cells")


def offsets_at(scenario: Scenario, t: float) -> tuple[Array, Array]:
    """tau_p and tau_v of every follower at t, shape (N, m) each."""
    taus = [f.tau.at(t) for f in scenario.followers]
    return np.array([x[0] for x in taus]), np.array([x[1] for x in taus])


@dataclass
class Metrics:
    """The figures every run reports (its result row, docs/results.md: one table of every field).
    Follower ids are 1-based; None where a figure is not defined (one follower has no pair, a
    graph without edges has no link length)."""

    ticks_done: int
    min_pair_distance: float | None
    min_pair: list[int] | None
    min_pair_tick: int | None
    collision_ticks: int
    max_link_length: float | None
    out_of_range_edge_ticks: int
    final_pos_error: float
    final_vel_error: float
    max_control_jump: float
    link_down_edge_ticks: dict[str, int] = field(default_factory=dict)
    leader_link_down_ticks: int = 0
    connectivity: dict[str, dict[str, Any]] = field(default_factory=dict)
    followers_lost: list[dict[str, Any]] = field(default_factory=list)
    followers_rejoined: list[dict[str, Any]] = field(default_factory=list)
    estimator_reconverge_s: list[dict[str, Any]] = field(default_factory=list)
    estimator_error_final: float = 0.0
    pos_error_trend: float = 0.0
    pos_error_growing: bool = False
    window: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


METRIC_KEYS = tuple(Metrics.__dataclass_fields__)
RECONVERGE_TOL = 0.1  # floor of the band an estimate must be back in to count as re-converged
GROWING_SHARE = 0.1  # still growing: the error's trend over the end adds more than this share
TREND_PART = 0.5  # ... over this last part of the run (docs/results.md: why not a tenth)


def block_ticks_for(n: int, dim: int) -> int:
    """The ticks of one block for N followers in ``dim`` dimensions (the module's docstring)."""
    return max(1, min(BLOCK_TICKS, BLOCK_VALUES // max(1, n * dim)))


def tick_blocks(first: int, last: int, block: int) -> range:
    """The first tick of each block of ``block`` ticks over [first, last]."""
    return range(first, last + 1, block)


def compute_metrics(
    traj: Trajectory,
    scenario: Scenario,
    events: Sequence[Mapping[str, Any]] = (),
    chunk: int = 256,
    pair_search: str = "auto",
    block: int | None = None,
) -> Metrics:
    """Metrics over ticks 0..K of a trajectory, in chunks of ticks.

    ``events`` are the run's loss / rejoin events (the world's, or the reference's).
    ``pair_search``: "blocks" ((chunk, N, N) distance blocks), "cells" (a grid search, O(N)
    memory per tick, so a 1,000-follower run fits in memory) or "auto" (cells above
    ``CELLS_ABOVE_N`` followers); the same numbers either way (tests/test_batch_engine.py).
    ``block``: the ticks of one block of the other figures (default ``block_ticks_for``); the
    same numbers for any block (the module's docstring).
    """
    if block is None:
        block = block_ticks_for(traj.p.shape[1], traj.p.shape[2])
    if block < 1:
        raise ValueError(f"block={block!r}: must be >= 1 tick")
    if pair_search not in PAIR_SEARCHES:
        raise ValueError(f"pair_search={pair_search!r}: expected one of {', '.join(PAIR_SEARCHES)}")
    n = traj.p.shape[1]
    law = scenario.law
    two_r = 2.0 * law.r
    if pair_search == "cells" or (pair_search == "auto" and n > CELLS_ABOVE_N):
        dmin, pair, pair_tick, collision_ticks = pair_metrics(traj.p, two_r)
    else:
        dmin, pair, pair_tick, collision_ticks = block_pair_metrics(traj.p, two_r, chunk)
    max_link, out_of_range = link_metrics(traj.p, scenario.topology.edges, law.R_out)
    final_pos, final_vel = final_errors(traj, scenario)
    single = n < 2  # no pair: the closest pair is not defined (null in the row, docs/results.md)
    return Metrics(
        ticks_done=traj.ticks,
        min_pair_distance=None if single else dmin,
        min_pair=None if single else pair,
        min_pair_tick=None if single else pair_tick,
        collision_ticks=collision_ticks,
        max_link_length=max_link if len(scenario.topology.edges) else None,
        out_of_range_edge_ticks=out_of_range,
        final_pos_error=final_pos,
        final_vel_error=final_vel,
        max_control_jump=max_control_jump(traj),
        link_down_edge_ticks=link_down_edge_ticks(traj, block),
        leader_link_down_ticks=leader_link_down_ticks(traj, scenario, block),
        connectivity=connectivity_metrics(
            traj.link_state, traj.edges, n, scenario.run.dt, block=block
        ),
        followers_lost=lost_followers(events),
        followers_rejoined=[
            {"follower": e["follower"], "tick": e["k"]}
            for e in events
            if e.get("event") == "rejoin"
        ],
        estimator_reconverge_s=reconvergence(traj, scenario, block),
        estimator_error_final=estimator_error_final(traj),
        **growth(traj, scenario),
        window=window_metrics(
            traj,
            scenario,
            pair_search,
            chunk,
            full=(dmin, pair, pair_tick, collision_ticks, max_link, out_of_range),
            block=block,
        ),
    )


def lost_followers(events: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """``followers_lost``: ``{follower, tick, cause}`` of every loss among a run's events."""
    return [
        {"follower": e["follower"], "tick": e["k"], "cause": e.get("cause", "")}
        for e in events
        if e.get("event") == "lost"
    ]


# --------------------------------------------------------------------------------------------
# The window (scenario [metrics]) and the end of the run
# --------------------------------------------------------------------------------------------


def offsets_over(scenario: Scenario, t: Array) -> tuple[Array, Array]:
    """tau_p and tau_v of every follower at each time of ``t``, (T, N, m) each: ``Offset.at``'s
    sum on arrays of times (numpy's sin and cos: equal to it to rounding, not to the bit)."""
    n, m = scenario.n, scenario.dim
    tau_p = np.zeros((t.shape[0], n, m))
    tau_v = np.zeros((t.shape[0], n, m))
    for i, f in enumerate(scenario.followers):
        tau_p[:, i, :] = np.asarray(f.tau.const, dtype=np.float64)
        for term in f.tau.terms:
            arg = term.omega * t + term.phase
            amp = np.asarray(term.amp, dtype=np.float64)
            tau_p[:, i, :] += np.sin(arg)[:, np.newaxis] * amp
            tau_v[:, i, :] += np.cos(arg)[:, np.newaxis] * (amp * term.omega)
    return tau_p, tau_v


def error_block(
    traj: Trajectory, scenario: Scenario, start: int, end: int
) -> tuple[Array, Array, Array]:
    """Per tick of [start, end): sum_i ||e_pi||, sum_i ||e_vi|| (eq. 3) and the estimator's
    sum_i ||p0hat_i - p0||, each (end - start,)."""
    tau_p, tau_v = offsets_over(scenario, traj.t[start:end])
    p0 = traj.p0[start:end, np.newaxis, :]
    v0 = traj.v0[start:end, np.newaxis, :]
    e_p = traj.p[start:end] - p0 - tau_p
    e_v = traj.v[start:end] - v0 - tau_v
    est = traj.p0hat[start:end] - p0
    return (
        np.sum(np.sqrt(np.sum(e_p * e_p, axis=-1)), axis=-1),
        np.sum(np.sqrt(np.sum(e_v * e_v, axis=-1)), axis=-1),
        np.sum(np.sqrt(np.sum(est * est, axis=-1)), axis=-1),
    )


def error_series(
    traj: Trajectory, scenario: Scenario, first: int = 0, last: int | None = None, chunk: int = 512
) -> tuple[Array, Array, Array]:
    """Per tick of [first, last]: sum_i ||e_pi||, sum_i ||e_vi|| (eq. 3) and the estimator's
    sum_i ||p0hat_i - p0||, each (ticks,), in chunks of ticks."""
    last = traj.ticks if last is None else last
    parts = [
        error_block(traj, scenario, start, min(start + chunk, last + 1))
        for start in range(first, last + 1, chunk)
    ]
    return (
        np.concatenate([x[0] for x in parts]),
        np.concatenate([x[1] for x in parts]),
        np.concatenate([x[2] for x in parts]),
    )


def error_maxima(
    traj: Trajectory, scenario: Scenario, first: int, last: int, block: int
) -> tuple[float, float, float]:
    """The maxima over [first, last] of ``error_block``'s three series, block by block."""
    top = [-math.inf, -math.inf, -math.inf]
    for start in tick_blocks(first, last, block):
        series = error_block(traj, scenario, start, min(start + block, last + 1))
        for i, values in enumerate(series):
            top[i] = float(np.maximum(top[i], values.max()))  # a NaN stays, as in a whole max
    return top[0], top[1], top[2]


def estimator_error_final(traj: Trajectory) -> float:
    """sum_i ||p0hat_i - p0|| at the last tick: how far the followers' leader estimates are."""
    est = traj.p0hat[-1] - traj.p0[-1]
    return float(np.sum(np.sqrt(np.sum(est * est, axis=-1))))


def growth(traj: Trajectory, scenario: Scenario) -> dict[str, Any]:
    """``pos_error_trend``: the least-squares slope (per second) of sum_i ||e_pi|| over the last
    half of the run (TREND_PART, at least 2 ticks); ``pos_error_growing``: that trend adds more
    than GROWING_SHARE of the error's mean over that part, across it: the error is still rising
    when the run ends. A half, not a tenth: Example 2's formation breathes with a period of
    4 pi s, and over a tenth of 60 s (half a period) the slope measures the breathing's phase
    (docs/results.md)."""
    ticks = traj.ticks
    if ticks < 1:
        return {"pos_error_trend": 0.0, "pos_error_growing": False}
    first = min(ticks - 1, ticks - max(1, round(ticks * TREND_PART)))
    pos = np.concatenate(  # the only series the trend needs (16 B a tick with tc, below)
        [
            error_block(traj, scenario, start, min(start + 512, ticks + 1))[0]
            for start in range(first, ticks + 1, 512)
        ]
    )
    t = traj.t[first : ticks + 1]
    tc = t - t.mean()
    spread = float(np.dot(tc, tc))
    slope = float(np.dot(tc, pos - pos.mean()) / spread) if spread > 0.0 else 0.0
    span = float(t[-1] - t[0])
    return {
        "pos_error_trend": slope,
        "pos_error_growing": bool(slope * span > GROWING_SHARE * float(pos.mean())),
    }


def window_metrics(
    traj: Trajectory,
    scenario: Scenario,
    pair_search: str = "auto",
    chunk: int = 256,
    full: tuple[float, list[int], int, int, float, int] | None = None,
    block: int = BLOCK_TICKS,
) -> dict[str, Any]:
    """The extremal figures over the scenario's window ``[metrics] after_s, until_s`` (default
    the whole run; docs/results.md): ``from_s``, ``to_s`` (on the tick grid), the closest pair
    (``min_pair_distance``, ``min_pair``, ``min_pair_tick``) and ``collision_ticks``, the longest
    link and ``out_of_range_edge_ticks``, and the maxima of sum_i ||e_pi||, sum_i ||e_vi|| and
    sum_i ||p0hat_i - p0|| (``max_pos_error``, ``max_vel_error``, ``max_estimator_error``). A run
    cut short (an abort) has its window cut at its last tick."""
    dt = scenario.run.dt
    first, last = scenario.metrics.ticks(dt, scenario.run.ticks)
    last = min(last, traj.ticks)
    first = min(first, last)
    n = traj.p.shape[1]
    law = scenario.law
    two_r = 2.0 * law.r
    positions = traj.p[first : last + 1]
    if first == 0 and last == traj.ticks and full is not None:  # the whole run: found already
        dmin, pair, pair_tick, collisions, max_link, out_of_range = full
    else:
        if pair_search == "cells" or (pair_search == "auto" and n > CELLS_ABOVE_N):
            dmin, pair, pair_tick, collisions = pair_metrics(positions, two_r)
        else:
            dmin, pair, pair_tick, collisions = block_pair_metrics(positions, two_r, chunk)
        max_link, out_of_range = link_metrics(positions, scenario.topology.edges, law.R_out)
    max_pos, max_vel, max_est = error_maxima(traj, scenario, first, last, block)
    single = n < 2
    return {
        "from_s": round(first * dt, 9),
        "to_s": round(last * dt, 9),
        "min_pair_distance": None if single else dmin,
        "min_pair": None if single else pair,
        "min_pair_tick": None if single else first + pair_tick,
        "collision_ticks": collisions,
        "max_link_length": max_link if len(scenario.topology.edges) else None,
        "out_of_range_edge_ticks": out_of_range,
        "max_pos_error": max_pos,
        "max_vel_error": max_vel,
        "max_estimator_error": max_est,
    }


def block_pair_metrics(
    positions: Array, two_r: float, chunk: int = 256
) -> tuple[float, list[int], int, int]:
    """(min pair distance, [i, j] 1-based, its tick, ticks with a pair closer than 2r) over
    positions (K+1, N, m), from (chunk, N, N) distance blocks: the smallest distance, at its
    earliest tick, first pair in (i, j) order (inf, [0, 0], 0, 0 for fewer than 2 followers;
    ``compute_metrics`` reports those as None)."""
    n = positions.shape[1]
    if n < 2:
        return math.inf, [0, 0], 0, 0
    iu, ju = np.triu_indices(n, k=1)
    best = (math.inf, (0, 0), 0)
    collision_ticks = 0
    for start in range(0, positions.shape[0], chunk):
        pairs = distance_matrix(positions[start : start + chunk])[:, iu, ju]
        flat = int(np.argmin(pairs))
        k, q = divmod(flat, pairs.shape[1])
        if pairs[k, q] < best[0]:
            best = (float(pairs[k, q]), (int(iu[q]) + 1, int(ju[q]) + 1), start + k)
        collision_ticks += int(np.count_nonzero((pairs < two_r).any(axis=1)))
    return best[0], list(best[1]), best[2], collision_ticks


def link_metrics(
    positions: Array, edges: Sequence[tuple[int, int]], R_out: float, chunk: int = 512
) -> tuple[float, int]:
    """(the longest graph edge over ticks 0..K, edge-ticks at or beyond R_out) of positions
    (K+1, N, m); the edges are 1-based pairs, their lengths ||p_b - p_a||."""
    e = np.array(edges, dtype=np.intp).reshape(-1, 2) - 1
    max_link = 0.0
    cut = 0
    if len(e):
        for start in range(0, positions.shape[0], chunk):
            links = pair_lengths(positions[start : start + chunk], e[:, 0], e[:, 1])
            max_link = max(max_link, float(links.max()))
            cut += int(np.count_nonzero(links >= R_out))
    return max_link, cut


def final_errors(traj: Trajectory, scenario: Scenario) -> tuple[float, float]:
    """sum_i ||e_pi|| and sum_i ||e_vi|| at the last tick (eq. 3)."""
    tau_p, tau_v = offsets_at(scenario, float(traj.t[-1]))
    e_p = traj.p[-1] - traj.p0[-1] - tau_p
    e_v = traj.v[-1] - traj.v0[-1] - tau_v
    return (
        float(np.sum(np.sqrt(np.sum(e_p * e_p, axis=-1)))),
        float(np.sum(np.sqrt(np.sum(e_v * e_v, axis=-1)))),
    )


def max_control_jump(traj: Trajectory, chunk: int = 512) -> float:
    """The largest |u_i[k+1] - u_i[k]| component over all ticks and followers (chunked)."""
    jump = 0.0
    for start in range(0, max(traj.u.shape[0] - 1, 0), chunk):
        block = traj.u[start : start + chunk + 1]
        jump = max(jump, float(np.max(np.abs(np.diff(block, axis=0)))))
    return jump


def link_down_edge_ticks(traj: Trajectory, block: int = BLOCK_TICKS) -> dict[str, int]:
    """(tick, edge) pairs down, by cause: ``range`` (d >= R_out), ``fault`` (a link fault: cut,
    loss, burst, partition, delay), ``endpoint_lost`` (an end is a lost follower). One cause per
    edge-tick, by the link model's precedence range > fault > endpoint_lost (world/links.py)."""
    counts = {"range": 0, "fault": 0, "endpoint_lost": 0}
    for start in range(0, traj.link_state.shape[0], block):
        state = traj.link_state[start : start + block]
        counts["range"] += int(np.count_nonzero(state == RANGE))
        counts["fault"] += int(np.count_nonzero(state == FAULT))
        counts["endpoint_lost"] += int(np.count_nonzero(state == LOST))
    return counts


def leader_link_down_ticks(traj: Trajectory, scenario: Scenario, block: int = BLOCK_TICKS) -> int:
    """(tick, follower) pairs with a follower that hears the leader (b_i = 1) not hearing it (a
    ``leader_cut``). ``leader_up`` of a follower without a leader link is True and means
    nothing: it is not counted."""
    hears = [i - 1 for i in scenario.topology.leader_links]
    if not hears:
        return 0
    return sum(
        int(np.count_nonzero(~traj.leader_up[start : start + block, hears]))
        for start in range(0, traj.leader_up.shape[0], block)
    )


def estimator_errors(traj: Trajectory, start: int = 0, end: int | None = None) -> Array:
    """Per tick of [start, end) (default every tick) and follower, ||p0hat_i - p0|| +
    ||v0hat_i - v0|| (ticks, N)."""
    ep = traj.p0hat[start:end] - traj.p0[start:end, np.newaxis, :]
    ev = traj.v0hat[start:end] - traj.v0[start:end, np.newaxis, :]
    return np.sqrt(np.sum(ep * ep, axis=-1)) + np.sqrt(np.sum(ev * ev, axis=-1))


def estimator_error_max(traj: Trajectory, first: int, last: int, block: int) -> Array:
    """Per follower, the largest estimator error over ticks [first, last] (N,), block by block
    (-inf for an empty range)."""
    top = np.full(traj.p0hat.shape[1], -np.inf)
    for start in tick_blocks(first, last, block):
        errors = estimator_errors(traj, start, min(start + block, last + 1))
        np.maximum(top, errors.max(axis=0), out=top)
    return top


def last_above(traj: Trajectory, first: int, bands: Array, block: int) -> NDArray[np.int64]:
    """Per follower, the last tick from ``first`` on whose estimator error is >= its band, or -1
    if none is (block by block)."""
    last = traj.p0hat.shape[0] - 1
    found = np.full(traj.p0hat.shape[1], -1, dtype=np.int64)
    for start in tick_blocks(first, last, block):
        above = estimator_errors(traj, start, min(start + block, last + 1)) >= bands
        rows = above.shape[0] - 1 - np.argmax(above[::-1], axis=0)  # the last True per column
        hit = above.any(axis=0)
        found[hit] = start + rows[hit]
    return found


def reconvergence(
    traj: Trajectory, scenario: Scenario, block: int = BLOCK_TICKS
) -> list[dict[str, Any]]:
    """For each partition that heals: per follower, the time from the heal until its estimate
    error ||p0hat_i - p0|| + ||v0hat_i - v0|| is back, for good, inside its band before the
    partition (twice its largest error over the second before t0, at least RECONVERGE_TOL);
    None if it never is before the run ends. The sign() estimator chatters in an O(dt) band,
    so "converged" means "back in that band", not zero. Block by block (``block`` ticks): the
    maxima and the last tick above the band do not depend on the blocks."""
    from formation.contract.faults import first_tick

    out = []
    dt = scenario.run.dt
    last = traj.p0hat.shape[0] - 1
    n = traj.p0hat.shape[1]
    for f in scenario.faults:
        if f.kind != "partition" or not math.isfinite(f.t1):
            continue
        heal = first_tick(f.t1, dt)
        if heal > last:
            continue
        per: dict[str, float | None] = {}
        start = first_tick(f.t0, dt)
        during = estimator_error_max(traj, start, heal, block)
        from_tick = max(0, start - round(1.0 / dt))
        before = (
            estimator_error_max(traj, from_tick, start - 1, block) if start > from_tick else None
        )
        bands = (
            np.fmax(RECONVERGE_TOL, 2.0 * before)  # Python's max(TOL, x): TOL for a NaN
            if before is not None
            else np.full(n, RECONVERGE_TOL)
        )
        above = last_above(traj, heal, bands, block)
        for i in range(n):
            if above[i] < 0:
                per[str(i + 1)] = 0.0
            elif above[i] == last:
                per[str(i + 1)] = None
            else:
                per[str(i + 1)] = round(float((int(above[i]) - heal + 1) * dt), 9)
        out.append(
            {
                "fault": f.index,
                "healed_at_s": heal * dt,
                "max_error_during": {str(i + 1): round(float(during[i]), 6) for i in range(n)},
                "band_before": {
                    str(i + 1): round(max(RECONVERGE_TOL, 2.0 * float(before[i])), 6)
                    if before is not None
                    else RECONVERGE_TOL
                    for i in range(n)
                },
                "reconverge_s": per,
            }
        )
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


def pair_metrics(
    positions: Array, two_r: float, chunk_points: int = 1 << 16
) -> tuple[float, list[int], int, int]:
    """``block_pair_metrics`` by cells: the same four figures, by the same rule (the smallest
    distance, at its earliest tick, first pair in (i, j) order). Tick 0 is searched over all
    pairs (``contract.geometry.closest_pair``) to start the bound; after that only the pairs
    within max(best so far, 2r) are looked at, by a grid over a chunk of ticks at a time."""
    ticks1, n, m = positions.shape
    if n < 2:
        return math.inf, [0, 0], 0, 0
    d0, i0, j0 = closest_pair(positions[0])
    best = (d0, 0, i0, j0)
    colliding = 1 if d0 < two_r else 0  # ticks with a pair closer than 2r (blocks are disjoint)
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
        colliding += int(np.unique(tick[d < two_r]).shape[0])
        o = np.lexsort((j, i, tick, d))[0]
        if d[o] < best[0]:
            best = (float(d[o]), start + int(tick[o]), int(i[o]), int(j[o]))
    return best[0], [best[2] + 1, best[3] + 1], best[1], colliding


# --------------------------------------------------------------------------------------------
# Connectivity of the followers' graph (the topology's edges, the leader left out)
# --------------------------------------------------------------------------------------------

CONNECTIVITY_VIEWS = ("range", "any")


def connected_ticks(up: NDArray[np.bool_], edges: NDArray[np.int64], n: int) -> NDArray[np.bool_]:
    """Per tick, is the graph of the ``n`` followers whose edge e (1-based ids ``edges[e]``) is up
    at that tick (``up`` (T, E)) connected? One follower is connected; n > 1 followers and no
    edge are not.

    Each distinct up-pattern (a few usually; at most T) is labelled once: every follower starts
    with its own index as label, and each round every up edge gives both ends the smaller of
    their labels, then every label jumps to its label's label, until nothing changes. The
    labels then are each component's smallest index, so the graph is connected when all are 0.
    """
    ticks = up.shape[0]
    if n <= 1:
        return np.ones(ticks, dtype=bool)
    if up.shape[1] == 0 or ticks == 0:
        return np.zeros(ticks, dtype=bool)
    patterns, which = np.unique(up, axis=0, return_inverse=True)
    a = edges[:, 0].astype(np.intp) - 1
    b = edges[:, 1].astype(np.intp) - 1
    labels = np.tile(np.arange(n, dtype=np.intp), (patterns.shape[0], 1))
    rows, cols = np.nonzero(patterns)
    ea, eb = a[cols], b[cols]
    while True:
        before = labels.copy()
        low = np.minimum(labels[rows, ea], labels[rows, eb])
        np.minimum.at(labels, (rows, ea), low)
        np.minimum.at(labels, (rows, eb), low)
        labels = np.take_along_axis(labels, labels, axis=1)
        if np.array_equal(labels, before):
            break
    return (labels.max(axis=1) == 0)[np.asarray(which).reshape(-1)]


class LongestRuns:
    """Per column of ``down`` (T, E), fed in blocks of ticks in order (``add``): the length of
    its longest run of consecutive True (``best``), and the tick that run starts at (``start``:
    the earliest of equal runs; 0 for a column never True). A run goes on across blocks."""

    def __init__(self, count: int) -> None:
        self.best = np.zeros(count, dtype=np.int64)
        self.start = np.zeros(count, dtype=np.int64)
        self.run = np.zeros(count, dtype=np.int64)
        self.k = 0  # the next tick

    def add(self, down: NDArray[np.bool_]) -> None:
        best, start, run = self.best, self.start, self.run
        for row in down:
            run = np.where(row, run + 1, 0)
            longer = run > best
            best[longer] = run[longer]
            start[longer] = self.k - run[longer] + 1
            self.k += 1
        self.run = run


def longest_runs(down: NDArray[np.bool_]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Per column of ``down`` (T, E): the length of its longest run of consecutive True, and the
    tick that run starts at (the earliest of equal runs; 0 for a column never True)."""
    runs = LongestRuns(down.shape[1])
    runs.add(down)
    return runs.best, runs.start


def connectivity_metrics(
    link_state: NDArray[np.int8],
    edges: NDArray[np.int64],
    n: int,
    dt: float,
    block: int = BLOCK_TICKS,
) -> dict[str, dict[str, Any]]:
    """The followers' graph over ticks 0..K, counted twice (docs/results.md):

    * ``range``: an edge is down while d >= R_out (``link_state == RANGE``: range takes
      precedence over every other cause in the link model, so this is exactly the range's
      doing): the question connectivity preservation answers;
    * ``any``: an edge is down while it is down for any cause (range, a link fault, a lost
      endpoint): the links the law could actually use.

    Per view: the ticks (and seconds, ticks x dt) the graph is disconnected, the edges ever
    down, and the longest run of consecutive down ticks of any one edge: its length, seconds,
    edge (the first in the topology's order among edges with equally long runs) and first tick
    (of that edge's earliest such run). In blocks of ``block`` ticks: counts, an OR and runs
    that go on across blocks.
    """
    out: dict[str, dict[str, Any]] = {}
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    for view in CONNECTIVITY_VIEWS:
        ticks_apart = 0
        ever = np.zeros(link_state.shape[1], dtype=bool)
        tracker = LongestRuns(link_state.shape[1])
        for first in range(0, link_state.shape[0], block):
            states = link_state[first : first + block]
            down = states == RANGE if view == "range" else states != UP
            ticks_apart += int(np.count_nonzero(~connected_ticks(~down, edges, n)))
            ever |= down.any(axis=0)
            tracker.add(down)
        runs, starts = tracker.best, tracker.start
        worst = int(np.argmax(runs)) if runs.size and runs.max() > 0 else None
        longest = int(runs[worst]) if worst is not None else 0
        out[view] = {
            "disconnected_ticks": ticks_apart,
            "disconnected_s": round(ticks_apart * dt, 9),
            "edges_ever_down": int(np.count_nonzero(ever)),
            "longest_down_ticks": longest,
            "longest_down_s": round(longest * dt, 9),
            "longest_down_edge": None
            if worst is None
            else [int(edges[worst, 0]), int(edges[worst, 1])],
            "longest_down_from_tick": None if worst is None else int(starts[worst]),
        }
    return out
