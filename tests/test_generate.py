"""``formation new``: generated scenarios of any size keep their promises, and big swarms behave.

* the geometry is checked: in formation every pair outside r_bar and every link inside R_t;
  initially every pair at least 2r + 1 apart and every link inside R_t; the graph connected;
* requests that cannot keep those promises fail with exit code 2 and one line;
* the TOML reads back to the same bits and validates; the shipped ring-20 and sphere-50-3d are
  exactly what the command in their header writes;
* a generated file runs (``formation simulate``, and ``formation run`` through the API, equal to
  the reference bit for bit);
* a 20-follower swarm whose neighbour pairs must pass each other (``--swap``): no collision and no
  link cut with CA and CP on, while the same run without CA collides.
"""

from __future__ import annotations

import math
import struct
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation.contract.geometry import closest_pair
from formation.contract.graph import unreached
from formation.contract.scenario import SCENARIO_DIR, load_scenario, scenario_from_dict
from formation.contract.scenario.dump import dump_scenario, fmt_float
from formation.contract.scenario.generate import (
    EDGES_PER_LINE,
    FIELD,
    GenerateError,
    delaunay_edges_2d,
    generate,
    grid_edges,
    grid_lattice,
    shape_offsets,
)
from formation.contract.trajectory import TRAJECTORY_ARRAYS
from formation.orchestrator.api import simulate
from formation.simulation.reference import run_reference

R_BAR, R_T, R = FIELD["r_bar"], FIELD["R_t"], FIELD["r"]


def _lengths(p: np.ndarray, edges: Any) -> np.ndarray:
    e = np.array(edges, dtype=np.intp).reshape(-1, 2) - 1
    rel = p[e[:, 1]] - p[e[:, 0]]
    return np.sqrt(np.sum(rel * rel, axis=-1))


def _check_promises(raw: dict[str, Any]) -> None:
    sc = scenario_from_dict(raw)  # validates
    tau = np.array([f.tau.const for f in sc.followers])
    p = np.array([f.p for f in sc.followers])
    edges = sc.topology.edges
    if sc.n > 1:
        assert closest_pair(tau)[0] > R_BAR
        assert closest_pair(p)[0] >= 2 * R + 1.0
    if edges:
        assert _lengths(tau, edges).max() < R_T
        assert _lengths(p, edges).max() < R_T
    assert unreached(sc.n, edges) == []
    assert sc.law.k1 == -1.0 and sc.law.k2 == -0.3 and sc.law.k3 == 0.0
    assert (sc.law.r, sc.law.r_out, sc.law.r_bar, sc.law.R_t, sc.law.R_in, sc.law.R_out) == (
        1,
        5,
        6,
        32,
        35,
        39,
    )
    assert sc.leader.input.kind == "zero" and any(x != 0 for x in sc.leader.v)


@pytest.mark.fast
@pytest.mark.parametrize(
    ("n", "shape", "topology", "dim", "extra"),
    [
        (20, "ring", "ring", 2, {}),
        (12, "ring", "k-nearest:2", 3, {"swap": True}),
        (30, "grid", "k-nearest:3", 2, {"jitter": 2.5}),
        (49, "grid", "delaunay", 2, {}),
        (27, "grid", "k-nearest:6", 3, {"swap": True}),
        (60, "sphere", "k-nearest:4", 3, {"leader_links": "1,30"}),
        (15, "wedge", "k-nearest:3", 2, {"spacing": 6.5}),
        (8, "ring", "complete", 2, {}),
        (1, "grid", "ring", 2, {}),
        (2, "wedge", "delaunay", 3, {}),
    ],
)
def test_generated_scenarios_keep_their_promises(
    n: int, shape: str, topology: str, dim: int, extra: dict[str, Any]
) -> None:
    gen = generate(n, shape, topology, dim, **extra)
    raw = tomllib.loads(gen.text)
    assert raw == gen.raw
    _check_promises(raw)
    sc = scenario_from_dict(raw)
    assert sc.n == n and sc.dim == dim
    if dim == 3 and shape in ("grid", "sphere") and n > 9:
        assert np.ptp([f.tau.const[2] for f in sc.followers]) > 0  # z is used
    # Every float is written so that it reads back to the same bits.
    for f, back in zip(gen.raw["followers"], raw["followers"], strict=True):
        for key in ("p", "tau"):
            assert [struct.pack("<d", x) for x in f[key]] == [
                struct.pack("<d", x) for x in back[key]
            ]


@pytest.mark.fast
def test_one_grid_lattice_and_what_each_grid_builds_on_it() -> None:
    """``grid_lattice`` is the one point lattice (row by row, x fastest; side = the smallest
    with side^dim >= n) and ``grid_edges`` its edges (per point, its lower neighbour along x
    then y); ``formation new --shape grid`` and ``formation bench``'s grid build on it, each in
    its own way: written out by hand here."""
    from formation.orchestrator.bench import grid_scenario_dict

    assert grid_lattice(7, 2).tolist() == [[0, 0], [1, 0], [2, 0], [0, 1], [1, 1], [2, 1], [0, 2]]
    assert grid_lattice(8, 3).tolist()[:5] == [
        [0, 0, 0],
        [1, 0, 0],
        [0, 1, 0],
        [1, 1, 0],
        [0, 0, 1],
    ]
    assert grid_lattice(9, 3).tolist()[:4] == [[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]]  # side 3
    assert grid_lattice(4, 2).tolist() == [
        [0, 0],
        [1, 0],
        [0, 1],
        [1, 1],
    ]  # a perfect square: side 2
    assert grid_edges(5, 2) == [(1, 2), (2, 3), (1, 4), (4, 5), (2, 5)]
    assert grid_edges(8, 3) == [
        (1, 2),
        (1, 3),
        (3, 4),
        (2, 4),
        (1, 5),
        (5, 6),
        (2, 6),
        (5, 7),
        (3, 7),
        (7, 8),
        (6, 8),
        (4, 8),
    ]
    # formation new: x = -spacing col, y = +spacing row, centred on the leader
    cells = [(0, 0), (1, 0), (2, 0), (0, 1), (1, 1)]
    mean = (sum(-8.0 * c for c, _ in cells) / 5, sum(8.0 * r for _, r in cells) / 5)
    want = [[-8.0 * c - mean[0], 8.0 * r - mean[1]] for c, r in cells]
    np.testing.assert_allclose(shape_offsets("grid", 5, 2, 8.0), want, rtol=0, atol=1e-12)
    # formation bench: tau = -spacing (col, row), follower 1 at the leader, the lattice's edges
    raw = grid_scenario_dict(5, 10)
    assert [f["tau"] for f in raw["followers"]] == [[-8.0 * c, -8.0 * r] for c, r in cells]
    assert raw["topology"]["edges"] == [[1, 2], [2, 3], [1, 4], [4, 5], [2, 5]]
    for f in raw["followers"]:
        assert all(abs(p - t) <= 1.0 for p, t in zip(f["p"], f["tau"], strict=False))


@pytest.mark.fast
def test_seed_changes_the_start_not_the_formation() -> None:
    a = generate(30, "grid", "k-nearest:3", 2, seed=1)
    b = generate(30, "grid", "k-nearest:3", 2, seed=1)
    c = generate(30, "grid", "k-nearest:3", 2, seed=2)
    assert a.text == b.text
    assert [f["tau"] for f in a.raw["followers"]] == [f["tau"] for f in c.raw["followers"]]
    assert [f["p"] for f in a.raw["followers"]] != [f["p"] for f in c.raw["followers"]]


@pytest.mark.fast
def test_fmt_float_round_trips() -> None:
    rng = np.random.default_rng(0)
    values = list(rng.standard_normal(200) * 10.0 ** rng.integers(-20, 20, 200)) + [
        0.1,
        -0.0,
        1e16,
        5e-324,
        2.0,
    ]
    text = "\n".join(f"x{i} = {fmt_float(v)}" for i, v in enumerate(values))
    back = tomllib.loads(text)
    for i, v in enumerate(values):
        assert struct.pack("<d", back[f"x{i}"]) == struct.pack("<d", v + 0.0), (
            v,
            fmt_float(v),
        )  # -0.0 as 0.0


@pytest.mark.fast
def test_delaunay_of_a_lattice() -> None:
    """A 6 x 6 lattice: its 60 lattice edges and one diagonal per cell (25), no sliver."""
    pts = shape_offsets("grid", 36, 2, 8.0)
    edges = delaunay_edges_2d(pts)
    lengths = np.sort(_lengths(pts, edges))
    assert len(edges) == 60 + 25
    assert np.allclose(lengths[:60], 8.0) and np.allclose(lengths[60:], 8.0 * math.sqrt(2))


@pytest.mark.fast
def test_3d_delaunay_falls_back_to_knn_and_says_so() -> None:
    gen = generate(27, "grid", "delaunay", 3)
    assert gen.topology_used == "k-nearest:6"
    assert gen.notes and "k-nearest:6" in gen.notes[0]
    assert any(line.startswith("# Note: delaunay in 3-D") for line in gen.text.splitlines())


@pytest.mark.fast
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (
            {"n": 50, "shape": "ring", "topology": "complete"},
            r"neighbours \d+ and \d+ are 127\.4 apart .* not inside R_t = 32",
        ),
        ({"n": 20, "shape": "ring", "topology": "delaunay"}, r"not inside R_t = 32.*convex hull"),
        ({"n": 10, "spacing": 5.0}, r"5 apart in the formation, not outside r_bar = 6"),
        ({"n": 200, "shape": "sphere", "topology": "k-nearest:1", "dim": 3}, r"not connected"),
        ({"n": 10, "shape": "sphere", "dim": 2}, r"--shape sphere needs --dim 3"),
        ({"n": 5, "leader_links": "1,9"}, r"follower 9 does not exist"),
        ({"n": 5, "topology": "k-nearest:x"}, r"K must be a positive integer"),
        (
            {
                "n": 20,
                "shape": "wedge",
                "topology": "k-nearest:3",
                "swap": True,
                "spacing": 8.0,
                "jitter": 1.0,
                "seed": 1,
            },
            r"would start .* long, not under R_t = 32; --swap",
        ),
    ],
)
def test_impossible_requests_fail_clearly(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(GenerateError, match=match):
        generate(**kwargs)


@pytest.mark.processes
def test_cli_new_writes_a_file_and_fails_with_exit_2(formation: Any, tmp_path: Path) -> None:
    out = tmp_path / "big.toml"
    proc = formation(
        "new",
        "--n",
        "30",
        "--shape",
        "wedge",
        "--topology",
        "k-nearest:3",
        "--dim",
        "3",
        "--leader-links",
        "1,2",
        "--seed",
        "4",
        "--name",
        "big",
        "-o",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""
    text = out.read_text()
    assert text.splitlines()[0].startswith("# Generated by: formation new --n 30 --shape wedge")
    sc = load_scenario(out)
    assert sc.n == 30 and sc.dim == 3 and sc.name == "big" and sc.topology.leader_links == (1, 2)
    assert all(f.tau.const[2] == 0.0 for f in sc.followers)  # the wedge is flat in 3-D

    bad = formation("new", "--n", "50", "--shape", "ring", "--topology", "complete")
    assert bad.returncode == 2 and bad.stdout == ""
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("formation: error: ring of 50"), bad.stderr
    assert "not inside R_t = 32" in lines[0]


@pytest.mark.processes
@pytest.mark.parametrize("name", ["ring-20", "sphere-50-3d"])
def test_shipped_generated_scenarios_are_what_their_command_writes(
    formation: Any, name: str, tmp_path: Path
) -> None:
    shipped = SCENARIO_DIR / f"{name}.toml"
    text = shipped.read_text()
    first = text.splitlines()[0]
    prefix = "# Generated by: formation new "
    assert first.startswith(prefix)
    args = first[len(prefix) :].split()
    o = args.index("-o")
    assert args[o + 1] == f"scenarios/{name}.toml"
    (tmp_path / "scenarios").mkdir()
    proc = formation("new", *args, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "scenarios" / f"{name}.toml").read_text() == text
    _check_promises(tomllib.loads(text))


@pytest.mark.fast
@pytest.mark.parametrize("name", ["ring-20", "sphere-50-3d"])
def test_the_one_toml_writer_writes_each_shipped_generated_file_byte_for_byte(name: str) -> None:
    """``contract.scenario.dump`` is the one TOML writer, ``formation new``'s too: a shipped
    generated file, read and written again with its own header (the edges ``EDGES_PER_LINE`` a
    line), is the same bytes. The values are read, not computed, so this holds on every CPU (the
    test above recomputes them, with numpy's sin and cos)."""
    text = (SCENARIO_DIR / f"{name}.toml").read_text()
    comments = [line for line in text.splitlines() if line.startswith("#")]
    assert text.startswith("\n".join(comments) + "\n")  # the header is the top's comment lines
    header = "\n".join(line.removeprefix("#").removeprefix(" ") for line in comments)
    assert dump_scenario(tomllib.loads(text), header, rows_per_line=EDGES_PER_LINE) == text


@pytest.mark.processes
def test_generated_file_runs_with_formation_simulate(formation: Any, tmp_path: Path) -> None:
    out = tmp_path / "g.toml"
    gen = generate(40, "grid", "delaunay", 2, T=1.0)
    out.write_text(gen.text)
    proc = formation("simulate", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    import json

    m = json.loads(proc.stdout.strip().splitlines()[-1])
    assert (
        m["ticks_done"] == 100 and m["collision_ticks"] == 0 and m["out_of_range_edge_ticks"] == 0
    )


@pytest.mark.processes
def test_generated_scenario_runs_distributed_equal_to_the_reference() -> None:
    """``formation run`` (10 processes over Zenoh) of a generated 8-follower scenario."""
    from formation.orchestrator.api import run

    sc = scenario_from_dict(generate(8, "ring", "k-nearest:2", 2, swap=True, T=0.5).raw)
    res = run(sc)
    ref = run_reference(sc).trajectory
    for name in TRAJECTORY_ARRAYS:
        assert np.array_equal(getattr(res.trajectory, name), getattr(ref, name)), name
    assert res.info["messages_dropped"] == 0


# --------------------------------------------------------------------------------------------
# Big swarms are correct too
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_ring_20_no_collision_no_cut_with_ca_and_cp() -> None:
    """The shipped ring-20 (a generated 20-follower ring; 8 neighbour pairs start in each other's
    slots and must pass each other): over the full 60 s, with CA and CP on, no pair ever closer
    than 2r and no link ever cut; without CA the same start collides. (The batch engine is the
    scalar one's bit-equal twin: tests/test_batch_engine.py.)"""
    on = simulate("ring-20", engine="batch").metrics
    assert on.ticks_done == 6000
    assert on.min_pair_distance > 2 * R and on.collision_ticks == 0
    assert on.out_of_range_edge_ticks == 0 and on.link_down_edge_ticks["range"] == 0
    assert on.min_pair_distance < 5.0  # CA was needed: pairs came inside r_out
    off = simulate("ring-20", overrides=["control.ca=false"], engine="batch").metrics
    assert off.collision_ticks > 0 and off.min_pair_distance < 2 * R


@pytest.mark.slow
def test_3d_swarm_of_20_no_collision_no_cut() -> None:
    gen = generate(
        20,
        "sphere",
        "k-nearest:4",
        3,
        swap=True,
        jitter=1.0,
        seed=3,
        leader_links="1,10,20",
        T=20.0,
    )
    on = simulate(scenario_from_dict(gen.raw), engine="batch").metrics
    assert (
        on.min_pair_distance > 2 * R and on.collision_ticks == 0 and on.out_of_range_edge_ticks == 0
    )
    off = simulate(
        scenario_from_dict(gen.raw), overrides=["control.ca=false"], engine="batch"
    ).metrics
    assert off.collision_ticks > 0


@pytest.mark.processes
def test_ring_20_distributed_equals_the_reference() -> None:
    """``formation run`` of the shipped ring-20 (22 processes over Zenoh) over the first 2 s,
    when the swapped pairs pass each other under CA: equal to the reference bit for bit, every
    array and every metric, no message dropped (ring-20's case of tests/test_distributed.py's
    ``test_run_equals_simulate_bit_for_bit``, which leaves it to this run)."""
    from formation.orchestrator.api import run
    from tests.helpers import assert_same_trajectory

    sc = load_scenario("ring-20", ["run.T=2"])
    res = run(sc)
    scalar = run_reference(sc).trajectory
    for name in TRAJECTORY_ARRAYS:
        assert np.array_equal(getattr(res.trajectory, name), getattr(scalar, name)), name
    ref = simulate(sc)  # what test_distributed.py compares with: the engine `auto` picks
    assert_same_trajectory(res.trajectory, ref.trajectory)
    assert res.metrics == ref.metrics
    assert res.info["messages_dropped"] == 0, res.info["messages_dropped_by_cause"]
    assert res.info["ticks_per_s"] > 0 and res.info["startup_s"] > 0
    assert res.metrics.min_pair_distance < 5.0  # CA acted during those 2 s
