"""The batch engine equals the scalar one (the per-follower reference) bit for bit.

``simulation.batch.run_batch`` (``agent.law_batch.follower_steps`` for every follower at once)
against ``simulation.reference.run_reference`` (WorldCore, LeaderCore, one AgentCore per
follower, i.e. ``agent.law.follower_step`` per follower): every array of the trajectory at every
tick compared as raw float64 bits (signed zeros included), the events and the abort message
equal. On the shipped paper scenarios over their full 60 s, on generated swarms where CA and CP
act, and under every fault kind. Then its parts: the grid search of close pairs, the Verlet
list, and the metrics without N x N matrices; and the choice of engine,
``orchestrator.api.simulate(engine=...)`` and ``formation simulate --engine``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from typing import Any

import numpy as np
import pytest

from formation.analysis.metrics import compute_metrics, pair_metrics
from formation.contract.errors import UserError
from formation.contract.faults import Fault
from formation.contract.geometry import close_pairs
from formation.contract.scenario import Scenario, load_scenario, scenario_from_dict
from formation.contract.scenario.generate import generate
from formation.contract.trajectory import Trajectory
from formation.orchestrator.api import choose_engine, simulate
from formation.simulation.batch import BatchUnsupported, Sensing, run_batch, unsupported
from formation.simulation.reference import ReferenceOutcome, run_reference


def _bits(x: np.ndarray) -> np.ndarray:
    x = np.ascontiguousarray(x)
    return x.view(np.uint64) if x.dtype == np.float64 else x


def assert_bit_equal(ref: ReferenceOutcome, batch: ReferenceOutcome) -> None:
    a, b = ref.trajectory, batch.trajectory
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, (name, x.shape, y.shape)
        same = _bits(x) == _bits(y)
        if not same.all():
            rows = (
                np.flatnonzero(~same.reshape(same.shape[0], -1).all(axis=1)) if same.ndim else [0]
            )
            pytest.fail(
                f"{name} differs first at row (tick) {rows[0]} of {x.shape[0]}: "
                f"max |diff| {np.max(np.abs(x.astype(float) - y.astype(float))):.3g}"
            )
    assert ref.events == batch.events
    assert ref.aborted == batch.aborted


def _both(sc: Scenario) -> tuple[ReferenceOutcome, ReferenceOutcome]:
    ref, batch = run_reference(sc), run_batch(sc)
    assert_bit_equal(ref, batch)
    return ref, batch


# --------------------------------------------------------------------------------------------
# Bit for bit against the per-follower path
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-example-1", "paper-example-2", "cp-stress"])
def test_shipped_paper_scenarios_bit_equal_over_60_s(name: str) -> None:
    sc = load_scenario(name)
    ref, _ = _both(sc)
    traj = ref.trajectory
    assert traj.ticks == 6000
    if name == "cp-stress":  # CP acted: links stretched into its band
        e = np.array(sc.topology.edges) - 1
        rel = traj.p[:, e[:, 1]] - traj.p[:, e[:, 0]]
        assert np.sqrt(np.sum(rel * rel, axis=-1)).max() > sc.law.R_t


@pytest.mark.fast
def test_paper_example_1_without_ca_bit_equal() -> None:
    """The collision of the paper's claim 1 (pairs pass through each other: d near 0)."""
    ref, _ = _both(load_scenario("paper-example-1", ["control.ca=false", "run.T=8"]))
    assert compute_metrics(ref.trajectory, load_scenario("paper-example-1")).collision_ticks > 0


@pytest.mark.fast
def test_generated_50_in_3d_bit_equal() -> None:
    """The shipped sphere-50-3d (generated; 22 neighbour pairs must pass each other, so CA acts
    for many pairs at once), the first 1.5 s."""
    sc = load_scenario("sphere-50-3d", ["run.T=1.5"])
    ref, _ = _both(sc)
    m = compute_metrics(ref.trajectory, sc)
    assert m.min_pair_distance < sc.law.r_out  # CA acted


@pytest.mark.fast
def test_generated_2d_complete_graph_and_time_varying_offsets_bit_equal() -> None:
    """Many neighbour slots (complete graph of 12), k3 on with a deadband, the exact
    integrator, and breathing offsets (tau_p = const + amp sin(omega t + phase), two terms)."""
    raw = generate(12, "grid", "complete", 2, spacing=7.0, swap=True, jitter=1.0, T=2.0).raw
    for n, f in enumerate(raw["followers"]):
        f["tau"] = {
            "const": f["tau"],
            "terms": [
                {"amp": [0.5 * (n % 3), 0.25], "omega": 0.5 + 0.1 * (n % 2), "phase": 0.3 * n},
                {"amp": [0.1, -0.2], "omega": 1.5},
            ],
        }
    raw["control"].update({"k3": 2.0, "k3_deadband": 0.05})
    raw["run"]["integrator"] = "exact"
    _both(scenario_from_dict(raw))


# The shipped fault experiments, their fault times moved earlier to keep the test short.
SHIPPED_FAULTS = {
    "faults-crash": ["run.T=8", "faults.1.t=2", "faults.2.t=3.5", "faults.3.t=4", "faults.4.t=5"],
    "faults-loss": ["run.T=10"],
    "faults-partition": ["run.T=8", "faults.1.t0=2", "faults.1.t1=4"],
}


@pytest.mark.fast
@pytest.mark.parametrize("name", sorted(SHIPPED_FAULTS))
def test_shipped_fault_scenarios_bit_equal(name: str) -> None:
    ref, _ = _both(load_scenario(name, SHIPPED_FAULTS[name]))
    if name == "faults-crash":
        assert [(e["event"], e["follower"]) for e in ref.events] == [
            ("lost", 4),
            ("rejoin", 4),
            ("lost", 5),
        ]


@pytest.mark.fast
@pytest.mark.parametrize(
    "faults",
    [
        [
            "noise sigma_p=0.2 sigma_v=0.05 t0=0.3",
            "delay link=1-2,2-3 ticks=3 t0=0.5 t1=2.5",
            "burst link=all p_good_to_bad=0.1 p_bad_to_good=0.3",
            "delay link=all,leader ticks=2 t0=1.5 t1=2.2",  # the symmetric grammar's forms
            "loss link=leader-9,4-5 p=0.4",
            "cut link=leader t0=2.2 t1=2.3",
        ],
        [
            "kill follower=3 t=0.5",
            "restart follower=3 t=1.2",
            "leader_cut follower=1 t0=0 t1=1",
            "partition group=1,2,3,4 t0=1 t1=2",
            "cut link=5-6 t0=0.2 t1=1.5",
            "loss link=all p=0.2",
            "freeze follower=7 t=2 duration=3",
        ],
    ],
    ids=["noise-delay-burst", "processes-and-cuts"],
)
def test_faults_on_a_generated_swarm_bit_equal(faults: list[str]) -> None:
    raw = generate(
        16, "ring", "k-nearest:2", 2, swap=True, jitter=1.0, leader_links="1,9", T=2.5
    ).raw
    raw["run"]["on_agent_loss"] = "continue"
    sc = scenario_from_dict(raw, faults=faults)
    ref, _ = _both(sc)
    assert ref.trajectory.link_state.any()  # links went down


@pytest.mark.fast
@pytest.mark.parametrize("fault", ["kill follower=2 t=1", "freeze follower=4 t=1.5 duration=3"])
def test_abort_on_loss_bit_equal(fault: str) -> None:
    ref, _ = _both(load_scenario("paper-example-1", ["run.T=3"], [fault]))
    assert ref.aborted and ref.trajectory.ticks < 300


@pytest.mark.fast
def test_noise_with_ca_off_keeps_the_stream_aligned() -> None:
    """The world draws the sensing noise whether CA is on or not."""
    _both(
        load_scenario(
            "paper-example-1", ["run.T=4", "control.ca=false"], ["noise sigma_p=0.1 sigma_v=0.1"]
        )
    )


# --------------------------------------------------------------------------------------------
# Its parts
# --------------------------------------------------------------------------------------------


def _brute_pairs(p: np.ndarray, radius: float) -> set[tuple[int, int]]:
    rel = p[np.newaxis] - p[:, np.newaxis]
    d = np.sqrt(np.sum(rel * rel, axis=-1))
    i, j = np.triu_indices(p.shape[0], 1)
    keep = d[i, j] <= radius
    return set(zip(i[keep].tolist(), j[keep].tolist(), strict=False))


@pytest.mark.fast
def test_close_pairs_finds_exactly_the_pairs_within_the_radius() -> None:
    rng = np.random.default_rng(0)
    for trial in range(150):
        n, m = int(rng.integers(2, 250)), int(rng.integers(2, 4))
        p = rng.uniform(-40, 40, (n, m))
        if trial % 3 == 0:  # on cell boundaries, and exactly r apart
            p = np.round(p / 6.0) * 6.0 + rng.choice([0.0, 1e-13, -1e-13], (n, m))
        if trial % 5 == 0:  # far from the origin, spread out (the sparse branch)
            p = p * 50.0 + 1e6
        if trial % 7 == 0:  # so spread out that cell keys need renumbering; some pairs stay close
            p = np.concatenate([p * 1e9, p[:5] * 1e9 + rng.uniform(0, 4, (5, m))])
        a, b, d = close_pairs(p, 6.0)
        got = list(zip(a.tolist(), b.tolist(), strict=False))
        assert len(got) == len(set(got)) and set(got) == _brute_pairs(p, 6.0), trial
        rel = p[b] - p[a]
        assert np.array_equal(d, np.sqrt(np.sum(rel * rel, axis=-1)))


@pytest.mark.fast
def test_close_pairs_by_group_keeps_groups_apart() -> None:
    rng = np.random.default_rng(1)
    p = rng.uniform(-20, 20, (3, 40, 3))
    a, b, _ = close_pairs(p.reshape(-1, 3), 8.0, np.repeat(np.arange(3), 40))
    assert np.array_equal(a // 40, b // 40)
    for g in range(3):
        mine = {
            (x % 40, y % 40) for x, y in zip(a.tolist(), b.tolist(), strict=False) if x // 40 == g
        }
        assert mine == _brute_pairs(p[g], 8.0)


@pytest.mark.fast
def test_verlet_list_never_misses_a_pair() -> None:
    rng = np.random.default_rng(2)
    p = rng.uniform(-25, 25, (150, 3))
    sensing = Sensing(6.0, skin=1.5)
    for _ in range(120):
        p = p + rng.normal(0.0, 0.2, p.shape)
        a, b = sensing.pairs(p)
        assert set(zip(a.tolist(), b.tolist(), strict=False)) == _brute_pairs(p, 6.0)


@pytest.mark.fast
@pytest.mark.parametrize(
    ("name", "overrides"),
    [
        ("paper-example-1", ["control.ca=false"]),
        ("faults-partition", SHIPPED_FAULTS["faults-partition"]),
        ("ring-20", ["run.T=10"]),
        ("sphere-50-3d", ["run.T=2"]),
    ],
)
def test_metrics_by_cells_equal_those_by_blocks(name: str, overrides: list[str]) -> None:
    """The pair search by cells (what compute_metrics uses above 64 followers) gives the
    numbers of the (chunk, N, N) blocks it uses below."""
    sc = load_scenario(name, overrides)
    out = run_batch(sc)
    want = compute_metrics(out.trajectory, sc, out.events).as_dict()
    got = compute_metrics(out.trajectory, sc, out.events, pair_search="cells").as_dict()
    assert got == want


@pytest.mark.fast
def test_pair_metrics_when_nobody_comes_near() -> None:
    """No pair ever within r_bar: the closest pair is still found (the search widens)."""
    rng = np.random.default_rng(3)
    base = np.array(np.meshgrid(np.arange(6), np.arange(6))).reshape(2, -1).T * 15.0
    traj = base[np.newaxis] + np.cumsum(rng.normal(0, 0.05, (40, 36, 2)), axis=0)
    traj[25, 7] = traj[25, 8] + [0.0, 7.5]  # followers 8 and 9 at tick 25, 7.5 apart
    d, pair, tick, coll = pair_metrics(traj, 2.0)
    rel = traj[:, np.newaxis] - traj[:, :, np.newaxis]
    full = np.sqrt(np.sum(rel * rel, axis=-1))
    iu, ju = np.triu_indices(36, 1)
    flat = full[:, iu, ju]
    k, q = divmod(int(np.argmin(flat)), flat.shape[1])
    assert (d, pair, tick, coll) == (flat[k, q], [iu[q] + 1, ju[q] + 1], k, 0)
    assert 6.0 < d < 15.0 and tick == 25


# --------------------------------------------------------------------------------------------
# Choosing it
# --------------------------------------------------------------------------------------------


@pytest.mark.fast
def test_unsupported_is_refused_clearly() -> None:
    sc = load_scenario("paper-example-1")
    odd = dataclasses.replace(sc, faults=(Fault(index=0, kind="gremlin"),))
    assert unsupported(sc) is None
    assert "gremlin" in (unsupported(odd) or "")
    with pytest.raises(BatchUnsupported, match="gremlin"):
        run_batch(odd)
    with pytest.raises(BatchUnsupported, match="engine batch"):
        choose_engine(odd, "batch")
    big = load_scenario("ring-20")
    assert choose_engine(big, "auto") == "batch" and choose_engine(sc, "auto") == "scalar"
    assert choose_engine(big, "scalar") == "scalar"
    assert choose_engine(dataclasses.replace(big, faults=odd.faults), "auto") == "scalar"


def _assert_same_result(a: Any, b: Any) -> None:
    """Two RunResults of one scenario: every trajectory array bit for bit, the same metrics."""
    for name in Trajectory.__dataclass_fields__:
        x, y = getattr(a.trajectory, name), getattr(b.trajectory, name)
        assert x.shape == y.shape and _bits(x).tobytes() == _bits(y).tobytes(), name
    assert a.metrics.as_dict() == b.metrics.as_dict()
    assert a.aborted == b.aborted


@pytest.mark.fast
@pytest.mark.parametrize(
    ("name", "overrides", "auto"),
    [
        ("ring-20", ["run.T=1.5"], "batch"),  # 20 followers: auto takes the batch engine
        ("paper-example-1", ["run.T=3", "control.ca=false"], "scalar"),  # 5: the scalar one
    ],
)
def test_simulate_engine_each_value_same_bits(name: str, overrides: list[str], auto: str) -> None:
    """``simulate(engine=...)``: "scalar" and "batch" run the engine named (``info["engine"]``,
    the --json summary's ``engine``), "auto" the one ``choose_engine`` picks; the results are
    the same bits whichever ran."""
    results = {
        e: simulate(name, overrides=overrides, engine=e) for e in ("scalar", "batch", "auto")
    }
    ran = {e: r.info["engine"] for e, r in results.items()}
    assert ran == {"scalar": "scalar", "batch": "batch", "auto": auto}
    assert results["auto"].row()["engine"] == auto
    _assert_same_result(results["scalar"], results["batch"])
    _assert_same_result(results["scalar"], results["auto"])


@pytest.mark.fast
def test_the_engine_named_is_the_one_that_ran() -> None:
    """The bits cannot tell the engines apart, their cost can: at N = 200 (20 ticks) the batch
    engine takes about a tenth of the scalar one's CPU time (measured: 0.013 s against 0.13 s,
    metrics included), so "batch" and "auto" must cost under a third of "scalar". CPU time of
    this process, which the machine's load barely moves; the best of two runs each."""
    sc = scenario_from_dict(generate(200, "sphere", "k-nearest:4", 3, T=0.2).raw)

    def cpu(engine: str) -> float:
        best = math.inf
        for _ in range(2):
            start = time.process_time()
            ran = simulate(sc, engine=engine).info["engine"]
            assert ran == ("scalar" if engine == "scalar" else "batch")
            best = min(best, time.process_time() - start)
        return best

    scalar, batch, auto = cpu("scalar"), cpu("batch"), cpu("auto")
    assert 3.0 * batch < scalar and 3.0 * auto < scalar, (scalar, batch, auto)


@pytest.mark.fast
def test_simulate_refuses_a_bad_engine_name() -> None:
    with pytest.raises(UserError, match=r"engine 'warp': expected one of auto, scalar, batch"):
        simulate("paper-example-1", overrides=["run.T=0.1"], engine="warp")
    with pytest.raises(BatchUnsupported, match="gremlin"):
        simulate(
            dataclasses.replace(
                load_scenario("paper-example-1", ["run.T=0.1"]),
                faults=(Fault(index=0, kind="gremlin"),),
            ),
            engine="batch",
        )


@pytest.mark.processes
def test_cli_fast_and_no_fast_give_the_same_numbers(formation: Any) -> None:
    """``--fast`` and ``--no-fast``, the aliases of ``--engine batch`` and ``--engine scalar``."""
    auto = formation("simulate", "ring-20", "--set", "run.T=1.5")
    assert auto.returncode == 0, auto.stderr
    assert "(in-process reference, batch engine)" in auto.stdout  # chosen by itself at N = 20
    lines = []
    for flag, engine in (("--fast", "batch"), ("--no-fast", "scalar")):
        proc = formation("simulate", "ring-20", "--set", "run.T=1.5", "--json", flag)
        assert proc.returncode == 0, proc.stderr
        obj = json.loads(proc.stdout.strip().splitlines()[-1])
        obj.pop("wall_s")
        assert obj.pop("engine") == engine, (flag, engine)
        lines.append(obj)
    assert lines[0] == lines[1]
