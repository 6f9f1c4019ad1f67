"""One follower's control law: pure functions over float64 values (Python floats).

The law for one follower, the one the follower process (``formation agent``) runs. The scalar
engine of the in-process reference (``formation simulate --engine scalar``) calls
:func:`follower_step` with the same inputs, so their results agree to the bit. Its declared
sibling, ``agent/law_batch.py``, is the same law for every follower at once on arrays (the batch
engine, ``--engine batch``): each of its public names is the twin of one here (``ca_magnitudes``
of ``ca_magnitude``, ``follower_steps`` of ``follower_step``, ...), doing the same float
operations in the same order, and is proven equal to this code, bit for bit, by
``tests/test_law.py`` and ``tests/test_batch_engine.py``. Equation numbers are the paper's; the
exact reading of every garbled equation is ``docs/model.md``.

Conventions:
* ``m`` is the dimension (2 or 3); a vector is a sequence of m floats (a list, a tuple, or a
  numpy row), a stack of vectors a sequence of them. Results are lists of floats.
* Plain Python floats, not numpy: a follower's vectors have 2 or 3 components and a handful of
  neighbours, where each numpy call costs more than the arithmetic it does (docs/benchmarks.md).
  Every operation is an IEEE-754 double operation (CPython never fuses a multiply and an add),
  so the bits are those of the same expression on numpy arrays; ``exp`` and ``cos`` are libm's
  (``math``), and the batch twin calls the same functions.
* ``sign`` is elementwise with sign(0) = 0 (and sign(-0) = +0, as numpy's).
* Every sum runs left to right in the order given: over neighbours in the order of the rows,
  which callers keep sorted by follower id, never in arrival order (docs/model.md, "Rounding
  order"); over the m coordinates from the first. A sum starts from -0.0, which gives the bits
  of a sum that starts from its first term (-0.0 + x == x for every x, signed zeros included).
* The loops run a coordinate at a time over plain floats, without building a list per term:
  in CPython 3.11 a list comprehension is a function call, which cost more than its arithmetic.
* No I/O, no clock, no global state: the same inputs give the same bits.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from operator import sub as _sub

from formation.contract.scenario import LawParams

Vec = Sequence[float]
Rows = Sequence[Vec]

_PI = math.pi
_exp = math.exp
_cos = math.cos
_sqrt = math.sqrt


def sign(x: float) -> float:
    """numpy.sign of one float: 1.0, -1.0, 0.0 for +-0.0, NaN for NaN."""
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0 if x == 0.0 else x


def norm(x: Vec) -> float:
    """sqrt(x_1^2 + ... + x_m^2), summed left to right."""
    acc = 0.0
    for c in x:
        acc += c * c
    return _sqrt(acc)


@dataclass(slots=True)
class FollowerInputs:
    """Everything follower i knows at tick k (t = k dt), and nothing more.

    Own state: ``p``, ``v`` (as the follower senses itself), its estimator state ``p0hat``,
    ``v0hat`` and its formation offsets at t.

    Neighbours: one row per graph neighbour whose message arrived over a live link for this tick,
    sorted by id (``nbr_ids``): their p, v, p0hat, v0hat as sent, and their offsets tau_p, tau_v
    at t (every follower knows the formation's geometry).

    Leader: ``leader_p0``, ``leader_v0`` only when the follower hears the leader this tick
    (b_i = 1 and the leader link is up), else None.

    Sensed: relative positions ``p_j - p_i`` and velocities ``v_j - v_i`` of every agent within
    r_bar (graph neighbour or not), sorted by id; used by collision avoidance only.
    """

    p: Vec
    v: Vec
    p0hat: Vec
    v0hat: Vec
    tau_p: Vec
    tau_v: Vec
    dtau_v: Vec
    nbr_ids: tuple[int, ...]
    nbr_p: Rows
    nbr_v: Rows
    nbr_p0hat: Rows
    nbr_v0hat: Rows
    nbr_tau_p: Rows
    nbr_tau_v: Rows
    leader_p0: Vec | None
    leader_v0: Vec | None
    sensed_rel_p: Rows
    sensed_rel_v: Rows


@dataclass(slots=True)
class FollowerOutput:
    """What follower i produces at tick k: u_i(k) (eq. 15), its parts, and its tick k+1
    estimates."""

    u: list[float]
    u_f: list[float]
    u_ca: list[float]
    u_cp: list[float]
    p0hat_next: list[float]
    v0hat_next: list[float]


# --------------------------------------------------------------------------------------------
# Estimator (eq. 4)
# --------------------------------------------------------------------------------------------


def consensus_error(
    own: Vec,
    nbrs: Rows,
    leader: Vec | None,
    offsets: Rows | None = None,
    own_offset: Vec | None = None,
) -> list[float]:
    """sum_j a_ij (own - x_j) + b_i (own - x_0), summed in row order, then the leader term.

    ``nbrs`` holds only the live neighbours' rows; ``leader`` is None when b_i = 0 or the leader
    link is down. With neither, the result is own * 0 (zeros of own's signs). With ``offsets``
    (one row per neighbour) and ``own_offset`` the terms are (own - own_offset) - (x_j - tau_j):
    the formation term's relative errors.
    """
    if not len(nbrs) and leader is None:
        if own_offset is None:
            return [o * 0.0 for o in own]
        return [(o - t) * 0.0 for o, t in zip(own, own_offset, strict=False)]
    out = []
    for c in range(len(own)):
        o = own[c] if own_offset is None else own[c] - own_offset[c]
        acc = -0.0
        if offsets is None:
            for row in nbrs:
                acc += o - row[c]
        else:
            for row, tau in zip(nbrs, offsets, strict=False):
                acc += o - (row[c] - tau[c])
        if leader is not None:
            acc += o - leader[c]
        out.append(acc)
    return out


def estimator_step(
    p0hat: Vec,
    v0hat: Vec,
    nbr_p0hat: Rows,
    nbr_v0hat: Rows,
    leader_p0: Vec | None,
    leader_v0: Vec | None,
    eps1: float,
    eps2: float,
    dt: float,
) -> tuple[list[float], list[float]]:
    """Eq. (4), forward Euler over one period: returns (p0hat(k+1), v0hat(k+1)).

    p0hat' = v0hat - eps1 sign(sum_j a_ij (p0hat_i - p0hat_j) + b_i (p0hat_i - p0))
    v0hat' =       - eps2 sign(sum_j a_ij (v0hat_i - v0hat_j) + b_i (v0hat_i - v0))
    """
    e_p = consensus_error(p0hat, nbr_p0hat, leader_p0)
    e_v = consensus_error(v0hat, nbr_v0hat, leader_v0)
    neps2 = -eps2
    p_next = []
    v_next = []
    for c in range(len(p0hat)):
        vh = v0hat[c]
        p_next.append(p0hat[c] + dt * (vh - eps1 * sign(e_p[c])))
        v_next.append(vh + dt * (neps2 * sign(e_v[c])))
    return p_next, v_next


# --------------------------------------------------------------------------------------------
# Formation term (eqs. 5, 6)
# --------------------------------------------------------------------------------------------


def formation_term(inp: FollowerInputs, law: LawParams) -> list[float]:
    """Eq. (6): u_f = k1 xi_p + k2 xi_v - k3 sign(eh_v) + d(tau_v)/dt.

    xi_p = sum_j a_ij ((p_i - tau_pi) - (p_j - tau_pj)) + eh_p,  eh_p = p_i - p0hat_i - tau_pi
    xi_v = sum_j a_ij ((v_i - tau_vi) - (v_j - tau_vj)) + eh_v,  eh_v = v_i - v0hat_i - tau_vi
    The k3 term is dropped while ||eh_v|| < k3_deadband (Remark 2; 0 means never).
    """
    p, v, tau_p, tau_v = inp.p, inp.v, inp.tau_p, inp.tau_v
    xi_p = consensus_error(p, inp.nbr_p, None, inp.nbr_tau_p, tau_p)
    xi_v = consensus_error(v, inp.nbr_v, None, inp.nbr_tau_v, tau_v)
    k1, k2, k3 = law.k1, law.k2, law.k3
    m = len(p)
    eh_v = [(v[c] - inp.v0hat[c]) - tau_v[c] for c in range(m)]
    p0hat = inp.p0hat
    u = [
        k1 * (xi_p[c] + ((p[c] - p0hat[c]) - tau_p[c])) + k2 * (xi_v[c] + eh_v[c]) for c in range(m)
    ]
    if k3 != 0.0 and not (law.k3_deadband > 0.0 and norm(eh_v) < law.k3_deadband):
        u = [u[c] - k3 * sign(eh_v[c]) for c in range(m)]
    dtau_v = inp.dtau_v
    return [u[c] + dtau_v[c] for c in range(m)]


# --------------------------------------------------------------------------------------------
# Relative approach speed, collision avoidance (eqs. 7-10), connectivity (eqs. 11-14)
# --------------------------------------------------------------------------------------------


def approach_speed(rel_p: Vec, rel_v: Vec, d: float) -> float:
    """rho_ij = (v_i - v_j) . (p_j - p_i) / d for rel_p = p_j - p_i, rel_v = v_j - v_i.

    rho > 0: the pair is closing; rho < 0: opening. Symmetric in i and j.
    """
    acc = -0.0
    for x, y in zip(rel_v, rel_p, strict=False):
        acc += (-x) * y
    return acc / d


def w_ca(d: float, law: LawParams) -> float:
    """Eq. (9): 1 + cos(pi (d - 2 r_out + r_bar) / (2 (r_bar - r_out))); 1 at r_out, 0 at r_bar."""
    return 1.0 + _cos(_PI * (d - 2.0 * law.r_out + law.r_bar) / (2.0 * (law.r_bar - law.r_out)))


def w_cp(d: float, law: LawParams) -> float:
    """Eq. (13): 1 + cos(pi (d - 2 R_in + R_t) / (2 (R_t - R_in))); 0 at R_t, 1 at R_in."""
    return 1.0 + _cos(_PI * (d - 2.0 * law.R_in + law.R_t) / (2.0 * (law.R_t - law.R_in)))


def ca_magnitude(d: float, rho: float, law: LawParams) -> float:
    """|f_ca| of one pair (eqs. 7-9, as the force of docs/model.md), >= 0, repulsive.

    delta_ca (1 - exp(-rho)) / (max(d - 2r, 0) + mu)^2   if rho > 0 and d <= r_out
    w_ca(d) * (same)                                      if rho > 0 and r_out < d <= r_bar
    0                                                     otherwise
    With chattering_free off the band r_out < d <= r_bar is 0 (a hard cut-off at r_out).
    """
    if not (rho > 0.0 and d <= law.r_bar):
        return 0.0
    gap = max(d - 2.0 * law.r, 0.0) + law.mu
    base = law.delta_ca * (1.0 - _exp(-rho)) / (gap * gap)
    if d <= law.r_out:
        return 1.0 * base
    return (w_ca(d, law) if law.chattering_free else 0.0) * base


def cp_magnitude(d: float, rho: float, law: LawParams) -> float:
    """|f_cp| of one neighbour pair (eqs. 11-13, as the force of docs/model.md), >= 0, attractive.

    delta_conn (1 - exp(rho)) / (R_out - d + mu)^2   if rho < 0 and R_in <= d < R_out
    w_cp(d) * (same)                                  if rho < 0 and R_t <= d < R_in
    0                                                 otherwise
    With chattering_free off the band R_t <= d < R_in is 0 (a hard cut-off at R_in).
    """
    if not (rho < 0.0 and law.R_t <= d < law.R_out):
        return 0.0
    gap = law.R_out - d + law.mu
    base = law.delta_conn * (1.0 - _exp(rho)) / (gap * gap)
    if d >= law.R_in:
        return 1.0 * base
    return (w_cp(d, law) if law.chattering_free else 0.0) * base


def collision_avoidance(rel_p: Rows, rel_v: Rows, law: LawParams) -> list[float]:
    """Eq. (10): u_ca_i = sum_j f_ca_ij (p_i - p_j) / d over the sensed agents (rows).

    Rows are p_j - p_i and v_j - v_i. A coincident pair (d = 0) has no direction and is skipped.
    """
    u = [0.0] * law.dim
    r_bar = law.r_bar
    for rp, rv in zip(rel_p, rel_v, strict=False):
        d = norm(rp)
        if not (d <= r_bar and d > 0.0):
            continue
        f = ca_magnitude(d, approach_speed(rp, rv, d), law)
        if f != 0.0:
            for c in range(len(u)):
                u[c] += (f * -rp[c]) / d
    return u


def connectivity_preservation(rel_p: Rows, rel_v: Rows, law: LawParams) -> list[float]:
    """Eq. (14): u_cp_i = sum_j f_cp_ij (p_j - p_i) / d over the live graph neighbours (rows).

    Rows are p_j - p_i and v_j - v_i as the neighbours sent them.
    """
    u = [0.0] * law.dim
    for rp, rv in zip(rel_p, rel_v, strict=False):
        d = norm(rp)
        if not (law.R_t <= d < law.R_out):
            continue
        f = cp_magnitude(d, approach_speed(rp, rv, d), law)
        if f != 0.0:
            for c in range(len(u)):
                u[c] += (f * rp[c]) / d
    return u


# --------------------------------------------------------------------------------------------
# The whole step (eq. 15)
# --------------------------------------------------------------------------------------------


def follower_step(inp: FollowerInputs, law: LawParams) -> FollowerOutput:
    """One tick of follower i: u_i = u_f + u_ca + u_cp (eq. 15) and the estimator's Euler step.

    Everything is computed from tick-k inputs only; the estimates returned are for tick k+1.
    """
    p0hat_next, v0hat_next = estimator_step(
        inp.p0hat,
        inp.v0hat,
        inp.nbr_p0hat,
        inp.nbr_v0hat,
        inp.leader_p0,
        inp.leader_v0,
        law.eps1,
        law.eps2,
        law.dt,
    )
    u_f = formation_term(inp, law)
    zero = [0.0] * law.dim
    u_ca = collision_avoidance(inp.sensed_rel_p, inp.sensed_rel_v, law) if law.ca else zero
    if law.cp:
        p, v = inp.p, inp.v
        rel_p = [list(map(_sub, row, p)) for row in inp.nbr_p]
        rel_v = [list(map(_sub, row, v)) for row in inp.nbr_v]
        u_cp = connectivity_preservation(rel_p, rel_v, law)
    else:
        u_cp = zero
    u = [(a + b) + c for a, b, c in zip(u_f, u_ca, u_cp, strict=False)]
    return FollowerOutput(
        u=u, u_f=u_f, u_ca=u_ca, u_cp=u_cp, p0hat_next=p0hat_next, v0hat_next=v0hat_next
    )
