"""Every follower's control law at once: ``agent/law.py`` on arrays, equation for equation.

The declared sibling of the per-follower law. Each public name here is the twin of the one in
``agent.law`` without (or with) its plural ``s``, and does the same IEEE-754 double operations in
the same order, on arrays with one row per follower (or per pair) instead of one follower's plain
floats; ``tests/test_law.py`` and ``tests/test_batch_engine.py`` prove the twins equal, bit for bit:

================================  =========================================  =========
``agent.law`` (one follower)      ``agent.law_batch`` (every follower)       equations
================================  =========================================  =========
``FollowerInputs``                ``BatchInputs``
``AgentCore.inputs``' rows        ``slot_rows``
``norm``                          ``norms``
``consensus_error``               ``consensus_errors``                       4, 5
(its four calls in one step)      ``consensus_errors_of``                    4, 5
``estimator_step``                ``estimator_steps``                        4
``formation_term``                ``formation_terms``                        5, 6
``approach_speed``                ``approach_speeds``                        7, 11
``w_ca``, ``w_cp``                ``w_cas``, ``w_cps``                       9, 13
``ca_magnitude``                  ``ca_magnitudes``                          7-9
``cp_magnitude``                  ``cp_magnitudes``                          11-13
``collision_avoidance``           ``collision_avoidances``                   10
``connectivity_preservation``     ``connectivity_preservations``             14
``follower_step``                 ``follower_steps``                         15
``FollowerOutput``                ``BatchOutput``
``Offset.at`` (contract)          ``BatchOffsets.at``
================================  =========================================  =========

One difference of form, none of arithmetic: the law's ``estimator_step`` and ``formation_term``
each call ``consensus_error`` (twice); here ``consensus_errors_of`` does those four sums in one
pass, the four quantities side by side (columns never mix), and hands the results to
``estimator_steps`` and ``formation_terms``.

How the order of every sum is kept (docs/model.md, "Rounding order"):

* graph sums run over **neighbour slots**: follower i's graph neighbours sorted by id are its
  slots 0..D-1 (``BatchInputs.nbr_index``, (N, D)); slot s of every follower is added in one
  array operation, s = 0, 1, ... in turn, so each follower's sum is the left-to-right sum over
  its live neighbours in id order that ``consensus_error``'s loop does. A slot that is not live
  adds ``-0.0``, which is exact (``x + (-0.0) == x`` for every x, signed zeros included), and
  the accumulator starts at ``-0.0`` as the law's does; the leader's term comes last, and a
  follower with nothing live gets ``own * 0.0``, as in ``consensus_error``;
* the CA sum runs over the sensed rows sorted by (i, j), and the CP sum over the live slots,
  slot by slot again, from +0.0 as the law's loops;
* sums over the m coordinates (norms, dot products) are ``np.add.reduce`` over the last axis,
  which adds the m = 2 or 3 items left to right, as the law's loops do;
* ``exp`` and ``cos`` are libm's (``math.exp``, ``math.cos``) applied element by element to the
  active pairs, as the law calls them (numpy's vectorised exp differs from libm's in the last
  bit for about 5 % of the arguments here); +, -, *, /, sqrt and sign are IEEE operations
  whatever array they run in.

Pure: no I/O, no clock, no state. Unlike ``agent.law`` this imports numpy, so a follower
process (``agent/process.py``) never imports it (``tests/test_architecture.py``); the batch
engine (``simulation/batch.py``) does, and supplies what the world delivers: the measured
states, the live slots, the sensed rows, the leader's state where it is heard.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from formation.contract.scenario import LawParams, Scenario

Array = NDArray[np.float64]
Ints = NDArray[np.intp]
Bools = NDArray[np.bool_]


def _libm(fn: Callable[[float], float], x: Array) -> Array:
    """fn (math.exp, math.cos) of every element: the law's libm calls, not numpy's SIMD ones."""
    return np.fromiter(map(fn, x.tolist()), dtype=np.float64, count=x.shape[0])


def norms(x: Array) -> Array:
    """``agent.law.norm`` of every row: sqrt(x_1^2 + ... + x_m^2), summed left to right."""
    return np.sqrt(np.add.reduce(x * x, axis=-1))


# --------------------------------------------------------------------------------------------
# The formation offsets every follower knows (Offset.at)
# --------------------------------------------------------------------------------------------


class BatchOffsets:
    """tau_p, tau_v, d(tau_v)/dt of every follower at t, (N, m) each: ``Offset.at`` of each.

    Offset.at forms, term by term, tau_p = const + amp s, tau_v = 0 + (amp omega) c and
    dtau_v = 0 - (amp omega^2) s with s, c = math.sin, math.cos(omega t + phase); so does this,
    with term slot q of every follower at once (one libm call per distinct (omega, phase)).
    """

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
            which = np.array(
                [slot_of[(float(omega[i]), float(phase[i]))] if has[i] else 0 for i in range(n)],
                dtype=np.intp,
            )
            self.slots.append((has[:, np.newaxis], amp, amp_w, amp_w2, pairs, which))
        self._cache = self._compute(0.0) if self.constant else None

    def at(self, t: float) -> tuple[Array, Array, Array]:
        """(tau_p, tau_v, dtau_v) of every follower at t."""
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
# Inputs and outputs
# --------------------------------------------------------------------------------------------


@dataclass(slots=True)
class BatchInputs:
    """``agent.law.FollowerInputs`` of every follower at tick k, as arrays.

    Own state, (N, m) each: ``p``, ``v`` as each follower senses itself, its estimates
    ``p0hat``, ``v0hat`` and its offsets ``tau_p``, ``tau_v``, ``dtau_v`` at t.

    Neighbours by slot: slot s of follower i is its s-th graph neighbour by id,
    ``nbr_index[i, s]`` (N, D); ``nbr_live`` (N, D) says which slots carry a message this tick
    (a live link, a neighbour that exists); the rest are ignored, as absent rows are. A slot's
    message is its neighbour's own row of this tick (p, v, p0hat, v0hat, and the neighbour's
    offsets at t), except the ``delayed_slots`` (K, 2: i, s), whose message is an older one:
    ``delayed_rows`` (K, 6m) holds its p, v, p0hat, v0hat and the sender's offsets tau_p, tau_v
    at the tick it was sent.

    Leader: ``leader_p0``, ``leader_v0`` (m,), or (N, m) when a leader link is delayed (each
    follower's row the leader's state it takes), counted for the followers with
    ``hears_leader`` (N,: b_i = 1 and the leader link up this tick).

    Sensed (CA): one row per (follower, agent within r_bar), sorted by (follower, agent):
    ``sensed_owner`` (the follower's 0-based index), ``sensed_rel_p`` = p_j - p_i and
    ``sensed_rel_v`` = v_j - v_i. Empty when collision avoidance is off.
    """

    p: Array
    v: Array
    p0hat: Array
    v0hat: Array
    tau_p: Array
    tau_v: Array
    dtau_v: Array
    nbr_index: Ints
    nbr_live: Bools
    leader_p0: Array
    leader_v0: Array
    hears_leader: Bools
    sensed_owner: Ints
    sensed_rel_p: Array
    sensed_rel_v: Array
    delayed_slots: Ints
    delayed_rows: Array


@dataclass(slots=True)
class BatchOutput:
    """``agent.law.FollowerOutput`` of every follower, (N, m) each: u (eq. 15), its parts, and
    the tick k+1 estimates."""

    u: Array
    u_f: Array
    u_ca: Array
    u_cp: Array
    p0hat_next: Array
    v0hat_next: Array


# --------------------------------------------------------------------------------------------
# Estimator (eq. 4)
# --------------------------------------------------------------------------------------------


def consensus_errors(
    own: Array, nbrs: Array, live: Bools, leader: Array | None = None, hears: Bools | None = None
) -> Array:
    """``agent.law.consensus_error`` of every follower: sum_j a_ij (own - x_j) + b_i (own - x_0).

    ``own`` (N, w), ``nbrs`` (N, D, w) by neighbour slot, ``live`` (N, D): the live slots'
    terms are summed slot by slot from -0.0, then the leader's term ``own - leader`` (``leader``
    (w,)) where ``hears`` (N, w) is True. With neither a live slot nor the leader's term the
    result is ``own * 0.0``, as the law's. Columns never mix, so several quantities are summed
    side by side (``consensus_errors_of``); for the formation term (eq. 5) ``own`` and ``nbrs``
    are ``x - tau``: the differences the law forms with ``offsets``.
    """
    terms = np.where(live[..., np.newaxis], own[:, np.newaxis, :] - nbrs, -0.0)
    acc = np.full(own.shape, -0.0)
    for s in range(nbrs.shape[1]):  # slot by slot, in place: the law's left-to-right loop
        np.add(acc, terms[:, s], out=acc)
    counted: Bools = np.any(live, axis=1)[:, np.newaxis]
    if leader is not None and hears is not None:
        acc = acc + np.where(hears, own - leader, -0.0)
        counted = counted | hears
    return np.where(counted, acc, own * 0.0)


def slot_rows(inp: BatchInputs) -> tuple[Array, Array, Array, Array]:
    """What the graph sums of eqs. (4), (5) and (14) look at, as ``AgentCore.inputs`` hands it to
    the law: (own, nbrs, nbr_p, nbr_v).

    ``own`` (N, 4m) is every follower's [p0hat, v0hat, p - tau_p, v - tau_v]; ``nbrs``
    (N, D, 4m) the same of each neighbour slot, as the slot's message and the sender's offsets
    give it (``consensus_error``'s rows, and ``row - tau`` with ``offsets``); ``nbr_p``,
    ``nbr_v`` (N, D, m) the slots' p and v (for CP)."""
    m = inp.p.shape[1]
    own = np.concatenate([inp.p0hat, inp.v0hat, inp.p - inp.tau_p, inp.v - inp.tau_v], axis=1)
    idx = inp.nbr_index
    nbrs, nbr_p, nbr_v = own[idx], inp.p[idx], inp.v[idx]
    if inp.delayed_slots.shape[0]:
        i, s = inp.delayed_slots[:, 0], inp.delayed_slots[:, 1]
        old = inp.delayed_rows
        p, v, tau_p, tau_v = old[:, :m], old[:, m : 2 * m], old[:, 4 * m : 5 * m], old[:, 5 * m :]
        nbrs[i, s] = np.concatenate([old[:, 2 * m : 4 * m], p - tau_p, v - tau_v], axis=1)
        nbr_p[i, s] = p
        nbr_v[i, s] = v
    return own, nbrs, nbr_p, nbr_v


def consensus_errors_of(
    own: Array, nbrs: Array, inp: BatchInputs
) -> tuple[Array, Array, Array, Array]:
    """The four ``consensus_error`` calls of ``estimator_step`` (eq. 4: e_p over p0hat, e_v
    over v0hat, with the leader) and ``formation_term`` (eq. 5: the sums of xi_p over
    p - tau_p and of xi_v over v - tau_v, without), as one ``consensus_errors`` over the four
    quantities side by side (``slot_rows``): (e_p, e_v, sum of xi_p, sum of xi_v), (N, m) each."""
    n, w = own.shape
    m = w // 4
    if inp.leader_p0.ndim == 2:  # per follower (a delayed leader link): the same elementwise bits
        leader = np.concatenate([inp.leader_p0, inp.leader_v0, np.zeros((n, 2 * m))], axis=1)
    else:
        leader = np.concatenate([inp.leader_p0, inp.leader_v0, np.zeros(2 * m)])
    hears = np.zeros((n, w), dtype=bool)
    hears[:, : 2 * m] = inp.hears_leader[
        :, np.newaxis
    ]  # the leader: a reference of the estimates only
    e = consensus_errors(own, nbrs, inp.nbr_live, leader, hears)
    return e[:, :m], e[:, m : 2 * m], e[:, 2 * m : 3 * m], e[:, 3 * m :]


def estimator_steps(
    p0hat: Array, v0hat: Array, e_p: Array, e_v: Array, eps1: float, eps2: float, dt: float
) -> tuple[Array, Array]:
    """``agent.law.estimator_step`` of every follower: eq. (4), one forward Euler step, from
    the consensus errors e_p, e_v of the estimates (``consensus_errors_of``):

    p0hat' = v0hat - eps1 sign(e_p),  v0hat' = -eps2 sign(e_v).
    """
    p_next = p0hat + dt * (v0hat - eps1 * np.sign(e_p))
    v_next = v0hat + dt * (-eps2 * np.sign(e_v))
    return p_next, v_next


# --------------------------------------------------------------------------------------------
# Formation term (eqs. 5, 6)
# --------------------------------------------------------------------------------------------


def formation_terms(inp: BatchInputs, xi_p: Array, xi_v: Array, law: LawParams) -> Array:
    """``agent.law.formation_term`` of every follower: eq. (6),
    u_f = k1 xi_p + k2 xi_v - k3 sign(eh_v) + d(tau_v)/dt, the k3 term dropped while
    ||eh_v|| < k3_deadband (Remark 2; 0 means never). ``xi_p``, ``xi_v`` are the graph sums of
    eq. (5) (``consensus_errors_of``); eh_p = p - p0hat - tau_p and eh_v are added here."""
    p, v, tau_p, tau_v = inp.p, inp.v, inp.tau_p, inp.tau_v
    eh_v = (v - inp.v0hat) - tau_v
    u = law.k1 * (xi_p + ((p - inp.p0hat) - tau_p)) + law.k2 * (xi_v + eh_v)
    if law.k3 != 0.0:
        if law.k3_deadband > 0.0:
            use = ~(norms(eh_v) < law.k3_deadband)[:, np.newaxis]
            u = np.where(use, u - law.k3 * np.sign(eh_v), u)
        else:
            u = u - law.k3 * np.sign(eh_v)
    return u + inp.dtau_v


# --------------------------------------------------------------------------------------------
# Relative approach speed, collision avoidance (eqs. 7-10), connectivity (eqs. 11-14)
# --------------------------------------------------------------------------------------------


def approach_speeds(rel_p: Array, rel_v: Array, d: Array) -> Array:
    """``agent.law.approach_speed`` of every row: rho = (v_i - v_j) . (p_j - p_i) / d, i.e.
    sum((-rel_v) * rel_p) / d summed left to right, for rel_p = p_j - p_i, rel_v = v_j - v_i."""
    return np.add.reduce((-rel_v) * rel_p, axis=-1) / d


def w_cas(d: Array, law: LawParams) -> Array:
    """``agent.law.w_ca`` of every d: eq. (9),
    1 + cos(pi (d - 2 r_out + r_bar) / (2 (r_bar - r_out)))."""
    arg = math.pi * (d - 2.0 * law.r_out + law.r_bar) / (2.0 * (law.r_bar - law.r_out))
    return 1.0 + _libm(math.cos, arg)


def w_cps(d: Array, law: LawParams) -> Array:
    """``agent.law.w_cp`` of every d: eq. (13),
    1 + cos(pi (d - 2 R_in + R_t) / (2 (R_t - R_in)))."""
    arg = math.pi * (d - 2.0 * law.R_in + law.R_t) / (2.0 * (law.R_t - law.R_in))
    return 1.0 + _libm(math.cos, arg)


def _weights(
    d: Array, band: Bools, law: LawParams, w: Callable[[Array, LawParams], Array]
) -> Array:
    """1 outside the smoothing band; inside it the band's w (or 0 with the hard cut-off)."""
    weight = np.ones_like(d)
    if not law.chattering_free:
        weight[band] = 0.0
    elif band.any():
        weight[band] = w(d[band], law)
    return weight


def ca_magnitudes(d: Array, rho: Array, law: LawParams) -> Array:
    """``agent.law.ca_magnitude`` of every pair (1-D d, rho): eqs. (7-9), |f_ca| >= 0.

    delta_ca (1 - exp(-rho)) / (max(d - 2r, 0) + mu)^2, times w_ca(d) in r_out < d <= r_bar
    (0 there with chattering_free off), for rho > 0 and d <= r_bar; else 0."""
    out = np.zeros_like(d)
    active = (rho > 0.0) & (d <= law.r_bar)
    if active.any():
        da = d[active]
        gap = np.maximum(da - 2.0 * law.r, 0.0) + law.mu
        base = law.delta_ca * (1.0 - _libm(math.exp, -rho[active])) / (gap * gap)
        out[active] = _weights(da, da > law.r_out, law, w_cas) * base
    return out


def cp_magnitudes(d: Array, rho: Array, law: LawParams) -> Array:
    """``agent.law.cp_magnitude`` of every pair (1-D d, rho): eqs. (11-13), |f_cp| >= 0.

    delta_conn (1 - exp(rho)) / (R_out - d + mu)^2, times w_cp(d) in R_t <= d < R_in (0 there
    with chattering_free off), for rho < 0 and R_t <= d < R_out; else 0."""
    out = np.zeros_like(d)
    active = (rho < 0.0) & (d >= law.R_t) & (d < law.R_out)
    if active.any():
        da = d[active]
        gap = law.R_out - da + law.mu
        base = law.delta_conn * (1.0 - _libm(math.exp, rho[active])) / (gap * gap)
        out[active] = _weights(da, da < law.R_in, law, w_cps) * base
    return out


def _sum_in_order(owner: Ints, terms: Array, n: int) -> Array:
    """Per follower, +0.0 plus its rows of ``terms`` one after another, in the given (sorted)
    order: row r of follower i is its slot r, and slots are added in turn."""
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


def collision_avoidances(owner: Ints, rel_p: Array, rel_v: Array, n: int, law: LawParams) -> Array:
    """``agent.law.collision_avoidance`` of every follower: eq. (10),
    u_ca_i = sum_j f_ca_ij (p_i - p_j) / d over its sensed rows (``owner`` sorted, rows
    p_j - p_i and v_j - v_i); a coincident pair (d = 0) has no direction and is skipped."""
    m = rel_p.shape[1]
    if owner.shape[0] == 0:
        return np.zeros((n, m))
    d = norms(rel_p)
    near = (d <= law.r_bar) & (d > 0.0)
    f = np.zeros(d.shape[0])
    if near.any():
        f[near] = ca_magnitudes(d[near], approach_speeds(rel_p[near], rel_v[near], d[near]), law)
    hit = f != 0.0
    if not hit.any():
        return np.zeros((n, m))
    safe = np.where(hit, d, 1.0)
    terms = np.where(hit[:, np.newaxis], f[:, np.newaxis] * (-rel_p) / safe[:, np.newaxis], -0.0)
    return _sum_in_order(owner, terms, n)


def connectivity_preservations(rel_p: Array, rel_v: Array, live: Bools, law: LawParams) -> Array:
    """``agent.law.connectivity_preservation`` of every follower: eq. (14),
    u_cp_i = sum_j f_cp_ij (p_j - p_i) / d over its live neighbour slots (rel_p, rel_v (N, D, m):
    p_j - p_i and v_j - v_i as the neighbours sent them), slot by slot from +0.0."""
    n, deg, m = rel_p.shape
    out = np.zeros((n, m))
    if deg == 0:
        return out
    d = norms(rel_p)
    band = live & (d >= law.R_t) & (d < law.R_out)
    if not band.any():
        return out
    f = np.zeros((n, deg))
    f[band] = cp_magnitudes(d[band], approach_speeds(rel_p[band], rel_v[band], d[band]), law)
    hit = f != 0.0
    if not hit.any():
        return out
    safe = np.where(hit, d, 1.0)
    terms = np.where(hit[..., np.newaxis], f[..., np.newaxis] * rel_p / safe[..., np.newaxis], -0.0)
    for s in range(deg):
        out = out + terms[:, s]
    return out


# --------------------------------------------------------------------------------------------
# The whole step (eq. 15)
# --------------------------------------------------------------------------------------------


def follower_steps(inp: BatchInputs, law: LawParams) -> BatchOutput:
    """``agent.law.follower_step`` of every follower: u = u_f + u_ca + u_cp (eq. 15) and the
    estimator's Euler step, from tick-k inputs only; the estimates returned are for tick k+1."""
    own, nbrs, nbr_p, nbr_v = slot_rows(inp)
    e_p, e_v, xi_p, xi_v = consensus_errors_of(own, nbrs, inp)
    p0hat_next, v0hat_next = estimator_steps(
        inp.p0hat, inp.v0hat, e_p, e_v, law.eps1, law.eps2, law.dt
    )
    u_f = formation_terms(inp, xi_p, xi_v, law)
    n = inp.p.shape[0]
    zero = np.zeros_like(inp.p)
    u_ca = (
        collision_avoidances(inp.sensed_owner, inp.sensed_rel_p, inp.sensed_rel_v, n, law)
        if law.ca
        else zero
    )
    if law.cp:
        rel_p = nbr_p - inp.p[:, np.newaxis, :]
        rel_v = nbr_v - inp.v[:, np.newaxis, :]
        u_cp = connectivity_preservations(rel_p, rel_v, inp.nbr_live, law)
    else:
        u_cp = zero
    u = (u_f + u_ca) + u_cp
    return BatchOutput(
        u=u, u_f=u_f, u_ca=u_ca, u_cp=u_cp, p0hat_next=p0hat_next, v0hat_next=v0hat_next
    )
