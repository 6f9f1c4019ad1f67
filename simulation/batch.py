"""A vectorised twin of the in-process reference: one tick of every follower at once.

``run_fast(scenario)`` returns what ``simulation.reference.run_reference(scenario)`` returns
(the trajectory, the loss / rejoin events, the abort message) and **the same bits**: it does, for
every follower, the float64 operations ``agent.law.follower_step`` does, in the same order, only
on arrays of all followers instead of one follower at a time. ``tests/test_fastref.py`` compares
the two tick by tick on the shipped scenarios, on generated ones and under every fault kind.

How it keeps the order of every sum (PAPER-NOTES, "Rounding matters"):

* graph sums (estimator, formation term, CP) run over **neighbour slots**: follower i's
  neighbours sorted by id are its slots 0..deg_i-1; slot s of every follower is added in one
  array operation, s = 0, 1, ... in turn, so each follower's sum is the left-to-right sum over its
  live neighbours in id order, as ``np.add.reduce`` over the rows does in ``consensus_error``.
  A neighbour that is not live this tick adds ``-0.0``, which is exact: ``x + (-0.0) == x`` for
  every x (signed zeros included), and an accumulator started at ``-0.0`` takes the first real
  term exactly (``-0.0 + x == x``), as the reduction starting from its first row does;
* the CA sum runs over the sensed pairs sorted by (i, j), again slot by slot;
* the magnitudes and the approach speed (``_ca_magnitudes``, ``_cp_magnitudes``,
  ``_approach_speeds``) are ``agent.law.ca_magnitude``, ``cp_magnitude``, ``approach_speed``
  written for arrays, the same float operations in the same order: +, -, *, /, sqrt are IEEE
  operations whatever array they run in, and ``exp`` / ``cos`` are libm's ``math.exp`` /
  ``math.cos`` applied element by element to the active pairs, as the law calls them (numpy's
  own vectorised exp differs from libm's in the last bit for about 5 % of arguments here);
* the CA sensing set (every body within r_bar) comes from a uniform grid of cells of side r_bar
  and a Verlet list on top (``Sensing``) instead of the reference's N x N distance matrix, with
  the distances computed by the same formula (``sqrt(sum((p_j - p_i)^2))``), so the same pairs
  are found;
* time-varying offsets are evaluated with ``math.sin`` / ``math.cos`` of the same arguments as
  ``Offset.at``.

The link model is the world's: range, and every fault of ``world/faults.py`` (cut, leader_cut,
loss, burst, partition, delay, noise, and the kill / freeze / restart process faults with the
meaning ``simulation/reference.py`` gives them), drawn from the same seeded streams in the same
order (the ``FaultModel`` itself is reused).

``fast_metrics`` computes ``analysis.metrics.compute_metrics``'s numbers without its N x N
distance matrices (a grid of the closest-pair candidates, chunked over ticks): same values.
"""

from __future__ import annotations

import argparse
import math
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from contract.errors import UserError
from contract.geometry import close_pairs
from contract.integrator import integrator
from contract.scenario import Scenario
from contract.trajectory import Trajectory
from leader.core import LeaderCore
from simulation.reference import ReferenceOutcome
from world.faults import FaultModel
from world.links import INJECTED, LOST, RANGE, UP

Array = NDArray[np.float64]
Ints = NDArray[np.intp]
Progress = Callable[[int, int], None]

# `formation simulate` uses the fast path by itself from this many followers on (it is bit-equal
# to the per-follower path, tests/test_fastref.py; below this the per-follower path is as quick).
AUTO_FAST_MIN_N = 20

SKIN = 0.25  # the Verlet list holds the pairs within (1 + SKIN) r_bar


# --------------------------------------------------------------------------------------------
# Formation offsets of every follower at t, as Offset.at computes them
# --------------------------------------------------------------------------------------------


class Offsets:
    """tau_p, tau_v, d(tau_v)/dt of every follower at t, (N, m) each, bit-equal to Offset.at."""

    def __init__(self, scenario: Scenario) -> None:
        taus = [f.tau for f in scenario.followers]
        n, m = scenario.n, scenario.dim
        self.const = np.array([o.const for o in taus], dtype=np.float64).reshape(n, m)
        self.constant = all(o.is_constant for o in taus)
        depth = max((len(o.terms) for o in taus), default=0)
        # Per term slot q: which followers have a term q, and its amplitude, omega, phase.
        self.slots = []
        for q in range(depth):
            has = np.array([len(o.terms) > q for o in taus])
            amp = np.zeros((n, m))
            omega = np.zeros(n)
            phase = np.zeros(n)
            for i, o in enumerate(taus):
                if len(o.terms) > q:
                    amp[i] = o.terms[q].amp
                    omega[i] = o.terms[q].omega
                    phase[i] = o.terms[q].phase
            # The same products Offset.at forms: amp * omega and amp * (omega * omega).
            amp_w = amp * omega[:, np.newaxis]
            amp_w2 = amp * (omega * omega)[:, np.newaxis]
            pairs = sorted({(float(omega[i]), float(phase[i])) for i in np.flatnonzero(has)})
            slot_of = {pair: s for s, pair in enumerate(pairs)}
            which = np.array([slot_of[(float(omega[i]), float(phase[i]))] if has[i] else 0 for i in range(n)],
                             dtype=np.intp)
            self.slots.append((has[:, np.newaxis], amp, amp_w, amp_w2, pairs, which))
        self._cache = self._compute(0.0) if self.constant else None

    def at(self, t: float) -> tuple[Array, Array, Array]:
        if self._cache is not None:
            return self._cache
        return self._compute(t)

    def _compute(self, t: float) -> tuple[Array, Array, Array]:
        tau_p = self.const.copy()
        tau_v = np.zeros_like(tau_p)
        dtau_v = np.zeros_like(tau_p)
        for has, amp, amp_w, amp_w2, pairs, which in self.slots:
            args = [omega * t + phase for omega, phase in pairs]
            s = np.array([math.sin(a) for a in args])[which][:, np.newaxis]
            c = np.array([math.cos(a) for a in args])[which][:, np.newaxis]
            tau_p = np.where(has, tau_p + amp * s, tau_p)
            tau_v = np.where(has, tau_v + amp_w * c, tau_v)
            dtau_v = np.where(has, dtau_v - amp_w2 * s, dtau_v)
        return tau_p, tau_v, dtau_v


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------


def why_not_fast(scenario: Scenario) -> str | None:
    """None when the fast path runs this scenario exactly; else why not (a short sentence)."""
    for f in scenario.faults:
        if f.kind in ("kill", "freeze", "restart") and f.role != "agent":
            continue  # world / leader process faults exist only in distributed runs (as in the reference)
        if f.kind not in ("cut", "leader_cut", "loss", "burst", "partition", "delay", "noise",
                          "kill", "freeze", "restart"):
            return f"fault kind {f.kind!r} (faults.{f.index + 1}) is not supported by the fast reference"
    return None


class FastUnsupported(UserError):
    """The scenario uses something the fast reference does not model (exit code 2)."""


def _slots(scenario: Scenario) -> tuple[Ints, Ints, NDArray[np.bool_]]:
    """Per follower, its graph neighbours sorted by id as slots: (index (N, D), edge (N, D), valid)."""
    n = scenario.n
    edges = scenario.topology.edges
    nbrs: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    for e, (a, b) in enumerate(edges):
        nbrs[a - 1].append((b - 1, e))
        nbrs[b - 1].append((a - 1, e))
    deg = max((len(x) for x in nbrs), default=0)
    idx = np.zeros((n, deg), dtype=np.intp)
    edge = np.zeros((n, deg), dtype=np.intp)
    valid = np.zeros((n, deg), dtype=bool)
    for i, row in enumerate(nbrs):
        row.sort()
        for s, (j, e) in enumerate(row):
            idx[i, s], edge[i, s], valid[i, s] = j, e, True
        idx[i, len(row):] = i
    return idx, edge, valid


def _norms(x: Array) -> Array:
    return np.sqrt(np.add.reduce(x * x, axis=-1))


def _libm(fn: Callable[[float], float], x: Array) -> Array:
    """fn (math.exp, math.cos) of every element: the law's libm calls, not numpy's SIMD ones."""
    return np.fromiter(map(fn, x.tolist()), dtype=np.float64, count=x.shape[0])


def _approach_speeds(rel_p: Array, rel_v: Array, d: Array) -> Array:
    """agent.law.approach_speed of every row: sum((-rel_v) * rel_p) / d, summed left to right."""
    return np.add.reduce((-rel_v) * rel_p, axis=-1) / d


def _ca_magnitudes(d: Array, rho: Array, law: Any) -> Array:
    """agent.law.ca_magnitude of every pair (1-D arrays d, rho)."""
    out = np.zeros_like(d)
    active = (rho > 0.0) & (d <= law.r_bar)
    if active.any():
        da = d[active]
        gap = np.maximum(da - 2.0 * law.r, 0.0) + law.mu
        base = law.delta_ca * (1.0 - _libm(math.exp, -rho[active])) / (gap * gap)
        # agent.law.w_ca over the band r_out < d <= r_bar
        out[active] = _band_weight(da, da > law.r_out, 2.0 * law.r_out, law.r_bar, law.r_bar - law.r_out,
                                   law.chattering_free) * base
    return out


def _cp_magnitudes(d: Array, rho: Array, law: Any) -> Array:
    """agent.law.cp_magnitude of every pair (1-D arrays d, rho)."""
    out = np.zeros_like(d)
    active = (rho < 0.0) & (d >= law.R_t) & (d < law.R_out)
    if active.any():
        da = d[active]
        gap = law.R_out - da + law.mu
        base = law.delta_conn * (1.0 - _libm(math.exp, rho[active])) / (gap * gap)
        # agent.law.w_cp over the band R_t <= d < R_in
        out[active] = _band_weight(da, da < law.R_in, 2.0 * law.R_in, law.R_t, law.R_t - law.R_in,
                                   law.chattering_free) * base
    return out


def _band_weight(d: Array, band: NDArray[np.bool_], two_edge: float, other: float, width: float,
                 chattering_free: bool) -> Array:
    """1 outside the band; inside it 1 + cos(pi (d - two_edge + other) / (2 width)) (eqs. 9, 13),
    or 0 with the hard cut-off."""
    weight = np.ones_like(d)
    if not chattering_free:
        weight[band] = 0.0
    elif band.any():
        weight[band] = 1.0 + _libm(math.cos, math.pi * (d[band] - two_edge + other) / (2.0 * width))
    return weight


def run_fast(scenario: Scenario, progress: Progress | None = None) -> ReferenceOutcome:
    """The reference run, vectorised: same trajectory, events and abort as ``run_reference``."""
    reason = why_not_fast(scenario)
    if reason is not None:
        raise FastUnsupported(f"{scenario.source}: {reason}; run without --fast")
    law = scenario.law
    run = scenario.run
    n, m = scenario.n, scenario.dim
    ticks, dt = run.ticks, run.dt
    abort = run.on_agent_loss == "abort"
    deadline = run.loss_deadline_s
    integrate = integrator(run.integrator)
    edges = list(scenario.topology.edges)
    ea = np.array([e[0] - 1 for e in edges], dtype=np.intp)
    eb = np.array([e[1] - 1 for e in edges], dtype=np.intp)
    faults = FaultModel(scenario.faults, edges, n, dt, run.seed)
    max_delay = faults.max_delay
    history: deque[tuple[Array, NDArray[np.int8]]] = deque(maxlen=max_delay)
    hears = np.array([i in scenario.topology.leader_links for i in scenario.ids])
    nb_idx, nb_edge, nb_valid = _slots(scenario)
    deg = nb_idx.shape[1]
    offsets = Offsets(scenario)
    leader = LeaderCore(scenario)
    sensing = Sensing(law.r_bar, skin=SKIN * law.r_bar)

    p = np.array([f.p for f in scenario.followers], dtype=np.float64).reshape(n, m)
    v = np.array([f.v for f in scenario.followers], dtype=np.float64).reshape(n, m)
    p0hat = np.zeros_like(p)
    v0hat = np.zeros_like(v)
    active = np.ones(n, dtype=bool)
    traj = Trajectory.empty(ticks, n, m, edges)
    events: list[dict[str, Any]] = []
    k1, k2, k3 = law.k1, law.k2, law.k3
    eps1, eps2, ldt = law.eps1, law.eps2, law.dt
    zeros = np.zeros((n, m))
    neg0 = np.full((n, 4 * m), -0.0)

    def link_states(k: int) -> tuple[NDArray[np.int8], NDArray[np.bool_]]:
        """LinkModel.edge_states and leader_up of tick k (the fault streams advance here)."""
        state = np.zeros(len(edges), dtype=np.int8)
        if edges:
            injected = faults.injected_down(k)
            state[~(active[ea] & active[eb])] = LOST
            state[injected] = INJECTED
            rel = p[eb] - p[ea]
            state[np.sqrt(np.sum(rel * rel, axis=-1)) >= law.R_out] = RANGE
        return state, ~faults.leader_down(k)

    def record_state(k: int) -> None:
        traj.t[k] = k * dt
        traj.p[k], traj.v[k] = p, v
        traj.p0hat[k], traj.v0hat[k] = p0hat, v0hat
        traj.p0[k], traj.v0[k] = leader.p0, leader.v0

    def record_links(k: int, state: NDArray[np.int8], leader_up: NDArray[np.bool_]) -> None:
        traj.link_state[k] = state
        traj.link_up[k] = state == UP
        traj.leader_up[k] = leader_up
        traj.active[k] = active

    def aborted(k: int) -> ReferenceOutcome:
        last = events[-1]
        message = f"follower {last['follower']} lost at tick {k}: {last['cause']}"
        return ReferenceOutcome(trajectory=traj.truncated(k), events=events, aborted=message)

    for k in range(ticks + 1):
        record_state(k)
        if k == ticks:
            state, leader_up = link_states(k)
            record_links(k, state, leader_up)
            break
        # ---- process faults at the tick boundary (simulation/reference.py) ----
        frozen: list[int] = []
        for action in faults.process_actions(k):
            if action.role != "agent" or action.fid is None:
                continue
            fid = action.fid
            if action.kind == "kill" and active[fid - 1]:
                active[fid - 1] = False
                events.append({"k": k, "event": "lost", "follower": fid, "cause": "killed (fault)"})
            elif action.kind == "freeze" and active[fid - 1] and action.duration > deadline:
                frozen.append(fid)
            elif action.kind == "restart" and not active[fid - 1]:
                active[fid - 1] = True
                p0hat[fid - 1] = 0.0  # a fresh estimator
                v0hat[fid - 1] = 0.0
                events.append({"k": k, "event": "rejoin", "follower": fid})
        if abort and events and events[-1]["event"] == "lost":
            return aborted(k)

        # ---- the world: link states, measurements, what crosses each link ----
        state, leader_up = link_states(k)
        t = k * ldt
        tau_p, tau_v, dtau_v = offsets.at(t)
        sigma_p, sigma_v = faults.noise_sigmas(k)
        noisy = sigma_p > 0.0 or sigma_v > 0.0
        pm, vm = p, v
        if noisy:
            pm = p + faults.noise(p.shape, sigma_p)
            vm = v + faults.noise(v.shape, sigma_v)
        delays = faults.delays(k) if max_delay else {}
        live = nb_valid & (state[nb_edge] == UP) if edges else nb_valid
        live = live & active[:, np.newaxis]
        # X: what the graph sums of eq. (4) and (5) subtract, own row minus neighbour row.
        X = np.concatenate([p0hat, v0hat, pm - tau_p, vm - tau_v], axis=1)
        override: dict[tuple[int, int], tuple[Array, Array, Array]] = {}
        if delays:
            live, override = _delayed(live, nb_idx, nb_edge, delays, history, offsets, k, ldt, m)
        if max_delay:
            history.append((np.concatenate([pm, vm, p0hat, v0hat], axis=1), state.copy()))
        record_links(k, state, leader_up)

        # ---- every follower's law (agent.law.follower_step), all at once ----
        # Slot s of follower i holds its s-th neighbour by id; slots are added s = 0, 1, ... in turn.
        nbr_x, nbr_p, nbr_v = X[nb_idx], pm[nb_idx], vm[nb_idx]
        for (i, s), (xrow, prow, vrow) in override.items():
            nbr_x[i, s], nbr_p[i, s], nbr_v[i, s] = xrow, prow, vrow
        terms = np.where(live[..., np.newaxis], X[:, np.newaxis, :] - nbr_x, -0.0)
        acc = neg0
        for s in range(deg):
            acc = acc + terms[:, s]
        any_live = live.any(axis=1)[:, np.newaxis]
        hear = (hears & leader_up)[:, np.newaxis]
        # Estimator (eq. 4): consensus_error(own, nbrs, leader), then the Euler step.
        p0, v0 = leader.p0, leader.v0
        ce_p = acc[:, :m] + np.where(hear, p0hat - p0, -0.0)
        ce_v = acc[:, m : 2 * m] + np.where(hear, v0hat - v0, -0.0)
        none = ~(any_live | hear)
        ce_p = np.where(none, p0hat * 0.0, ce_p)
        ce_v = np.where(none, v0hat * 0.0, ce_v)
        dp = v0hat - eps1 * np.sign(ce_p)
        dv = -eps2 * np.sign(ce_v)
        p0hat_next = p0hat + ldt * dp
        v0hat_next = v0hat + ldt * dv
        # Formation term (eqs. 5, 6).
        eh_p = pm - p0hat - tau_p
        eh_v = vm - v0hat - tau_v
        xi_p = np.where(any_live, acc[:, 2 * m : 3 * m], X[:, 2 * m : 3 * m] * 0.0) + eh_p
        xi_v = np.where(any_live, acc[:, 3 * m :], X[:, 3 * m :] * 0.0) + eh_v
        u_f = k1 * xi_p + k2 * xi_v
        if k3 != 0.0:
            use = np.ones((n, 1), dtype=bool)
            if law.k3_deadband > 0.0:
                use = ~(_norms(eh_v) < law.k3_deadband)[:, np.newaxis]
            u_f = np.where(use, u_f - k3 * np.sign(eh_v), u_f)
        u_f = u_f + dtau_v
        u_ca = zeros
        if law.ca or noisy:  # the world senses (and draws the sensing noise) even with CA off
            sensed = _sensed(sensing, p, v, active, faults if noisy else None, sigma_p, sigma_v)
            if law.ca:
                u_ca = _collision_avoidance(*sensed, n, law)
        u_cp = _connectivity(nbr_p, nbr_v, pm, vm, live, law) if law.cp else zeros
        u = u_f + u_ca + u_cp
        u = np.where(active[:, np.newaxis], u, 0.0)

        for fid in frozen:
            u[fid - 1] = 0.0
            active[fid - 1] = False
            events.append({"k": k, "event": "lost", "follower": fid,
                           "cause": f"no control within the {deadline:g} s deadline (frozen, fault)"})
        if abort and frozen:
            return aborted(k)
        traj.u[k] = u
        p, v = integrate(p, v, u, dt)
        p0hat = np.where(active[:, np.newaxis], p0hat_next, p0hat)
        v0hat = np.where(active[:, np.newaxis], v0hat_next, v0hat)
        traj.u0[k] = leader.advance()
        if progress is not None:
            progress(k + 1, ticks)
    return ReferenceOutcome(trajectory=traj, events=events)


def _delayed(live: NDArray[np.bool_], nb_idx: Ints, nb_edge: Ints, delays: Mapping[int, int],
             history: deque[tuple[Array, NDArray[np.int8]]], offsets: Offsets, k: int, dt: float,
             m: int) -> tuple[NDArray[np.bool_], dict[tuple[int, int], tuple[Array, Array, Array]]]:
    """Delayed links (WorldCore._delayed_rows, AgentCore.inputs): the slot carries the sender's
    tick k-n data and offsets, and only if the link was up at tick k-n as well as now."""
    live = live.copy()
    override: dict[tuple[int, int], tuple[Array, Array, Array]] = {}
    for i, s in zip(*np.nonzero(live)):
        lag = delays.get(int(nb_edge[i, s]), 0)
        if lag == 0:
            continue
        if lag > len(history):
            live[i, s] = False  # no message that old exists yet
            continue
        old_table, old_state = history[-lag]
        if old_state[nb_edge[i, s]] != UP:
            live[i, s] = False
            continue
        j = int(nb_idx[i, s])
        tp, tv, _ = offsets.at((k - lag) * dt)
        row = old_table[j]
        xrow = np.concatenate([row[2 * m : 3 * m], row[3 * m :], row[:m] - tp[j], row[m : 2 * m] - tv[j]])
        override[(int(i), int(s))] = (xrow, row[:m], row[m : 2 * m])
    return live, override


def _sum_in_order(owner: Ints, terms: Array, n: int) -> Array:
    """Per follower, +0.0 plus its rows of ``terms`` one after another, in the given (sorted) order."""
    out = np.zeros((n, terms.shape[1]))
    if terms.shape[0] == 0:
        return out
    counts = np.bincount(owner, minlength=n)
    start = np.cumsum(counts) - counts
    pos = np.arange(owner.shape[0]) - start[owner]
    width = int(counts.max())
    slot = np.full((n, width), terms.shape[0], dtype=np.intp)
    slot[owner, pos] = np.arange(owner.shape[0])
    padded = np.concatenate([terms, np.full((1, terms.shape[1]), -0.0)])
    for s in range(width):
        out = out + padded[slot[:, s]]
    return out


class Sensing:
    """The pairs within r_bar at every tick, from a Verlet list: the pairs within r_bar + skin,
    found by the grid and kept while no body has moved more than skin / 2 since (then no pair
    outside the list can be within r_bar). Exact: the list only narrows where the distances,
    computed by the reference's formula, are looked at."""

    def __init__(self, r_bar: float, skin: float) -> None:
        self.r_bar = r_bar
        self.skin = skin
        self.ref: Array | None = None
        self.a = self.b = np.zeros(0, dtype=np.intp)

    def pairs(self, p: Array) -> tuple[Ints, Ints]:
        """(i, j), i < j, with ||p_j - p_i|| <= r_bar."""
        if self.ref is None or self.ref.shape != p.shape or self._moved(p) > 0.45 * self.skin:
            self.a, self.b, _ = close_pairs(p, self.r_bar + self.skin)
            self.ref = p.copy()
        rel = p[self.b] - p[self.a]
        near = np.sqrt(np.sum(rel * rel, axis=-1)) <= self.r_bar
        return self.a[near], self.b[near]

    def _moved(self, p: Array) -> float:
        step = p - self.ref
        return float(np.sqrt(np.max(np.sum(step * step, axis=-1)))) if p.shape[0] else 0.0


def _sensed(sensing: Sensing, p: Array, v: Array, active: NDArray[np.bool_], faults: FaultModel | None,
            sigma_p: float, sigma_v: float) -> tuple[Ints, Array, Array]:
    """What every active follower senses for CA (WorldCore.inboxes): the bodies within r_bar,
    as rows (i, p_j - p_i, v_j - v_i) sorted by (i, j), with the sensing noise when it is on."""
    n = p.shape[0]
    a, b = sensing.pairs(p)
    # Directed pairs (i senses j), sorted by (i, j): the order of the sensed rows.
    I = np.concatenate([a, b])
    J = np.concatenate([b, a])
    keep = active[I]
    I, J = I[keep], J[keep]
    order = np.lexsort((J, I))
    I, J = I[order], J[order]
    rel_p = p[J] - p[I]
    rel_v = v[J] - v[I]
    if faults is not None:
        rel_p, rel_v = _sensing_noise(I, rel_p, rel_v, n, faults, sigma_p, sigma_v)
    return I, rel_p, rel_v


def _collision_avoidance(I: Ints, rel_p: Array, rel_v: Array, n: int, law: Any) -> Array:
    """agent.law.collision_avoidance of every follower over its sensed rows."""
    m = rel_p.shape[1]
    if I.shape[0] == 0:
        return np.zeros((n, m))
    d = _norms(rel_p)
    near = (d <= law.r_bar) & (d > 0.0)
    f = np.zeros(d.shape[0])
    if near.any():
        f[near] = _ca_magnitudes(d[near], _approach_speeds(rel_p[near], rel_v[near], d[near]), law)
    hit = f != 0.0
    if not hit.any():
        return np.zeros((n, m))
    safe = np.where(hit, d, 1.0)
    terms = np.where(hit[:, np.newaxis], f[:, np.newaxis] * (-rel_p) / safe[:, np.newaxis], -0.0)
    return _sum_in_order(I, terms, n)


def _sensing_noise(I: Ints, rel_p: Array, rel_v: Array, n: int, faults: FaultModel, sigma_p: float,
                   sigma_v: float) -> tuple[Array, Array]:
    """The world draws, follower by follower (active ones, by id), rel_p's noise then rel_v's:
    one stream, so one draw of the whole length, cut the same way."""
    m = rel_p.shape[1]
    total = I.shape[0]
    if total == 0:
        return rel_p, rel_v
    z = faults.noise((2 * total * m,), 1.0)
    counts = np.bincount(I, minlength=n)
    start = np.cumsum(counts) - counts  # first pair of each follower
    pos = np.arange(total) - start[I]
    base = 2 * m * start[I]  # where follower I's draws begin
    cols = np.arange(m)
    ip = (base + pos * m)[:, np.newaxis] + cols
    iv = (base + counts[I] * m + pos * m)[:, np.newaxis] + cols
    return rel_p + sigma_p * z[ip], rel_v + sigma_v * z[iv]


def _connectivity(nbr_p: Array, nbr_v: Array, pm: Array, vm: Array, live: NDArray[np.bool_], law: Any) -> Array:
    """agent.law.connectivity_preservation of every follower over its live neighbours' rows."""
    n, deg, m = nbr_p.shape
    out = np.zeros((n, m))
    if deg == 0:
        return out
    rel_p = nbr_p - pm[:, np.newaxis, :]
    rel_v = nbr_v - vm[:, np.newaxis, :]
    d = _norms(rel_p)
    band = live & (d >= law.R_t) & (d < law.R_out)
    if not band.any():
        return out
    f = np.zeros((n, deg))
    f[band] = _cp_magnitudes(d[band], _approach_speeds(rel_p[band], rel_v[band], d[band]), law)
    hit = f != 0.0
    if not hit.any():
        return out
    safe = np.where(hit, d, 1.0)
    terms = np.where(hit[..., np.newaxis], f[..., np.newaxis] * rel_p / safe[..., np.newaxis], -0.0)
    for s in range(deg):
        out = out + terms[:, s]
    return out


# --------------------------------------------------------------------------------------------
# Which engine
# --------------------------------------------------------------------------------------------


def use_fast(scenario: Scenario, flag: bool | None) -> bool:
    """``--fast`` (True), ``--no-fast`` (False) or neither (None: from AUTO_FAST_MIN_N followers on,
    when the scenario is one the fast path runs exactly)."""
    if flag is None:
        return scenario.n >= AUTO_FAST_MIN_N and why_not_fast(scenario) is None
    if flag:
        reason = why_not_fast(scenario)
        if reason is not None:
            raise FastUnsupported(f"--fast: {reason}")
    return flag


def add_fast_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fast", action=argparse.BooleanOptionalAction, default=None,
                   help="the vectorised reference (bit-equal to the per-follower one; the default from "
                        f"{AUTO_FAST_MIN_N} followers on); --no-fast forces the per-follower path")
