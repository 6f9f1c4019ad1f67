"""The result row (docs/results.md): strict JSON on every ``--json`` line, failures included, one
schema for every command, the inputs echoed in their real types, the connectivity metrics against
an independent recount, and the flat form for CSV.

Real processes and real files; runs are a few seconds of simulated time.
"""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation.analysis.metrics import connected_ticks, connectivity_metrics
from formation.orchestrator import simulate
from formation.orchestrator.api import INPUT_KEYS, ROW_KEYS, failure_row, flatten_row
from tests import recount
from tests.helpers import no_orphans  # noqa: F401  (autouse: no process left behind)


def _refuse(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def strict_rows(stdout: str) -> list[dict[str, Any]]:
    """Every line of a ``--json`` stdout that is a row, parsed strictly (NaN / Infinity refused)."""
    rows = [json.loads(line, parse_constant=_refuse) for line in stdout.strip().splitlines()]
    assert rows and all(isinstance(r, dict) for r in rows), stdout
    return rows


def last_row(proc: Any) -> dict[str, Any]:
    assert "Traceback" not in proc.stderr, proc.stderr
    row = strict_rows(proc.stdout)[-1]
    assert list(row)[: len(ROW_KEYS)] == list(ROW_KEYS), set(row) ^ set(ROW_KEYS)
    assert row["exit_code"] == proc.returncode, (row["exit_code"], proc.returncode)
    return row


# --------------------------------------------------------------------------------------------
# connectivity, recounted
# --------------------------------------------------------------------------------------------

LOSSY_CP = ("cp-stress", ["run.T=20"], ["loss link=all p=0.3"])  # CP on: the study's case


@pytest.fixture(scope="module")
def lossy() -> Any:
    name, overrides, faults = LOSSY_CP
    return simulate(name, overrides=overrides, faults=faults)


@pytest.mark.fast
def test_connectivity_on_cp_stress_with_loss_is_the_union_find_recount(lossy: Any) -> None:
    """cp-stress with CP and 30 % loss on every link for 20 s: the range cuts links too (CP loses
    them under loss: docs/model.md), so both views count something; each equals a per-tick
    union-find over the link states."""
    traj = lossy.trajectory
    edges = [tuple(map(int, e)) for e in traj.edges]
    want = recount.connectivity(
        traj.link_state.tolist(), edges, lossy.scenario.n, lossy.scenario.run.dt
    )
    assert lossy.metrics.connectivity == want
    rng, every = want["range"], want["any"]
    assert 0 < rng["disconnected_ticks"] < every["disconnected_ticks"], want
    assert rng["edges_ever_down"] < every["edges_ever_down"] == len(edges)
    assert rng["disconnected_s"] == pytest.approx(rng["disconnected_ticks"] * 0.01, abs=1e-9)
    # "range" is exactly d >= R_out (range takes precedence in the link model)
    assert lossy.metrics.link_down_edge_ticks["range"] == lossy.metrics.out_of_range_edge_ticks > 0


@pytest.mark.fast
def test_connectivity_counts_a_graph_apart_by_any_cause() -> None:
    """Small hand-made cases: a path 1-2-3, its middle edge down for ticks 2..4 by a fault and
    at tick 6 by range; a lost endpoint; one follower alone; no edges."""
    edges = np.array([[1, 2], [2, 3]])
    state = np.zeros((8, 2), dtype=np.int8)
    state[2:5, 1] = 2  # fault
    state[6, 1] = 1  # range
    state[7, 0] = 3  # endpoint lost
    got = connectivity_metrics(state, edges, 3, 0.5)
    assert got["range"] == {
        "disconnected_ticks": 1,
        "disconnected_s": 0.5,
        "edges_ever_down": 1,
        "longest_down_ticks": 1,
        "longest_down_s": 0.5,
        "longest_down_edge": [2, 3],
        "longest_down_from_tick": 6,
    }
    assert got["any"] == {
        "disconnected_ticks": 5,
        "disconnected_s": 2.5,
        "edges_ever_down": 2,
        "longest_down_ticks": 3,
        "longest_down_s": 1.5,
        "longest_down_edge": [2, 3],
        "longest_down_from_tick": 2,
    }
    assert connected_ticks(np.ones((3, 0), dtype=bool), np.zeros((0, 2), dtype=np.int64), 1).all()
    assert not connected_ticks(
        np.ones((3, 0), dtype=bool), np.zeros((0, 2), dtype=np.int64), 2
    ).any()
    # a long path whose edges come up one by one: label propagation needs many rounds
    n = 40
    path = np.array([[i, i + 1] for i in range(1, n)])
    up = np.tril(np.ones((n, n - 1), dtype=bool), k=-1)  # at tick k the first k edges are up
    assert connected_ticks(up, path, n).tolist() == [k == n - 1 for k in range(n)]


# --------------------------------------------------------------------------------------------
# strict JSON, every command, failures included
# --------------------------------------------------------------------------------------------


@pytest.mark.processes
def test_a_one_follower_run_has_null_not_infinity(formation: Any, tmp_path: Path) -> None:
    gen = formation("new", "--n", "1", "--T", "0.5")
    assert gen.returncode == 0, gen.stderr
    (tmp_path / "one.toml").write_text(gen.stdout)
    row = last_row(formation("simulate", str(tmp_path / "one.toml"), "--json"))
    assert (
        row["min_pair_distance"] is None
        and row["min_pair"] is None
        and row["min_pair_tick"] is None
    )
    assert row["max_link_length"] is None and row["n"] == 1 and row["exit_code"] == 0
    assert row["connectivity"]["any"]["disconnected_ticks"] == 0  # one follower is connected
    human = formation("simulate", str(tmp_path / "one.toml"))
    assert human.returncode == 0 and "one follower: no pair" in human.stdout, (
        human.stdout + human.stderr
    )


@pytest.mark.processes
@pytest.mark.parametrize(
    ("args", "code", "in_error"),
    [
        (("simulate", "--bogus"), 2, "unrecognized arguments: --bogus"),
        (
            ("simulate", "no-such-scenario", "--set", "run.T=1"),
            2,
            "neither a file nor a shipped scenario",
        ),
        (("simulate", "--set", "run.dt=-1"), 2, "run.dt"),
        (("simulate", "--fault", "cut link=1-9"), 2, "1-9 is not a link"),
        (("run", "--set", "run.T=x"), 2, "run.T"),
        (("report", "/nonexistent/run.mcap"), 2, "no such file"),
        (("info", "/nonexistent/run.mcap"), 2, "no such file"),
    ],
    ids=["flag", "scenario", "value", "fault", "run-value", "report", "info"],
)
def test_a_failure_still_prints_its_row(
    formation: Any, args: tuple[str, ...], code: int, in_error: str
) -> None:
    proc = formation(*args, "--json")
    assert proc.returncode == code, proc.stderr
    row = last_row(proc)
    assert row["command"] == args[0] and in_error in row["error"], row["error"]
    assert "\n" not in row["error"] and in_error in proc.stderr
    assert row["ticks_done"] is None and row["connectivity"] is None and row["version"]
    if args[0] == "simulate" and "--set" in args:
        assert row["overrides"] == [args[args.index("--set") + 1]]


@pytest.mark.processes
def test_a_run_that_does_not_join_prints_its_row(formation: Any) -> None:
    """A follower that is to be started by hand and never is: exit 3, the row says why, with the
    inputs and the run id."""
    proc = formation(
        "run",
        "paper-example-1",
        "--set",
        "run.T=1",
        "--manual",
        "2",
        "--listen",
        "tcp/127.0.0.1:0",
        "--join-timeout",
        "1",
        "--no-record",
        "--json",
        "--fault",
        "loss link=1-2 p=0.5",
    )
    assert proc.returncode == 3, proc.stderr
    row = last_row(proc)
    assert (
        row["mode"] == "run"
        and "agent 2" in row["error"]
        and row["run_id"].startswith("paper-example-1-")
    )
    # the processes' logs of a failed run are kept, and said where
    logs = Path(row["logs"])
    assert f"the processes' logs: {logs}" in proc.stderr
    assert (
        (logs / "world.log").is_file()
        and (logs / "leader.log").is_file()
        and (logs / "agent-1.log").is_file()
    )
    shutil.rmtree(logs.parent)  # the --no-record run's temporary directory
    assert row["ticks_done"] == 0 and row["min_pair_distance"] is None  # it made no tick
    assert row["overrides"] == ["run.T=1"] and row["seed"] == 0 and row["T"] == 1.0
    assert row["faults"] == [
        {
            "index": 1,
            "kind": "loss",
            "t0": 0.0,
            "t1": None,
            "links": [[1, 2]],
            "followers": [],
            "leader": [],
            "p": 0.5,
            "p_good_to_bad": 0.0,
            "p_bad_to_good": 1.0,
            "loss_good": 0.0,
            "loss_bad": 1.0,
            "ticks": 0,
            "role": "agent",
            "duration": 0.0,
            "sigma_p": 0.0,
            "sigma_v": 0.0,
        }
    ]


@pytest.mark.processes
def test_an_aborted_simulation_carries_its_result(formation: Any) -> None:
    proc = formation(
        "simulate",
        "paper-example-1",
        "--set",
        "run.T=2",
        "--fault",
        "kill follower=3 t=1",
        "--json",
    )
    assert proc.returncode == 4, proc.stderr
    row = last_row(proc)
    assert (
        row["ticks_done"] == 100
        and row["ticks"] == 200
        and "follower 3 lost at tick 100" in row["error"]
    )
    assert isinstance(row["min_pair_distance"], float) and row["aborted"]


# --------------------------------------------------------------------------------------------
# the Python side: failure_row, flatten_row
# --------------------------------------------------------------------------------------------


@pytest.mark.fast
def test_failure_row_and_flatten_row(lossy: Any) -> None:
    row = failure_row(
        None, "run", "run", 3, "not joined after 1 s:\n agent 2", scenario="x.toml", seed=4
    )
    assert (
        row["error"] == "not joined after 1 s: agent 2"
        and row["scenario"] == "x.toml"
        and row["seed"] == 4
    )
    assert all(row[k] is None for k in INPUT_KEYS if k not in ("scenario", "seed"))
    with pytest.raises(TypeError):
        failure_row(None, "run", "run", 3, "x", colour="red")
    flat = flatten_row(lossy.row())
    assert (
        flat["connectivity.range.disconnected_ticks"]
        == lossy.metrics.connectivity["range"]["disconnected_ticks"]
    )
    assert flat["link_down_edge_ticks.fault"] == lossy.metrics.link_down_edge_ticks["fault"]
    assert json.loads(flat["faults"])[0]["p"] == 0.3 and flat["overrides"] == '["run.T=20"]'
    assert all(v is None or isinstance(v, (str, int, float, bool)) for v in flat.values())
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(flat))
    writer.writeheader()
    writer.writerow(flat)
    back = next(csv.DictReader(io.StringIO(buf.getvalue())))
    assert (
        back["min_pair_distance"] == repr(lossy.metrics.min_pair_distance) and back["run_id"] == ""
    )


# --------------------------------------------------------------------------------------------
# formation --version; Theorem 1's conditions
# --------------------------------------------------------------------------------------------


@pytest.mark.processes
def test_version_prints_the_build(formation: Any) -> None:
    from formation.contract.version import build_info

    proc = formation("--version")
    assert proc.returncode == 0, proc.stderr
    b = build_info()
    assert proc.stdout == f"formation {b.version} (commit {b.commit[:12]}, sources {b.sources})\n"


@pytest.mark.fast
@pytest.mark.parametrize(
    "name",
    [
        "paper-example-1",
        "paper-example-2",
        "cp-stress",
        "cp-permanent",
        "faults-partition",
        "faults-loss",
        "faults-crash",
        "ring-20",
        "sphere-50-3d",
    ],
)
def test_shipped_scenarios_meet_theorem1(name: str) -> None:
    from formation.analysis.theorem import check_theorem1
    from formation.contract.scenario import load_scenario

    got = check_theorem1(load_scenario(name))
    assert got.holds and got.why is None, got


@pytest.mark.fast
def test_sup_u0_of_example_2_is_its_peak() -> None:
    """u0 = [0, 0.2 sin t + 0.02, 0.5 sin t + 0.1]: largest at sin t = 1, sqrt(0.22^2 + 0.6^2)."""
    from formation.analysis.theorem import sup_u0
    from formation.contract.scenario import load_scenario

    xi = sup_u0(load_scenario("paper-example-2").leader.input)
    assert xi == pytest.approx(math.sqrt(0.22**2 + 0.6**2), abs=1e-15) and f"{xi:.4f}" == "0.6391"
    sampled = max(
        math.hypot(0.2 * math.sin(t / 1000) + 0.02, 0.5 * math.sin(t / 1000) + 0.1)
        for t in range(7000)
    )
    assert sampled <= xi < sampled + 1e-6


@pytest.mark.processes
def test_outside_theorem1_warns_once_and_runs(formation: Any) -> None:
    """Example 2 with k3 = 0.5 < sup ||u0||: one line on stderr with the numbers, the row's
    theorem1 says why, and the run goes ahead; the paper's examples print no such line."""
    proc = formation(
        "simulate",
        "paper-example-2",
        "--set",
        "run.T=0.2",
        "--set",
        "control.k3=0.5",
        "--set",
        "control.eps2=0.6",
        "--json",
    )
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if "Theorem 1" in line]
    assert len(lines) == 1 and "k3 = 0.5 is not > sup ||u0|| = 0.6391" in lines[0], proc.stderr
    assert "eps2 = 0.6 is not > sup ||u0|| = 0.6391" in lines[0]
    row = last_row(proc)
    assert (
        row["theorem1"]["holds"] is False
        and "k3 = 0.5" in row["theorem1"]["why"]
        and row["ticks_done"] == 20
    )
    for name in ("paper-example-1", "paper-example-2"):
        ok = formation("simulate", name, "--set", "run.T=0.1", "--json")
        assert ok.returncode == 0 and "Theorem" not in ok.stderr, ok.stderr
        assert last_row(ok)["theorem1"]["holds"] is True
