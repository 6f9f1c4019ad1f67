"""One follower's control law: pure functions over float64 numpy arrays.

This is the single source of the law. The in-process reference (``formation simulate``) and the
follower process (``formation agent``) both call :func:`follower_step` with the same inputs, so
their results agree to the bit. Equation numbers are the paper's; the exact reading of every
garbled equation is ``PAPER-NOTES.md`` (see ``docs/model.md``).

Conventions:
* ``m`` is the dimension (2 or 3); vectors are shape ``(m,)``, stacks of vectors ``(n, m)``.
* ``sign`` is elementwise with sign(0) = 0 (``numpy.sign``).
* Every sum over neighbours runs over the rows in the order given, which callers keep sorted by
  follower id; never in arrival order (PAPER-NOTES, "Rounding matters").
* No I/O, no clock, no global state: the same inputs give the same bits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from contract.scenario import LawParams

Array = NDArray[np.float64]

_PI = math.pi
_add_rows = np.add.reduce  # (n, m) -> (m,): sequential over rows, so the order is the row order


def _norms(x: Array) -> Array:
    """Euclidean norm of each row of (n, m): sqrt(x_1^2 + ... + x_m^2), summed left to right."""
    return np.sqrt(np.add.reduce(x * x, axis=-1))


@dataclass(frozen=True, slots=True)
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

    p: Array
    v: Array
    p0hat: Array
    v0hat: Array
    tau_p: Array
    tau_v: Array
    dtau_v: Array
    nbr_ids: tuple[int, ...]
    nbr_p: Array
    nbr_v: Array
    nbr_p0hat: Array
    nbr_v0hat: Array
    nbr_tau_p: Array
    nbr_tau_v: Array
    leader_p0: Array | None
    leader_v0: Array | None
    sensed_rel_p: Array
    sensed_rel_v: Array


@dataclass(frozen=True, slots=True)
class FollowerOutput:
    """What follower i produces at tick k: u_i(k) (eq. 15), its parts, and its tick k+1 estimates."""

    u: Array
    u_f: Array
    u_ca: Array
    u_cp: Array
    p0hat_next: Array
    v0hat_next: Array


# --------------------------------------------------------------------------------------------
# Estimator (eq. 4)
# --------------------------------------------------------------------------------------------


def consensus_error(own: Array, nbrs: Array, leader: Array | None) -> Array:
    """sum_j a_ij (own - x_j) + b_i (own - x_0), summed in row order, then the leader term.

    ``nbrs`` is (n, m) with only the live neighbours; ``leader`` is None when b_i = 0 or the
    leader link is down.
    """
    if nbrs.shape[0]:
        # add.reduce over axis 0 adds the rows one after another, in row order.
        acc = _add_rows(own - nbrs)
        if leader is not None:
            acc = acc + (own - leader)
        return acc
    if leader is not None:
        return own - leader
    return own * 0.0


def estimator_step(
    p0hat: Array,
    v0hat: Array,
    nbr_p0hat: Array,
    nbr_v0hat: Array,
    leader_p0: Array | None,
    leader_v0: Array | None,
    eps1: float,
    eps2: float,
    dt: float,
) -> tuple[Array, Array]:
    """Eq. (4), forward Euler over one period: returns (p0hat(k+1), v0hat(k+1)).

    p0hat' = v0hat - eps1 sign(sum_j a_ij (p0hat_i - p0hat_j) + b_i (p0hat_i - p0))
    v0hat' =       - eps2 sign(sum_j a_ij (v0hat_i - v0hat_j) + b_i (v0hat_i - v0))
    """
    dp = v0hat - eps1 * np.sign(consensus_error(p0hat, nbr_p0hat, leader_p0))
    dv = -eps2 * np.sign(consensus_error(v0hat, nbr_v0hat, leader_v0))
    return p0hat + dt * dp, v0hat + dt * dv


# --------------------------------------------------------------------------------------------
# Formation term (eqs. 5, 6)
# --------------------------------------------------------------------------------------------


def formation_term(inp: FollowerInputs, law: LawParams) -> Array:
    """Eq. (6): u_f = k1 xi_p + k2 xi_v - k3 sign(eh_v) + d(tau_v)/dt.

    xi_p = sum_j a_ij ((p_i - tau_pi) - (p_j - tau_pj)) + eh_p,  eh_p = p_i - p0hat_i - tau_pi
    xi_v = sum_j a_ij ((v_i - tau_vi) - (v_j - tau_vj)) + eh_v,  eh_v = v_i - v0hat_i - tau_vi
    The k3 term is dropped while ||eh_v|| < k3_deadband (Remark 2; 0 means never).
    """
    eh_p = inp.p - inp.p0hat - inp.tau_p
    eh_v = inp.v - inp.v0hat - inp.tau_v
    xi_p = consensus_error(inp.p - inp.tau_p, inp.nbr_p - inp.nbr_tau_p, None) + eh_p
    xi_v = consensus_error(inp.v - inp.tau_v, inp.nbr_v - inp.nbr_tau_v, None) + eh_v
    u = law.k1 * xi_p + law.k2 * xi_v
    if law.k3 != 0.0 and not (
        law.k3_deadband > 0.0 and float(_norms(eh_v)) < law.k3_deadband
    ):
        u = u - law.k3 * np.sign(eh_v)
    return u + inp.dtau_v


# --------------------------------------------------------------------------------------------
# Relative approach speed, collision avoidance (eqs. 7-10), connectivity (eqs. 11-14)
# --------------------------------------------------------------------------------------------


def approach_speed(rel_p: Array, rel_v: Array, d: Array) -> Array:
    """rho_ij = (v_i - v_j) . (p_j - p_i) / d for rows rel_p = p_j - p_i, rel_v = v_j - v_i.

    rho > 0: the pair is closing; rho < 0: opening. Symmetric in i and j.
    """
    return np.add.reduce((-rel_v) * rel_p, axis=-1) / d


def w_ca(d: Array | float, law: LawParams) -> Array:
    """Eq. (9): 1 + cos(pi (d - 2 r_out + r_bar) / (2 (r_bar - r_out))); 1 at r_out, 0 at r_bar."""
    return 1.0 + np.cos(_PI * (d - 2.0 * law.r_out + law.r_bar) / (2.0 * (law.r_bar - law.r_out)))


def w_cp(d: Array | float, law: LawParams) -> Array:
    """Eq. (13): 1 + cos(pi (d - 2 R_in + R_t) / (2 (R_t - R_in))); 0 at R_t, 1 at R_in."""
    return 1.0 + np.cos(_PI * (d - 2.0 * law.R_in + law.R_t) / (2.0 * (law.R_t - law.R_in)))


def ca_magnitude(d: Array, rho: Array, law: LawParams) -> Array:
    """|f_ca| per pair (eqs. 7-9, as the force of PAPER-NOTES), >= 0, repulsive.

    delta_ca (1 - exp(-rho)) / (max(d - 2r, 0) + mu)^2   if rho > 0 and d <= r_out
    w_ca(d) * (same)                                      if rho > 0 and r_out < d <= r_bar
    0                                                     otherwise
    With chattering_free off the band r_out < d <= r_bar is 0 (a hard cut-off at r_out).
    """
    out = np.zeros_like(d)
    active = (rho > 0.0) & (d <= law.r_bar)
    if not active.any():
        return out
    da = d[active]
    base = law.delta_ca * (1.0 - np.exp(-rho[active])) / (np.maximum(da - 2.0 * law.r, 0.0) + law.mu) ** 2
    if law.chattering_free:
        weight = np.where(da <= law.r_out, 1.0, w_ca(da, law))
    else:
        weight = np.where(da <= law.r_out, 1.0, 0.0)
    out[active] = weight * base
    return out


def cp_magnitude(d: Array, rho: Array, law: LawParams) -> Array:
    """|f_cp| per neighbour pair (eqs. 11-13, as the force of PAPER-NOTES), >= 0, attractive.

    delta_conn (1 - exp(rho)) / (R_out - d + mu)^2   if rho < 0 and R_in <= d < R_out
    w_cp(d) * (same)                                  if rho < 0 and R_t <= d < R_in
    0                                                 otherwise
    With chattering_free off the band R_t <= d < R_in is 0 (a hard cut-off at R_in).
    """
    out = np.zeros_like(d)
    active = (rho < 0.0) & (d >= law.R_t) & (d < law.R_out)
    if not active.any():
        return out
    da = d[active]
    base = law.delta_conn * (1.0 - np.exp(rho[active])) / (law.R_out - da + law.mu) ** 2
    if law.chattering_free:
        weight = np.where(da >= law.R_in, 1.0, w_cp(da, law))
    else:
        weight = np.where(da >= law.R_in, 1.0, 0.0)
    out[active] = weight * base
    return out


def collision_avoidance(rel_p: Array, rel_v: Array, law: LawParams) -> Array:
    """Eq. (10): u_ca_i = sum_j f_ca_ij (p_i - p_j) / d over the sensed agents (rows).

    Rows are p_j - p_i and v_j - v_i. A coincident pair (d = 0) has no direction and is skipped.
    """
    u = np.zeros(rel_p.shape[-1])
    if rel_p.shape[0] == 0:
        return u
    d = _norms(rel_p)
    near = (d <= law.r_bar) & (d > 0.0)
    if not near.any():
        return u
    rel_p, rel_v, d = rel_p[near], rel_v[near], d[near]
    f = ca_magnitude(d, approach_speed(rel_p, rel_v, d), law)
    for k in np.flatnonzero(f):
        u = u + f[k] * (-rel_p[k]) / d[k]
    return u


def connectivity_preservation(rel_p: Array, rel_v: Array, law: LawParams) -> Array:
    """Eq. (14): u_cp_i = sum_j f_cp_ij (p_j - p_i) / d over the live graph neighbours (rows).

    Rows are p_j - p_i and v_j - v_i as the neighbours sent them.
    """
    u = np.zeros(rel_p.shape[-1])
    if rel_p.shape[0] == 0:
        return u
    d = _norms(rel_p)
    band = (d >= law.R_t) & (d < law.R_out)
    if not band.any():
        return u
    rel_p, rel_v, d = rel_p[band], rel_v[band], d[band]
    f = cp_magnitude(d, approach_speed(rel_p, rel_v, d), law)
    for k in np.flatnonzero(f):
        u = u + f[k] * rel_p[k] / d[k]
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
    zero = np.zeros_like(u_f)
    u_ca = collision_avoidance(inp.sensed_rel_p, inp.sensed_rel_v, law) if law.ca else zero
    if law.cp:
        u_cp = connectivity_preservation(inp.nbr_p - inp.p, inp.nbr_v - inp.v, law)
    else:
        u_cp = zero
    u = u_f + u_ca + u_cp
    return FollowerOutput(
        u=u, u_f=u_f, u_ca=u_ca, u_cp=u_cp, p0hat_next=p0hat_next, v0hat_next=v0hat_next
    )
