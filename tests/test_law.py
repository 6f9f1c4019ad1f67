"""Unit tests of the pure law (agent/law.py) against hand-computed values and identities.

The reading of every equation is docs/model.md; the numbers below are written out by hand
from those formulas (with the paper's parameters: r = 1, r_out = 5, r_bar = 6, R_t = 32,
R_in = 35, R_out = 39, delta_ca = delta_conn = 200, mu = 0.1).
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest

from formation.agent.law import (
    FollowerInputs,
    approach_speed,
    ca_magnitude,
    collision_avoidance,
    connectivity_preservation,
    consensus_error,
    cp_magnitude,
    estimator_step,
    follower_step,
    formation_term,
    w_ca,
    w_cp,
)
from formation.contract.scenario import LawParams

pytestmark = pytest.mark.fast

LAW = LawParams(
    dim=2,
    dt=0.01,
    k1=-1.0,
    k2=-0.3,
    k3=0.0,
    eps1=2.0,
    eps2=2.0,
    ca=True,
    cp=True,
    chattering_free=True,
    k3_deadband=0.0,
    r=1.0,
    r_out=5.0,
    r_bar=6.0,
    R_t=32.0,
    R_in=35.0,
    R_out=39.0,
    delta_ca=200.0,
    delta_conn=200.0,
    mu=0.1,
)
HARD = dataclasses.replace(LAW, chattering_free=False)


def law(**changes: object) -> LawParams:
    return dataclasses.replace(LAW, **changes)


def a(*x: float) -> np.ndarray:
    return np.array(x, dtype=np.float64)


def ca1(d: float, rho: float, params: LawParams = LAW) -> float:
    return ca_magnitude(d, rho, params)


def cp1(d: float, rho: float, params: LawParams = LAW) -> float:
    return cp_magnitude(d, rho, params)


# The forces written out by hand (docs/model.md), for comparison.
def ca_hand(d: float, rho: float) -> float:
    if rho <= 0 or d > 6.0:
        return 0.0
    base = 200.0 * (1.0 - math.exp(-rho)) / (max(d - 2.0, 0.0) + 0.1) ** 2
    if d <= 5.0:
        return base
    return (1.0 + math.cos(math.pi * (d - 10.0 + 6.0) / 2.0)) * base


def cp_hand(d: float, rho: float) -> float:
    if rho >= 0 or d < 32.0 or d >= 39.0:
        return 0.0
    base = 200.0 * (1.0 - math.exp(rho)) / (39.0 - d + 0.1) ** 2
    if d >= 35.0:
        return base
    return (1.0 + math.cos(math.pi * (d - 70.0 + 32.0) / (2.0 * (32.0 - 35.0)))) * base


# --------------------------------------------------------------------------------------------
# Identities of the chattering-free factors (eqs. 9, 13)
# --------------------------------------------------------------------------------------------


def test_chattering_free_factor_identities() -> None:
    assert float(w_ca(5.0, LAW)) == pytest.approx(1.0, abs=1e-15), "w_ca(r_out) must be 1"
    assert float(w_ca(6.0, LAW)) == pytest.approx(0.0, abs=1e-15), "w_ca(r_bar) must be 0"
    assert float(w_cp(32.0, LAW)) == pytest.approx(0.0, abs=1e-15), "w_cp(R_t) must be 0"
    assert float(w_cp(35.0, LAW)) == pytest.approx(1.0, abs=1e-15), "w_cp(R_in) must be 1"
    # mid-band values by hand: w_ca(5.5) = 1 + cos(3 pi / 4), w_cp(33) = 1 + cos(5 pi / 6)
    assert float(w_ca(5.5, LAW)) == pytest.approx(1.0 - math.sqrt(2.0) / 2.0, rel=1e-14)
    assert float(w_cp(33.0, LAW)) == pytest.approx(1.0 - math.sqrt(3.0) / 2.0, rel=1e-14)
    # monotone over the bands: w_ca falls from 1 to 0, w_cp rises from 0 to 1
    d = np.linspace(5.0, 6.0, 101)
    assert np.all(np.diff([w_ca(x, LAW) for x in d]) < 0)
    d = np.linspace(32.0, 35.0, 101)
    assert np.all(np.diff([w_cp(x, LAW) for x in d]) > 0)


# --------------------------------------------------------------------------------------------
# Relative approach speed
# --------------------------------------------------------------------------------------------


def test_rho_hand_values_and_sign() -> None:
    # i at [0, 0] moving +x at 1, j at [4, 0] moving -x at 1: closing at 2
    rel_p, rel_v = [4.0, 0.0], [-1.0 - 1.0, 0.0]
    rho = approach_speed(rel_p, rel_v, 4.0)
    assert rho == 2.0, f"head-on closing pair: rho = {rho}, expected 2"
    # the same pair moving apart
    rho = approach_speed(rel_p, [-x for x in rel_v], 4.0)
    assert rho == -2.0, f"opening pair: rho = {rho}, expected -2"
    # moving side by side (perpendicular to the line of sight): rho = 0
    rho = approach_speed(rel_p, [0.0, 0.0], 4.0)
    assert rho == 0.0
    # j chasing i from behind, faster: closing at 0.5
    rho = approach_speed([-3.0, 0.0], [1.5 - 1.0, 0.0], 3.0)
    assert rho == pytest.approx(0.5, abs=1e-15), f"chasing pair: rho = {rho}"


def test_rho_is_the_papers_form_and_symmetric() -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        pi, pj, vi, vj = rng.normal(size=(4, 3)) * 3.0
        d = np.linalg.norm(pj - pi)
        rho_ij = approach_speed((pj - pi).tolist(), (vj - vi).tolist(), float(d))
        rho_ji = approach_speed((pi - pj).tolist(), (vi - vj).tolist(), float(d))
        # ||v_i|| cos(theta_ij) + ||v_j|| cos(theta_ji), theta_ij between v_i and p_j - p_i
        u_ij, u_ji = (pj - pi) / d, (pi - pj) / d
        # ||v|| cos(angle(v, u)) = v . u for a unit vector u
        paper = vi @ u_ij + vj @ u_ji
        assert rho_ij == rho_ji, f"rho not symmetric: {rho_ij} vs {rho_ji}"
        assert rho_ij == pytest.approx(paper, rel=1e-12, abs=1e-12)


# --------------------------------------------------------------------------------------------
# Force magnitudes (eqs. 7-9, 11-13): hand values, bands, continuity
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "d, rho",
    [
        (4.0, 1.0),
        (5.0, 0.3),
        (5.5, 0.5),
        (5.9, 2.0),
        (3.0, 0.01),
        (2.5, 4.0),
        (1.5, 1.0),
        (2.0, 1.0),
    ],
)
def test_ca_magnitude_hand_values(d: float, rho: float) -> None:
    assert ca1(d, rho) == pytest.approx(ca_hand(d, rho), rel=1e-13)
    assert ca1(d, rho) > 0.0


def test_ca_magnitude_spot_values() -> None:
    # d = 4: 200 (1 - e^-1) / 2.1^2 = 28.6676...
    assert ca1(4.0, 1.0) == pytest.approx(200.0 * (1 - math.exp(-1)) / 4.41, rel=1e-14)
    assert ca1(4.0, 1.0) == pytest.approx(28.667598, rel=1e-6)
    # inside the collision radius the denominator is mu^2: 200 (1 - e^-1) / 0.01
    assert ca1(1.5, 1.0) == pytest.approx(20000.0 * (1 - math.exp(-1)), rel=1e-14)
    # mid-band: (1 - sqrt2/2) * 200 (1 - e^-0.5) / 3.6^2
    want = (1 - math.sqrt(2) / 2) * 200.0 * (1 - math.exp(-0.5)) / 3.6**2
    assert ca1(5.5, 0.5) == pytest.approx(want, rel=1e-13)


@pytest.mark.parametrize(
    "d, rho",
    [(36.0, -1.0), (35.0, -0.2), (38.9, -0.05), (33.0, -0.5), (32.5, -3.0), (34.99, -1.0)],
)
def test_cp_magnitude_hand_values(d: float, rho: float) -> None:
    assert cp1(d, rho) == pytest.approx(cp_hand(d, rho), rel=1e-13)
    assert cp1(d, rho) > 0.0


def test_cp_magnitude_spot_values() -> None:
    # d = 36: 200 (1 - e^-1) / 3.1^2 = 13.1555...
    assert cp1(36.0, -1.0) == pytest.approx(200.0 * (1 - math.exp(-1)) / 9.61, rel=1e-14)
    assert cp1(36.0, -1.0) == pytest.approx(13.155474, rel=1e-6)
    want = (1 - math.sqrt(3) / 2) * 200.0 * (1 - math.exp(-0.5)) / 6.1**2
    assert cp1(33.0, -0.5) == pytest.approx(want, rel=1e-13)


@pytest.mark.parametrize("params", [LAW, HARD], ids=["chattering-free", "hard-cut-off"])
def test_ca_zero_outside_its_band(params: LawParams) -> None:
    # beyond r_bar, whatever rho
    for d in (6.0 + 1e-12, 6.5, 10.0, 100.0):
        assert ca1(d, 3.0, params) == 0.0, f"CA at d = {d} must be 0"
    # an opening or a steady pair, however close
    for d in (0.5, 2.0, 3.0, 4.99, 5.5):
        for rho in (0.0, -1e-9, -1.0, -50.0):
            assert ca1(d, rho, params) == 0.0, f"CA at d = {d}, rho = {rho} must be 0"
    # at r_bar exactly the weight is 0 (cos(pi) = -1)
    assert ca1(6.0, 3.0, params) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("params", [LAW, HARD], ids=["chattering-free", "hard-cut-off"])
def test_cp_zero_outside_its_band(params: LawParams) -> None:
    for d in (0.5, 10.0, 31.0, 32.0 - 1e-12, 39.0, 39.5, 100.0):
        assert cp1(d, -3.0, params) == 0.0, f"CP at d = {d} must be 0"
    for d in (32.5, 34.0, 36.0, 38.99):
        for rho in (0.0, 1e-9, 1.0, 50.0):
            assert cp1(d, rho, params) == 0.0, f"CP at d = {d}, rho = {rho} must be 0"
    # at R_t exactly the weight is 0
    assert cp1(32.0, -3.0, params) == pytest.approx(0.0, abs=1e-12)


H = 1e-9


@pytest.mark.parametrize("rho", [0.05, 1.0, 5.0])
def test_ca_continuous_at_r_out_and_r_bar(rho: float) -> None:
    for edge in (5.0, 6.0):
        lo, hi = ca1(edge - H, rho), ca1(edge + H, rho)
        assert abs(hi - lo) < 1e-6, f"CA jumps at d = {edge}: {lo} -> {hi}"
    # and continuous in rho at rho = 0 (1 - exp(-rho) -> 0)
    for d in (3.0, 5.0, 5.5):
        assert abs(ca1(d, 1e-12) - ca1(d, -1e-12)) < 1e-8


@pytest.mark.parametrize("rho", [-0.05, -1.0, -5.0])
def test_cp_continuous_at_R_t_and_R_in(rho: float) -> None:
    for edge in (32.0, 35.0):
        lo, hi = cp1(edge - H, rho), cp1(edge + H, rho)
        assert abs(hi - lo) < 1e-6, f"CP jumps at d = {edge}: {lo} -> {hi}"
    for d in (33.0, 36.0):
        assert abs(cp1(d, 1e-12) - cp1(d, -1e-12)) < 1e-8


def test_hard_cut_off_is_discontinuous() -> None:
    """chattering_free = false: CA cut at r_out, CP cut at R_in; the jump is the full force."""
    jump_ca = ca1(5.0, 1.0, HARD) - ca1(5.0 + H, 1.0, HARD)
    assert jump_ca == pytest.approx(200 * (1 - math.exp(-1)) / 3.1**2, rel=1e-6), jump_ca
    assert ca1(5.5, 1.0, HARD) == 0.0
    jump_cp = cp1(35.0, -1.0, HARD) - cp1(35.0 - H, -1.0, HARD)
    assert jump_cp == pytest.approx(200 * (1 - math.exp(-1)) / 4.1**2, rel=1e-6), jump_cp
    assert cp1(33.0, -1.0, HARD) == 0.0


def test_magnitudes_batch_twin_is_bit_equal() -> None:
    """The batch law's array forms (agent/law_batch.py) give the law's bits, pair by pair,
    over every band and both switches, for random and edge values."""
    from formation.agent.law_batch import approach_speeds, ca_magnitudes, cp_magnitudes

    rng = np.random.default_rng(3)
    d_ca = np.concatenate([rng.uniform(0.0, 7.0, 4000), a(1.5, 2.0, 5.0, 6.0, 7.0)])
    d_cp = np.concatenate([rng.uniform(30.0, 40.0, 4000), a(32.0, 35.0, 39.0)])
    rho = rng.normal(0.0, 3.0, d_ca.shape[0])
    rho[::7] = 0.0
    for params in (LAW, HARD):
        got = ca_magnitudes(d_ca, rho, params)
        want = [ca_magnitude(float(x), float(r), params) for x, r in zip(d_ca, rho, strict=False)]
        assert got.tobytes() == np.array(want).tobytes()
        rho_cp = rho[: d_cp.shape[0]]
        got = cp_magnitudes(d_cp, rho_cp, params)
        want = [
            cp_magnitude(float(x), float(r), params) for x, r in zip(d_cp, rho_cp, strict=False)
        ]
        assert got.tobytes() == np.array(want).tobytes()
    for m in (2, 3):
        rp, rv = rng.normal(size=(2, 500, m)) * 5.0
        d = np.sqrt(np.add.reduce(rp * rp, axis=-1))
        got = approach_speeds(rp, rv, d)
        want = [
            approach_speed(x.tolist(), y.tolist(), float(z))
            for x, y, z in zip(rp, rv, d, strict=False)
        ]
        assert got.tobytes() == np.array(want).tobytes()
    # and the hand values
    for x, r in zip(
        a(1.5, 3.0, 4.9, 5.0, 5.2, 5.8, 6.0, 7.0),
        a(1.0, -1.0, 0.3, 0.2, 2.0, 0.1, 1.0, 1.0),
        strict=False,
    ):
        assert ca_magnitude(float(x), float(r), LAW) == pytest.approx(
            ca_hand(x, r), rel=1e-13, abs=1e-300
        )


# --------------------------------------------------------------------------------------------
# Force vectors (eqs. 10, 14): direction, antisymmetry, neighbours
# --------------------------------------------------------------------------------------------


def _ca(
    pi: np.ndarray, vi: np.ndarray, pj: np.ndarray, vj: np.ndarray, params: LawParams = LAW
) -> np.ndarray:
    return np.array(collision_avoidance([(pj - pi).tolist()], [(vj - vi).tolist()], params))


def _cp(
    pi: np.ndarray, vi: np.ndarray, pj: np.ndarray, vj: np.ndarray, params: LawParams = LAW
) -> np.ndarray:
    return np.array(connectivity_preservation([(pj - pi).tolist()], [(vj - vi).tolist()], params))


def test_ca_pushes_apart_hand_value() -> None:
    # i at origin moving +x at 0.5, j at [4, 0] moving -x at 0.5: rho = 1, d = 4
    u = _ca(a(0.0, 0.0), a(0.5, 0.0), a(4.0, 0.0), a(-0.5, 0.0))
    f = 200 * (1 - math.exp(-1)) / 4.41
    np.testing.assert_allclose(u, [-f, 0.0], rtol=1e-14)
    # along (p_i - p_j)/d in 3-D
    pi, pj = a(1.0, 1.0, 1.0), a(3.0, 2.0, -1.0)  # d = 3
    vi, vj = a(1.0, 0.0, 0.0), a(0.0, 0.0, 0.0)  # rho = (vi - vj).(pj - pi)/d = 2/3
    u = _ca(pi, vi, pj, vj, law(dim=3))
    f = 200 * (1 - math.exp(-2 / 3)) / 1.1**2
    np.testing.assert_allclose(u, f * (pi - pj) / 3.0, rtol=1e-13)
    assert u @ (pi - pj) > 0, "CA must push i away from j"


def test_cp_pulls_together_hand_value() -> None:
    # j at [36, 0] moving away at 1 from i at rest: rho = -1, d = 36
    u = _cp(a(0.0, 0.0), a(0.0, 0.0), a(36.0, 0.0), a(1.0, 0.0))
    f = 200 * (1 - math.exp(-1)) / 3.1**2
    np.testing.assert_allclose(u, [f, 0.0], rtol=1e-14)
    pi, pj = a(0.0, 0.0, 0.0), a(20.0, 20.0, 10.0)  # d = 30 < R_t: nothing
    assert not _cp(pi, a(0, 0, 0), pj, a(5, 5, 5), law(dim=3)).any()
    pj = a(24.0, 24.0, 12.0)  # d = 36
    u = _cp(pi, a(0.0, 0.0, 0.0), pj, a(2.0, 2.0, 1.0), law(dim=3))  # rho = -3
    assert u @ (pj - pi) > 0, "CP must pull i towards j"
    np.testing.assert_allclose(u / np.linalg.norm(u), (pj - pi) / 36.0, rtol=1e-13)


def test_pairwise_forces_antisymmetric() -> None:
    """What i feels from j is exactly minus what j feels from i (CA and CP, 2-D and 3-D)."""
    rng = np.random.default_rng(7)
    seen_ca = seen_cp = 0
    for dim in (2, 3):
        params = law(dim=dim)
        for _ in range(300):
            pi = rng.normal(size=dim) * 4.0
            vi, vj = rng.normal(size=(2, dim)) * 3.0
            direction = rng.normal(size=dim)
            direction /= np.linalg.norm(direction)
            for dist in (rng.uniform(0.5, 6.5), rng.uniform(31.0, 39.5)):
                pj = pi + dist * direction
                ca_i, ca_j = _ca(pi, vi, pj, vj, params), _ca(pj, vj, pi, vi, params)
                cp_i, cp_j = _cp(pi, vi, pj, vj, params), _cp(pj, vj, pi, vi, params)
                np.testing.assert_array_equal(ca_i, -ca_j)
                np.testing.assert_array_equal(cp_i, -cp_j)
                seen_ca += bool(ca_i.any())
                seen_cp += bool(cp_i.any())
    assert seen_ca > 50 and seen_cp > 50, f"too few active pairs tested: {seen_ca}, {seen_cp}"


def test_ca_sums_over_every_sensed_agent_and_skips_coincident() -> None:
    pi, vi = a(0.0, 0.0), a(0.0, 0.0)
    others = [(a(4.0, 0.0), a(-1.0, 0.0)), (a(0.0, -5.5), a(0.0, 2.0)), (a(0.0, 8.0), a(0.0, -9.0))]
    rel_p = np.array([p - pi for p, _ in others])
    rel_v = np.array([v - vi for _, v in others])
    u = np.array(collision_avoidance(rel_p.tolist(), rel_v.tolist(), LAW))
    parts = sum(_ca(pi, vi, p, v) for p, v in others)
    np.testing.assert_allclose(u, parts, rtol=1e-14)
    want = a(-ca_hand(4.0, 1.0), ca_hand(5.5, 2.0))  # the third is beyond r_bar
    np.testing.assert_allclose(u, want, rtol=1e-13)
    # a coincident agent (d = 0) has no direction: skipped, no NaN, not even a 0/0 warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        u0 = collision_avoidance(
            np.vstack([rel_p, [0.0, 0.0]]).tolist(), np.vstack([rel_v, [1.0, 1.0]]).tolist(), LAW
        )
    assert np.all(np.isfinite(u0))
    np.testing.assert_array_equal(u0, u)
    # nobody sensed
    assert collision_avoidance([], [], LAW) == [0.0, 0.0]


# --------------------------------------------------------------------------------------------
# Estimator (eq. 4)
# --------------------------------------------------------------------------------------------


def test_consensus_error_hand_values() -> None:
    own = a(1.0, 2.0)
    nbrs = np.array([[0.0, 0.0], [3.0, -1.0]])
    np.testing.assert_array_equal(consensus_error(own, nbrs, None), [1.0 + -2.0, 2.0 + 3.0])
    np.testing.assert_array_equal(consensus_error(own, nbrs, a(1.0, 5.0)), [-1.0, 2.0])
    np.testing.assert_array_equal(consensus_error(own, np.zeros((0, 2)), a(0.5, 2.0)), [0.5, 0.0])
    np.testing.assert_array_equal(consensus_error(own, np.zeros((0, 2)), None), [0.0, 0.0])


def test_estimator_step_hand_values() -> None:
    # leader only: p0hat - p0 = [-1, 1] -> sign [-1, 1]; v0hat - v0 = [0, -1] -> sign [0, -1]
    p, v = estimator_step(
        a(0.0, 0.0),
        a(1.0, 0.0),
        np.zeros((0, 2)),
        np.zeros((0, 2)),
        a(1.0, -1.0),
        a(1.0, 1.0),
        2.0,
        3.0,
        0.01,
    )
    np.testing.assert_allclose(p, [0.01 * (1.0 + 2.0), 0.01 * (0.0 - 2.0)], rtol=1e-15)
    np.testing.assert_allclose(v, [1.0, 0.0 + 0.01 * 3.0], rtol=1e-15)
    # sign(0) = 0: an estimate already equal to its neighbours' does not move
    p, v = estimator_step(
        a(2.0, 2.0),
        a(0.0, 0.0),
        np.array([[2.0, 2.0]]),
        np.array([[0.0, 0.0]]),
        None,
        None,
        2.0,
        2.0,
        0.01,
    )
    np.testing.assert_array_equal(p, [2.0, 2.0])
    np.testing.assert_array_equal(v, [0.0, 0.0])


def _path_estimators(dt: float, n: int = 4, T: float = 20.0, eps: float = 2.0):
    """Estimators of n followers on a path 1-2-...-n, the leader heard by follower 1 only.

    The leader moves at constant velocity; every estimate starts at 0. Returns per tick the
    largest |p0hat - p0| and |v0hat - v0| over followers and components.
    """
    ticks = round(T / dt)
    p0, v0 = a(3.0, -1.0), a(1.0, -0.5)
    ph, vh = np.zeros((n, 2)), np.zeros((n, 2))
    nbrs = [[j for j in (i - 1, i + 1) if 0 <= j < n] for i in range(n)]
    err_p, err_v = np.empty(ticks + 1), np.empty(ticks + 1)
    for k in range(ticks + 1):
        err_p[k] = np.abs(ph - p0).max()
        err_v[k] = np.abs(vh - v0).max()
        if k == ticks:
            break
        ph_next, vh_next = np.empty_like(ph), np.empty_like(vh)
        for i in range(n):
            ph_next[i], vh_next[i] = estimator_step(
                ph[i],
                vh[i],
                ph[nbrs[i]],
                vh[nbrs[i]],
                p0 if i == 0 else None,
                v0 if i == 0 else None,
                eps,
                eps,
                dt,
            )
        ph, vh = ph_next, vh_next
        p0 = p0 + dt * v0
    return err_p, err_v


def test_estimator_converges_in_finite_time_on_a_path() -> None:
    """Every follower's estimates reach the leader's state, up to an O(dt) band, in finite time."""
    tails = {}
    for dt in (0.01, 0.005):
        err_p, err_v = _path_estimators(dt)
        band_p, band_v = 16 * 2.0 * dt, 8 * 2.0 * dt  # multiples of eps * dt
        out_p = np.flatnonzero(err_p > band_p)
        out_v = np.flatnonzero(err_v > band_v)
        t_p = (out_p[-1] + 1) * dt if out_p.size else 0.0
        t_v = (out_v[-1] + 1) * dt if out_v.size else 0.0
        assert err_p[0] == pytest.approx(3.0) and err_v[0] == pytest.approx(1.0)
        assert t_p < 5.0, f"dt {dt}: p0hat left the band {band_p} until t = {t_p:.2f} s"
        assert t_v < 5.0, f"dt {dt}: v0hat left the band {band_v} until t = {t_v:.2f} s"
        tails[dt] = (err_p[len(err_p) // 2 :].max(), err_v[len(err_v) // 2 :].max())
    # the residual band is O(dt): halving dt (about) halves it
    ratio_p = tails[0.005][0] / tails[0.01][0]
    ratio_v = tails[0.005][1] / tails[0.01][1]
    assert ratio_p < 0.65 and ratio_v < 0.65, (
        f"band ratios dt/2 vs dt: p {ratio_p}, v {ratio_v}; {tails}"
    )


# --------------------------------------------------------------------------------------------
# Formation term (eqs. 5, 6) and the whole step (eq. 15)
# --------------------------------------------------------------------------------------------


def _inputs(**changes: object) -> FollowerInputs:
    base = {
        "p": a(1.0, 2.0),
        "v": a(0.5, 0.0),
        "p0hat": a(0.0, 0.0),
        "v0hat": a(0.1, 0.1),
        "tau_p": a(-1.0, 0.0),
        "tau_v": a(0.0, 0.2),
        "dtau_v": a(0.3, -0.3),
        "nbr_ids": (2,),
        "nbr_p": np.array([[4.0, 1.0]]),
        "nbr_v": np.array([[0.0, 0.0]]),
        "nbr_p0hat": np.array([[0.2, 0.0]]),
        "nbr_v0hat": np.array([[0.0, 0.1]]),
        "nbr_tau_p": np.array([[2.0, 0.0]]),
        "nbr_tau_v": np.array([[0.0, 0.0]]),
        "leader_p0": None,
        "leader_v0": None,
        "sensed_rel_p": np.zeros((0, 2)),
        "sensed_rel_v": np.zeros((0, 2)),
    }
    base.update(changes)
    return FollowerInputs(**base)  # type: ignore[arg-type]


def test_formation_term_hand_values() -> None:
    # eh_p = [2, 2], eh_v = [0.4, -0.3]; xi_p = [0, 1] + eh_p = [2, 3]; xi_v = [0.5, -0.2] + eh_v
    # u = -xi_p - 0.3 xi_v - k3 sign(eh_v) + dtau_v
    inp = _inputs()
    np.testing.assert_allclose(formation_term(inp, law(k3=0.0)), [-1.97, -3.15], rtol=1e-14)
    np.testing.assert_allclose(formation_term(inp, law(k3=5.0)), [-6.97, 1.85], rtol=1e-14)
    # Remark 2 deadband: ||eh_v|| = 0.5; the k3 term is dropped below the deadband only
    np.testing.assert_allclose(
        formation_term(inp, law(k3=5.0, k3_deadband=0.6)), [-1.97, -3.15], rtol=1e-14
    )
    np.testing.assert_allclose(
        formation_term(inp, law(k3=5.0, k3_deadband=0.4)), [-6.97, 1.85], rtol=1e-14
    )
    # no neighbour over a live link: xi = eh
    alone = _inputs(
        nbr_ids=(),
        nbr_p=np.zeros((0, 2)),
        nbr_v=np.zeros((0, 2)),
        nbr_p0hat=np.zeros((0, 2)),
        nbr_v0hat=np.zeros((0, 2)),
        nbr_tau_p=np.zeros((0, 2)),
        nbr_tau_v=np.zeros((0, 2)),
    )
    np.testing.assert_allclose(
        formation_term(alone, LAW), [-2 - 0.12 + 0.3, -2 + 0.09 - 0.3], rtol=1e-14
    )


def test_formation_term_zero_in_formation() -> None:
    """At the desired formation with exact estimates (and tau_v constant), u_f = 0."""
    # (values exact in binary, so eh = 0 exactly and sign(eh) = 0)
    inp = _inputs(
        p=a(-1.0, 0.0) + a(5.0, 5.0),
        v=a(0.0, 0.5) + a(1.0, 1.0),
        tau_v=a(0.0, 0.5),
        p0hat=a(5.0, 5.0),
        v0hat=a(1.0, 1.0),
        dtau_v=a(0.0, 0.0),
        nbr_p=np.array([[7.0, 5.0]]),
        nbr_v=np.array([[1.0, 1.0]]),
    )
    np.testing.assert_allclose(formation_term(inp, law(k3=5.0)), [0.0, 0.0], atol=1e-15)


def test_follower_step_sums_the_terms_and_honours_switches() -> None:
    # a neighbour at d = 36 opening (CP active) and a sensed agent at d = 4 closing (CA active)
    inp = _inputs(
        p=a(0.0, 0.0),
        v=a(0.0, 0.0),
        nbr_p=np.array([[36.0, 0.0]]),
        nbr_v=np.array([[1.0, 0.0]]),
        sensed_rel_p=np.array([[0.0, 4.0]]),
        sensed_rel_v=np.array([[0.0, -1.0]]),
        leader_p0=a(0.5, 0.5),
        leader_v0=a(0.0, 0.0),
    )
    out = follower_step(inp, LAW)
    np.testing.assert_array_equal(out.u_f, formation_term(inp, LAW))
    np.testing.assert_allclose(out.u_ca, [0.0, -ca_hand(4.0, 1.0)], rtol=1e-14)
    np.testing.assert_allclose(out.u_cp, [cp_hand(36.0, -1.0), 0.0], rtol=1e-14)
    np.testing.assert_array_equal(
        out.u, np.array(out.u_f) + np.array(out.u_ca) + np.array(out.u_cp)
    )
    p_next, v_next = estimator_step(
        inp.p0hat,
        inp.v0hat,
        inp.nbr_p0hat,
        inp.nbr_v0hat,
        inp.leader_p0,
        inp.leader_v0,
        2.0,
        2.0,
        0.01,
    )
    np.testing.assert_array_equal(out.p0hat_next, p_next)
    np.testing.assert_array_equal(out.v0hat_next, v_next)
    off = follower_step(inp, law(ca=False, cp=False))
    assert not any(off.u_ca) and not any(off.u_cp)
    np.testing.assert_array_equal(off.u, out.u_f)
    # the same inputs give the same bits
    again = follower_step(inp, LAW)
    np.testing.assert_array_equal(again.u, out.u)
