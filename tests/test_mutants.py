"""Tests written to kill the mutants that survived the fast tests (docs/testing.md).

Each test checks a behaviour the rest of the suite left open, against values written out by hand
or recounted from a definition, never against the code under test. They are fast and
in-process, so the mutation runs can use them.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from typing import Any

import numpy as np
import pytest

from formation.agent.core import AgentCore
from formation.agent.law import (
    FollowerInputs,
    ca_magnitude,
    collision_avoidance,
    connectivity_preservation,
    consensus_error,
    cp_magnitude,
    formation_term,
    sign,
    w_ca,
    w_cp,
)
from formation.analysis.metrics import (
    METRIC_KEYS,
    compute_metrics,
    max_control_jump,
    pair_metrics,
    tracking_errors,
)
from formation.contract.faults import first_tick
from formation.contract.messages.lockstep import Inbox
from formation.contract.radio import RANGE, UP
from formation.contract.scenario import load_scenario, scenario_from_dict
from formation.contract.trajectory import Trajectory
from formation.orchestrator import simulate
from formation.world.faults import FaultModel
from formation.world.links import LinkModel
from tests.test_cli_simulate import (
    FAULTY_FAULTS,
    FAULTY_SET,
    assert_same_figures,
    ex2_tau_p,
    ex2_tau_v,
    faulty_expected,
    reconvergence,
    recount,
)
from tests.test_law import LAW

pytestmark = pytest.mark.fast

E1 = 1.0 - math.exp(-1.0)  # 1 - e^-1, the (1 - exp(-rho)) factor at rho = 1


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


# --------------------------------------------------------------------------------------------
# agent/law.py
# --------------------------------------------------------------------------------------------


def test_sign_is_numpys_sign_bit_for_bit() -> None:
    """sign(+-0) = +0 and sign(NaN) = NaN, as numpy's (the batch twin uses np.sign; a -0.0 would
    change the bits of the estimator's step)."""
    for x in (0.0, -0.0, 1.5, -2.0, 5e-324, -5e-324, math.inf, -math.inf):
        assert _bits(sign(x)) == _bits(float(np.sign(x))), x
    assert _bits(sign(-0.0)) == _bits(0.0)
    assert math.isnan(sign(math.nan))


def fast_metrics(traj: Trajectory, scenario: Any, events: Any = (), chunk: int = 512) -> Any:
    """compute_metrics by the cell search (what the N > 64 path runs), in chunks of ``chunk``."""
    return compute_metrics(traj, scenario, events, chunk=chunk, pair_search="cells")


def test_ca_magnitude_with_another_agent_radius() -> None:
    """r = 0.5 and r = 2 (the other tests all have r = 1, where 2r = 2/r): the gap is d - 2r."""
    small = dataclasses.replace(LAW, r=0.5)
    assert ca_magnitude(3.0, 1.0, small) == pytest.approx(
        200 * E1 / (3.0 - 1.0 + 0.1) ** 2, rel=1e-14
    )
    big = dataclasses.replace(LAW, r=2.0, r_out=5.0)
    assert ca_magnitude(4.5, 1.0, big) == pytest.approx(
        200 * E1 / (4.5 - 4.0 + 0.1) ** 2, rel=1e-14
    )
    assert ca_magnitude(3.5, 1.0, big) == pytest.approx(200 * E1 / 0.1**2, rel=1e-14)  # inside 2r


def test_band_weights_over_a_band_wider_than_one() -> None:
    """w_ca over r_out = 5 .. r_bar = 7 and w_cp over R_t = 30 .. R_in = 35 (the others: width 1
    and 3): w_ca(6) = 1 + cos(3 pi / 4), w_cp(32.5) = 1 + cos(3 pi / 4), both 1 - sqrt(2)/2."""
    wide = dataclasses.replace(LAW, r_bar=7.0, R_t=30.0)
    assert w_ca(6.0, wide) == pytest.approx(1 - math.sqrt(2) / 2, rel=1e-14)
    assert w_ca(5.0, wide) == pytest.approx(1.0, rel=1e-15) and w_ca(7.0, wide) == pytest.approx(
        0.0, abs=1e-15
    )
    assert w_cp(32.5, wide) == pytest.approx(1 - math.sqrt(2) / 2, rel=1e-14)
    assert w_cp(35.0, wide) == pytest.approx(1.0, rel=1e-15) and w_cp(30.0, wide) == pytest.approx(
        0.0, abs=1e-15
    )
    assert ca_magnitude(6.0, 1.0, wide) == pytest.approx(
        (1 - math.sqrt(2) / 2) * 200 * E1 / 4.1**2, rel=1e-13
    )
    want = (1 - math.sqrt(2) / 2) * 200 * E1 / (39 - 32.5 + 0.1) ** 2
    assert cp_magnitude(32.5, -1.0, wide) == pytest.approx(want, rel=1e-13)


def test_ca_acts_on_an_agent_inside_the_collision_radius() -> None:
    """A sensed agent at d = 0.5 (< 2r, and < 1) closing at rho = 1 pushes with delta (1 - e^-1)
    / mu^2 along (p_i - p_j)/d."""
    u = collision_avoidance([[0.0, 0.5]], [[0.0, -1.0]], LAW)
    assert u == pytest.approx([0.0, -200 * E1 / 0.01], rel=1e-14)


def test_ca_skips_far_and_coincident_rows_but_not_the_rows_after_them() -> None:
    """Rows beyond r_bar (a noisy sensed row can be) and coincident ones are skipped one by one;
    the close agent after them still counts."""
    rows_p = [[0.0, 9.0], [0.0, 0.0], [4.0, 0.0]]
    rows_v = [[0.0, -1.0], [1.0, 1.0], [-1.0, 0.0]]
    u = collision_avoidance(rows_p, rows_v, LAW)
    assert u == pytest.approx([-200 * E1 / 2.1**2, 0.0], rel=1e-14)


def test_ca_applies_a_force_of_exactly_one() -> None:
    """delta_ca = 8.82, rho = ln 2, d = 4: f = 8.82 (1 - 1/2) / 2.1^2 = 1 exactly; it is applied."""
    law = dataclasses.replace(LAW, delta_ca=8.82)
    rho = math.log(2.0)
    assert ca_magnitude(4.0, rho, law) == 1.0
    u = collision_avoidance([[4.0, 0.0]], [[-4.0 * rho / 4.0, 0.0]], law)
    assert u == [-1.0, 0.0]


def test_cp_skips_a_neighbour_out_of_its_band_but_not_the_ones_after_it() -> None:
    """Live neighbours at d = 10 (below R_t: no CP), then d = 36 and d = 37 opening at 1: the
    two forces add up (along +x and +y)."""
    u = connectivity_preservation(
        [[10.0, 0.0], [36.0, 0.0], [0.0, 37.0]], [[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]], LAW
    )
    assert u == pytest.approx([200 * E1 / 3.1**2, 200 * E1 / 2.1**2], rel=1e-14)


def test_cp_applies_a_force_of_exactly_one() -> None:
    """delta_conn = 8.82, rho = -ln 2, d = 37: f = 8.82 (1 - 1/2) / 2.1^2 = 1 exactly."""
    law = dataclasses.replace(LAW, delta_conn=8.82)
    rho = -math.log(2.0)
    assert cp_magnitude(37.0, rho, law) == 1.0
    assert connectivity_preservation([[37.0, 0.0]], [[-rho, 0.0]], law) == [1.0, 0.0]


def test_consensus_sums_keep_the_sign_of_zero() -> None:
    """The sums start from -0.0, so a single term keeps its bits (-0.0 too); with no neighbour
    and no leader the result is (own - own_offset) * 0, zeros of that sign."""
    got = consensus_error([-0.0, 0.0], [[0.0, 0.0]], None)
    assert [_bits(x) for x in got] == [_bits(-0.0), _bits(0.0)]
    got = consensus_error([1.0, 3.0], [], None, [], [2.0, 1.0])
    assert [_bits(x) for x in got] == [_bits(-0.0), _bits(0.0)]
    got = consensus_error([-1.0, 3.0], [], None)
    assert [_bits(x) for x in got] == [_bits(-0.0), _bits(0.0)]


def _eh_v_inputs(v: list[float]) -> FollowerInputs:
    z = [0.0, 0.0]
    return FollowerInputs(
        p=z,
        v=v,
        p0hat=z,
        v0hat=z,
        tau_p=z,
        tau_v=z,
        dtau_v=z,
        nbr_ids=(),
        nbr_p=(),
        nbr_v=(),
        nbr_p0hat=(),
        nbr_v0hat=(),
        nbr_tau_p=(),
        nbr_tau_v=(),
        leader_p0=None,
        leader_v0=None,
        sensed_rel_p=(),
        sensed_rel_v=(),
    )


def test_formation_k3_term_with_k3_one_and_at_the_deadband() -> None:
    """u_f = k2 eh_v - k3 sign(eh_v) alone here (eh_p = 0, no neighbour). k3 = 1 acts; with a
    deadband the term is dropped only while ||eh_v|| < deadband: at ||eh_v|| = 5 = deadband it
    acts."""
    inp = _eh_v_inputs([3.0, -4.0])
    assert formation_term(inp, dataclasses.replace(LAW, k3=1.0)) == pytest.approx(
        [-0.9 - 1.0, 1.2 + 1.0]
    )
    at = dataclasses.replace(LAW, k3=2.0, k3_deadband=5.0)
    assert formation_term(inp, at) == pytest.approx([-0.9 - 2.0, 1.2 + 2.0])
    above = dataclasses.replace(LAW, k3=2.0, k3_deadband=math.nextafter(5.0, 6.0))
    assert formation_term(inp, above) == pytest.approx([-0.9, 1.2])


# --------------------------------------------------------------------------------------------
# agent/core.py
# --------------------------------------------------------------------------------------------


def field(r: float) -> dict[str, float]:
    """Example 1's field (docs/scenarios.md) with agent radius r."""
    return {
        "r": r,
        "r_out": 5.0,
        "r_bar": 6.0,
        "R_t": 32.0,
        "R_in": 35.0,
        "R_out": 39.0,
        "delta_ca": 200.0,
        "delta_conn": 200.0,
        "mu": 0.1,
    }


def _chain(tau3_terms: list[dict[str, Any]], tau2_terms: list[dict[str, Any]] | None = None) -> Any:
    """Three followers on a path 1-2-3 (2-D); follower 3's (and 2's) offset may vary in time."""

    def tau(const: list[float], terms: list[dict[str, Any]] | None) -> Any:
        return {"const": const, "terms": terms} if terms else const

    return scenario_from_dict(
        {
            "name": "chain",
            "dim": 2,
            "run": {"dt": 0.01, "T": 1.0},
            "control": {"k1": -1.0, "k2": -0.3, "k3": 0.0},
            "field": field(1.0),
            "topology": {"edges": [[1, 2], [2, 3]], "leader_links": [1]},
            "leader": {"p": [0.0, 0.0], "v": [0.0, 0.0]},
            "followers": [
                {"p": [0.0, 0.0], "tau": [0.0, 0.0]},
                {"p": [10.0, 0.0], "tau": tau([10.0, 0.0], tau2_terms)},
                {"p": [20.0, 0.0], "tau": tau([20.0, 0.0], tau3_terms)},
            ],
        },
        source="<chain>",
    )


def _inbox(k: int, nbrs: list[int], delayed: tuple[tuple[int, int], ...] = ()) -> Inbox:
    rows = [[float(j), 10.0 * (j - 1), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0] for j in nbrs]
    return Inbox(
        k=k, seq=k, p=[0.0, 0.0], v=[0.0, 0.0], nbrs=rows, ca_rows=[], leader=None, delayed=delayed
    )


def test_core_refuses_a_follower_id_outside_the_run() -> None:
    sc = _chain([])
    for fid in (0, 4):
        with pytest.raises(ValueError, match=rf"follower id {fid} is not in 1\.\.3"):
            AgentCore(sc, fid)


def test_core_steps_only_the_next_tick_and_a_rejoiner_takes_its_first() -> None:
    sc = _chain([])
    core = AgentCore(sc, 2)
    with pytest.raises(ValueError, match=r"follower 2: got tick 3, expected 0"):
        core.step(_inbox(3, [1, 3]))
    core.step(_inbox(0, [1, 3]))
    assert core.tick == 1
    late = AgentCore(sc, 2, start_tick=None)
    late.step(_inbox(37, [1, 3]))
    assert late.tick == 38
    with pytest.raises(ValueError, match=r"got tick 37, expected 38"):
        late.step(_inbox(37, [1, 3]))


def test_core_own_time_varying_offset_among_constant_neighbours() -> None:
    """Follower 3's offset varies, its neighbour 2's does not: tau_3(t) at every tick, not
    tau_3(0)."""
    sc = _chain([{"amp": [1.5, -0.5], "omega": 2.0, "phase": 0.25}])
    core = AgentCore(sc, 3)
    for k in (0, 1, 40):
        t = k * 0.01
        s, c = math.sin(2.0 * t + 0.25), math.cos(2.0 * t + 0.25)
        inp = core.inputs(_inbox(k, [2]))
        assert list(inp.tau_p) == pytest.approx([20.0 + 1.5 * s, -0.5 * s], rel=1e-15), k
        assert list(inp.tau_v) == pytest.approx([3.0 * c, -1.0 * c], rel=1e-15), k
        assert list(inp.dtau_v) == pytest.approx([-6.0 * s, 2.0 * s], rel=1e-15), k
        assert [list(x) for x in inp.nbr_tau_p] == [[10.0, 0.0]] and [
            list(x) for x in inp.nbr_tau_v
        ] == [[0.0, 0.0]]


def test_core_delayed_rows_carry_the_offsets_of_their_tick() -> None:
    """A neighbour row delayed by n ticks is the sender's tick k-n data: its offsets are
    tau_j((k - n) dt); an undelayed neighbour's are tau_j(k dt)."""
    terms = [{"amp": [2.0, 1.0], "omega": 1.0}]
    sc = _chain(terms, tau2_terms=terms)
    core = AgentCore(sc, 2)
    k, n = 50, 3
    inp = core.inputs(_inbox(k, [1, 3], delayed=((3, n),)))
    assert [list(x) for x in inp.nbr_tau_p[:1]] == [[0.0, 0.0]]
    t_old = (k - n) * 0.01
    s, c = math.sin(t_old), math.cos(t_old)
    assert list(inp.nbr_tau_p[1]) == pytest.approx([20.0 + 2.0 * s, 1.0 * s], rel=1e-15)
    assert list(inp.nbr_tau_v[1]) == pytest.approx([2.0 * c, 1.0 * c], rel=1e-15)
    s_now = math.sin(k * 0.01)
    assert list(inp.tau_p) == pytest.approx([10.0 + 2.0 * s_now, s_now], rel=1e-15)


# --------------------------------------------------------------------------------------------
# world/links.py, world/faults.py
# --------------------------------------------------------------------------------------------


def _chain_with(faults: list[str]) -> Any:
    sc = _chain([])
    return scenario_from_dict(sc.raw, source="<chain>", faults=faults)


def test_a_link_exactly_at_R_out_is_down_by_range() -> None:
    """docs/model.md: a link is down while d >= R_out, so at d = R_out exactly too."""
    sc = _chain([])
    links = LinkModel(sc)
    dist = np.zeros((3, 3))
    dist[0, 1] = dist[1, 0] = 39.0
    dist[1, 2] = dist[2, 1] = math.nextafter(39.0, 0.0)
    assert links.edge_states(0, dist, np.ones(3, dtype=bool)).tolist() == [RANGE, UP]


def test_a_delay_acts_from_its_first_tick_to_before_its_last_and_the_largest_wins() -> None:
    """Two delays on link 1-2: 5 ticks over [0, 1) s, 2 ticks over [0.5, 1.5) s; the window is
    [t0, t1) on the tick grid and overlapping delays give the largest."""
    model = FaultModel(
        _chain_with(
            ["delay link=1-2 ticks=5 t0=0.5 t1=1", "delay link=1-2 ticks=2 t0=0.7 t1=1.5"]
        ).faults,
        [(1, 2), (2, 3)],
        3,
        0.01,
        0,
    )
    assert [model.delays(k) for k in (0, 49, 50, 69, 70, 99, 100, 149, 150)] == [
        {},
        {},
        {0: 5},
        {0: 5},
        {0: 5},
        {0: 5},
        {0: 2},
        {0: 2},
        {},
    ]
    swapped = FaultModel(
        _chain_with(
            ["delay link=1-2 ticks=2 t0=0.7 t1=1.5", "delay link=1-2 ticks=5 t0=0.5 t1=1"]
        ).faults,
        [(1, 2), (2, 3)],
        3,
        0.01,
        0,
    )
    assert swapped.delays(80) == {0: 5}
    # other kinds are not delays
    cut = FaultModel(_chain_with(["cut link=2-3 t0=0 t1=1"]).faults, [(1, 2), (2, 3)], 3, 0.01, 0)
    assert cut.delays(10) == {}


def test_process_faults_of_the_world_and_the_leader_name_no_follower() -> None:
    sc = _chain_with(
        ["kill role=world t=0.2", "freeze role=leader t=0.2 duration=1", "kill follower=2 t=0.2"]
    )
    model = FaultModel(sc.faults, [(1, 2), (2, 3)], 3, 0.01, 0)
    assert model.process_actions(19) == []
    got = [(a.kind, a.role, a.fid, a.duration) for a in model.process_actions(20)]
    assert got == [
        ("kill", "world", None, 0.0),
        ("freeze", "leader", None, 1.0),
        ("kill", "agent", 2, 0.0),
    ]
    assert model.process_actions(21) == []


def _link_fault_states(fault: str, ticks: int) -> np.ndarray:
    """Per tick and edge of Example 1's six links: down by the injected fault?"""
    sc = load_scenario("paper-example-1", [], [fault])
    model = FaultModel(sc.faults, list(sc.topology.edges), sc.n, sc.run.dt, sc.run.seed)
    return np.array([model.injected_down(k) for k in range(ticks)])


def test_loss_drops_each_link_on_its_own_with_probability_p() -> None:
    """loss p = 0.3 on all six links for 2,000 ticks (seed 0): 30 % of the 12,000 edge-ticks
    down (3 sigma = 1.3 %), and the links independent: at most ticks some are down and some up."""
    down = _link_fault_states("loss link=all p=0.3", 2000)
    assert 0.28 < down.mean() < 0.32, down.mean()
    mixed = np.mean(down.any(axis=1) & ~down.all(axis=1))
    assert mixed > 0.8, (
        f"{mixed:.3f} of ticks with some links down and some up (1 - 0.7^6 - 0.3^6 = 0.88)"
    )


def test_burst_losses_come_in_bursts_of_the_gilbert_elliott_model() -> None:
    """Gilbert-Elliott with p_good_to_bad = 0.1, p_bad_to_good = 0.3, loss 0 / 1: a link is bad
    (down) a stationary 0.1 / 0.4 = 25 % of the time, in bursts of 1 / 0.3 = 3.3 ticks on
    average, each link on its own (4,000 ticks x 6 links, seed 0)."""
    down = _link_fault_states("burst link=all p_good_to_bad=0.1 p_bad_to_good=0.3", 4000)
    assert 0.22 < down.mean() < 0.28, down.mean()
    runs = [
        len(r)
        for e in range(6)
        for r in "".join("x" if x else "." for x in down[:, e]).split(".")
        if r
    ]
    assert 2.9 < np.mean(runs) < 3.8, np.mean(runs)
    assert np.mean(down.any(axis=1) & ~down.all(axis=1)) > 0.6
    # loss_good = loss_bad = 0.5: Bernoulli(0.5) whatever the state
    half = _link_fault_states(
        "burst link=all p_good_to_bad=0.1 p_bad_to_good=0.3 loss_good=0.5 loss_bad=0.5", 4000
    )
    assert 0.48 < half.mean() < 0.52, half.mean()
    assert np.mean(half.any(axis=1) & ~half.all(axis=1)) > 0.9  # each link draws its own loss


def test_first_tick_of_a_time() -> None:
    """docs/faults.md: a fault at t acts from the first tick k with k dt >= t (to 1e-9 of a
    tick)."""
    assert first_tick(0.0, 0.01) == 0
    assert (
        first_tick(0.5, 0.01) == 50
        and first_tick(0.505, 0.01) == 51
        and first_tick(0.0001, 0.01) == 1
    )
    assert first_tick(0.3, 0.1) == 3  # 0.3 / 0.1 = 2.9999999999999996
    fault = load_scenario("paper-example-1", [], ["cut link=1-2 t1=0.25"]).faults[0]
    assert fault.tick_window(0.01) == (0, 25)


# --------------------------------------------------------------------------------------------
# analysis/metrics.py and simulation/batch.py: the metrics, recounted in-process
# --------------------------------------------------------------------------------------------


def _arrays(traj: object) -> dict[str, np.ndarray]:
    fields = traj.__dataclass_fields__  # type: ignore[attr-defined]
    return {name: getattr(traj, name) for name in fields}


def _same(got: dict, want: dict) -> None:
    assert_same_figures(got, want)


@pytest.fixture(scope="module")
def faulty():
    return simulate("cp-stress", overrides=FAULTY_SET, faults=FAULTY_FAULTS)


@pytest.fixture(scope="module")
def ex2_short():
    return simulate("paper-example-2", overrides=["run.T=5"])


def test_metrics_under_faults_are_the_recount(faulty) -> None:
    """compute_metrics and fast_metrics on the faulty case of test_cli_simulate, in-process."""
    data = _arrays(faulty.trajectory)
    want = faulty_expected(data, faulty.metrics.followers_lost[0]["cause"])
    want = {key: want[key] for key in METRIC_KEYS}  # the row's metrics (not its inputs or outcome)
    events = [
        {"event": "lost", "follower": 5, "k": 200, "cause": want["followers_lost"][0]["cause"]},
        {"event": "rejoin", "follower": 5, "k": 300},
    ]
    for metrics in (
        faulty.metrics,
        compute_metrics(faulty.trajectory, faulty.scenario, events, chunk=7),
        fast_metrics(faulty.trajectory, faulty.scenario, events, chunk=7),
    ):
        got = metrics.as_dict()
        assert set(got) == set(want)
        _same(got, want)


def test_metrics_of_a_time_varying_formation_are_the_recount(ex2_short) -> None:
    want = recount(_arrays(ex2_short.trajectory), ex2_tau_p, ex2_tau_v)
    want = {key: want[key] for key in METRIC_KEYS}  # the row's metrics (not its inputs or outcome)
    for metrics in (ex2_short.metrics, fast_metrics(ex2_short.trajectory, ex2_short.scenario)):
        got = metrics.as_dict()
        assert set(got) == set(want)
        _same(got, want)


def test_tracking_errors_are_the_recount(ex2_short) -> None:
    """Per tick and follower ||p_i - p0 - tau_pi(t)||, ||v_i - v0 - tau_vi(t)|| (eq. 3), with
    Example 2's breathing offsets written out by hand."""
    traj = ex2_short.trajectory
    e_p, e_v = tracking_errors(traj, ex2_short.scenario)
    assert e_p.shape == e_v.shape == (501, 5)
    p, v, p0, v0 = (getattr(traj, k).tolist() for k in ("p", "v", "p0", "v0"))
    want_p, want_v = np.empty((501, 5)), np.empty((501, 5))
    for k, t in enumerate(traj.t.tolist()):
        tau_p, tau_v = ex2_tau_p(t), ex2_tau_v(t)
        for i in range(5):
            want_p[k, i] = math.sqrt(
                sum((p[k][i][c] - p0[k][c] - tau_p[i][c]) ** 2 for c in range(3))
            )
            want_v[k, i] = math.sqrt(
                sum((v[k][i][c] - v0[k][c] - tau_v[i][c]) ** 2 for c in range(3))
            )
    np.testing.assert_allclose(e_p, want_p, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(e_v, want_v, rtol=1e-12, atol=1e-14)


# --------------------------------------------------------------------------------------------
# The pairwise metrics on crafted trajectories: boundaries, ties, tick 0, chunks, N = 1, 2, 70
# --------------------------------------------------------------------------------------------


def _line(n: int, r: float, edges: list[list[int]]) -> Any:
    """n followers on a line, agent radius r (2r = 1 for r = 0.5), the given edges."""
    return scenario_from_dict(
        {
            "name": "line",
            "dim": 2,
            "run": {"dt": 0.01, "T": 0.09},
            "control": {"k1": -1.0, "k2": -0.3, "k3": 0.0},
            "field": field(r),
            "topology": {"edges": edges, "leader_links": [1]},
            "leader": {"p": [0.0, 0.0], "v": [0.0, 0.0]},
            "followers": [{"p": [20.0 * i, 0.0], "tau": [20.0 * i, 0.0]} for i in range(n)],
        },
        source="<line>",
    )


def _trajectory(p: np.ndarray, edges: list[list[int]]) -> Trajectory:
    ticks, n = p.shape[0] - 1, p.shape[1]
    traj = Trajectory.empty(ticks, n, 2, [tuple(e) for e in edges])
    traj.p[:] = p
    traj.t[:] = np.arange(ticks + 1) * 0.01
    return traj


def _pairwise(metrics: Any) -> tuple[Any, ...]:
    m = metrics.as_dict()
    keys = (
        "min_pair_distance",
        "min_pair",
        "min_pair_tick",
        "collision_ticks",
        "max_link_length",
        "out_of_range_edge_ticks",
    )
    return tuple(m[k] for k in keys)


def _all_three(traj: Trajectory, sc: Any, want: tuple[Any, ...]) -> None:
    """compute_metrics and fast_metrics in chunks of 3 ticks, and pair_metrics in chunks of 2."""
    assert _pairwise(compute_metrics(traj, sc, chunk=3)) == want
    assert _pairwise(fast_metrics(traj, sc, chunk=3)) == want
    n = traj.p.shape[1]
    assert pair_metrics(traj.p, 2.0 * sc.law.r, chunk_points=2 * n) == want[:4]


def test_pair_metrics_ties_boundaries_and_tick_0() -> None:
    """Three followers (2r = 1), links 1-2 and 2-3, ten ticks. d_12: just under 1 at ticks 0 and 2
    (collisions), exactly 1 at tick 3 (not one), 0.25 at ticks 1 and 6 (the closest, a tie: the
    earliest counts), 3 elsewhere. Link 2-3 is exactly R_out = 39 at tick 0 only (cut; the
    longest), 20 elsewhere."""
    under = math.nextafter(1.0, 0.0)
    d12 = [under, 0.25, under, 1.0, 3.0, 3.0, 0.25, 3.0, 3.0, 3.0]
    p = np.zeros((10, 3, 2))
    p[:, 1, 0] = d12
    p[:, 2, 0] = p[:, 1, 0] + 20.0
    p[0, 2, 0] = p[0, 1, 0] + 39.0
    edges = [[1, 2], [2, 3]]
    _all_three(_trajectory(p, edges), _line(3, 0.5, edges), (0.25, [1, 2], 1, 4, 39.0, 1))


def test_pair_metrics_two_followers_exactly_2r_apart_at_tick_0() -> None:
    """Two followers: exactly 2r = 1 apart at tick 0 (the closest; d < 2r is a collision, d = 2r
    is not), 2 apart afterwards (no collision, also not under 2/r = 4)."""
    p = np.zeros((10, 2, 2))
    p[:, 1, 0] = [1.0] + [2.0] * 9
    _all_three(_trajectory(p, [[1, 2]]), _line(2, 0.5, [[1, 2]]), (1.0, [1, 2], 0, 0, 2.0, 0))


def test_metrics_of_a_single_follower() -> None:
    """N = 1, no link: no pair and no link length. The search says so with an infinite distance
    (pair [0, 0] at tick 0); the metrics, strict JSON, with None (docs/results.md)."""
    traj = _trajectory(np.zeros((10, 1, 2)), [])
    sc = _line(1, 0.5, [])
    for pair_search in ("blocks", "cells"):
        got = _pairwise(compute_metrics(traj, sc, chunk=3, pair_search=pair_search))
        assert got == (None, None, None, 0, None, 0), (pair_search, got)
    assert pair_metrics(traj.p, 2.0 * sc.law.r, chunk_points=2) == (math.inf, [0, 0], 0, 0)


def test_metrics_above_64_followers_are_the_brute_force_count() -> None:
    """compute_metrics searches by cells above 64 followers, events included: 70 followers on a
    ring of spacing 10 (links i-(i+1) of length 10), followers 5 and 6 put 0.5 apart at tick 2."""
    n = 70
    angle = np.arange(n) * 2 * math.pi / n
    radius = 10.0 / (2 * math.sin(math.pi / n))
    ring = np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=-1)
    p = np.repeat(ring[np.newaxis], 10, axis=0)
    p[2, 5] = p[2, 4] + [0.5, 0.0]
    edges = [[i, i + 1] for i in range(1, n)]
    traj = _trajectory(p, edges)
    sc = _line(n, 0.5, edges)
    events = [{"event": "lost", "follower": 7, "k": 3, "cause": "killed (fault)"}]
    got = compute_metrics(traj, sc, events)
    longest = max(math.dist(p[k, a - 1], p[k, b - 1]) for k in range(10) for a, b in edges)
    assert _pairwise(got) == (0.5, [5, 6], 2, 1, longest, 0)
    assert got.followers_lost == [{"follower": 7, "tick": 3, "cause": "killed (fault)"}]


def test_max_control_jump_over_chunk_edges() -> None:
    """The largest |u_i[k+1] - u_i[k]| component, whatever the chunking: at the first step, at
    the last, below 1, and 0 for a run of one tick."""
    for ticks, k, size in ((4, 0, 0.5), (5, 3, 0.25), (7, 5, 0.75), (3, 1, 0.125)):
        traj = Trajectory.empty(ticks, 2, 2, [(1, 2)])
        traj.u[:, 0, 1] = np.arange(ticks) * 0.01  # steps of 0.01 elsewhere
        traj.u[k + 1 :, 1, 0] = -size  # one jump of `size` between ticks k and k+1
        for chunk in (1, 2, 3, 512):
            assert max_control_jump(traj, chunk) == size, (ticks, k, chunk)
    assert max_control_jump(Trajectory.empty(1, 2, 2, [(1, 2)]), 3) == 0.0


def test_a_loss_event_without_a_cause_reports_an_empty_one() -> None:
    traj = Trajectory.empty(3, 2, 2, [(1, 2)])
    m = compute_metrics(traj, _line(2, 0.5, [[1, 2]]), [{"event": "lost", "follower": 2, "k": 1}])
    assert m.followers_lost == [{"follower": 2, "tick": 1, "cause": ""}]


def test_reconvergence_of_partitions_healing_early_at_the_end_and_after_it() -> None:
    """Four partitions over a 2 s run: one heals after the run (no entry), one from 0.3 s to
    0.5 s (its band is taken over ticks 0..29, tick 0 included), one from 1.5 s heals at the
    last tick, one starts at t = 0 (no tick before it)."""
    faults = [
        "partition group=4,5 t0=0.1 t1=5",
        "partition group=1 t0=0.3 t1=0.5",
        "partition group=2 t0=1.5 t1=2",
        "partition group=3 t0=0 t1=0.2",
    ]
    res = simulate("paper-example-1", overrides=["run.T=2"], faults=faults)
    data = _arrays(res.trajectory)
    want = [
        reconvergence(data, fault=2, start=30, heal=50),
        reconvergence(data, fault=3, start=150, heal=200),
        reconvergence(data, fault=4, start=0, heal=20),
    ]
    assert res.metrics.estimator_reconverge_s == want
    # no tick before t0 = 0: the band is its floor, 0.1
    assert set(want[2]["band_before"].values()) == {0.1}
    # the band of the partition at 1.5 s looks at the second before it only, not at tick 0..49
    # (where follower 1's error is larger)
    early = max(
        math.dist(data["p0hat"][k, 0], data["p0"][k])
        + math.dist(data["v0hat"][k, 0], data["v0"][k])
        for k in range(50)
    )
    assert want[1]["band_before"]["1"] < round(2 * early, 6)
    # follower 1's largest error before t0 = 0.3 s is the one of tick 0 (its estimate starts at 0)
    p0hat, v0hat, p0, v0 = (data[k][0] for k in ("p0hat", "v0hat", "p0", "v0"))
    err0 = math.dist(p0hat[0], p0) + math.dist(v0hat[0], v0)
    assert want[0]["band_before"]["1"] == round(2 * err0, 6)
