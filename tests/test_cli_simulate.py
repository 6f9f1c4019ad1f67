"""``formation simulate``: the --json line, the --trajectory file, determinism.

Short runs (``--set run.T=...``) keep these fast; the full runs are in test_claims.py.
"""

from __future__ import annotations

import json
import math
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation.contract.fingerprint import platform_info
from formation.contract.scenario import SCENARIO_DIR, load_scenario
from formation.contract.trajectory import TRAJECTORY_ARRAYS
from formation.contract.version import build_info
from formation.orchestrator import simulate
from formation.orchestrator.api import BUILD_KEYS, INPUT_KEYS, ROW_KEYS
from tests import recount as rc

pytestmark = pytest.mark.processes

JSON_KEYS = {
    "ticks_done",
    "min_pair_distance",
    "min_pair",
    "collision_ticks",
    "max_link_length",
    "out_of_range_edge_ticks",
    "final_pos_error",
    "final_vel_error",
    "max_control_jump",
    "wall_s",
}


def _json_line(proc: Any) -> dict[str, Any]:
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    last = proc.stdout.strip().splitlines()[-1]
    obj = json.loads(last)
    assert isinstance(obj, dict), last
    return obj


def test_json_line(formation: Any) -> None:
    proc = formation("simulate", "paper-example-1", "--set", "run.T=2", "--json")
    m = _json_line(proc)
    assert JSON_KEYS <= set(m), f"missing keys: {JSON_KEYS - set(m)}"
    assert m["ticks"] == m["ticks_done"] == 200
    assert isinstance(m["min_pair"], list) and len(m["min_pair"]) == 2
    assert all(isinstance(x, int) and 1 <= x <= 5 for x in m["min_pair"])
    for key in ("collision_ticks", "out_of_range_edge_ticks", "ticks_done"):
        assert isinstance(m[key], int), (key, m[key])
    for key in (
        "min_pair_distance",
        "max_link_length",
        "final_pos_error",
        "final_vel_error",
        "max_control_jump",
        "wall_s",
    ):
        assert isinstance(m[key], float) and np.isfinite(m[key]), (key, m[key])
    assert m["wall_s"] > 0
    # the inputs, echoed in their real types; the build; the outcome
    assert {k: m[k] for k in INPUT_KEYS} == {
        "scenario": "paper-example-1",
        "source": str(Path(__file__).parents[1] / "scenarios" / "paper-example-1.toml"),
        "seed": 0,
        "overrides": ["run.T=2"],
        "faults": [],
        "dt": 0.01,
        "T": 2.0,
        "ticks": 200,
        "n": 5,
        "dim": 2,
        "links": "emulated",
    }
    assert {k: m[k] for k in BUILD_KEYS} == build_info().as_dict()
    assert m["platform"] == platform_info().as_dict()  # where these numbers were computed
    assert (m["schema"], m["command"], m["mode"], m["exit_code"], m["error"]) == (
        "formation.result/1",
        "simulate",
        "simulate",
        0,
        None,
    )
    # --json prints only the JSON line on stdout
    assert len(proc.stdout.strip().splitlines()) == 1, proc.stdout


def test_human_summary(formation: Any) -> None:
    proc = formation("simulate", "paper-example-1", "--set", "run.T=0.5")
    assert proc.returncode == 0, proc.stderr
    assert "min pair distance" in proc.stdout and "ticks                50" in proc.stdout, (
        proc.stdout
    )
    with pytest.raises(json.JSONDecodeError):
        json.loads(proc.stdout.strip().splitlines()[-1])


def _run_with_trajectory(formation: Any, path: Path, *args: str) -> dict[str, Any]:
    proc = formation("simulate", *args, "--json", "--trajectory", str(path))
    m = _json_line(proc)
    assert f"trajectory: {path}" in proc.stderr
    assert path.exists()
    return m


SHORT = ("paper-example-2", "--set", "run.T=5")


@pytest.fixture(scope="module")
def two_short_runs(
    tmp_path_factory: pytest.TempPathFactory, formation: Any
) -> tuple[Path, Path, dict[str, Any], dict[str, Any]]:
    """paper-example-2 for 5 s (500 ticks, the k3 sign terms at work) written twice by the CLI."""
    base = tmp_path_factory.mktemp("traj")
    a, b = base / "a.npz", base / "nested" / "b.npz"
    ma = _run_with_trajectory(formation, a, *SHORT)
    mb = _run_with_trajectory(formation, b, *SHORT)
    return a, b, ma, mb


def test_trajectory_file_arrays(
    two_short_runs: tuple[Path, Path, dict[str, Any], dict[str, Any]],
) -> None:
    path, _, m, _ = two_short_runs
    K, N, dim = 500, 5, 3
    assert m["ticks"] == K
    with np.load(path) as data:
        assert set(TRAJECTORY_ARRAYS) <= set(data.files), data.files
        shapes = {k: data[k].shape for k in data.files}
        assert shapes["t"] == (K + 1,)
        for key in ("p", "v", "p0hat", "v0hat"):
            assert shapes[key] == (K + 1, N, dim), (key, shapes[key])
        assert shapes["u"] == (K, N, dim)
        assert shapes["p0"] == (K + 1, dim) and shapes["v0"] == (K + 1, dim)
        for key in TRAJECTORY_ARRAYS:
            assert data[key].dtype == np.float64, (key, data[key].dtype)
            assert np.all(np.isfinite(data[key])), key
        np.testing.assert_allclose(data["t"], np.arange(K + 1) * 0.01, rtol=0, atol=1e-12)
        # the initial state is the scenario's; estimators start at 0
        sc = load_scenario("paper-example-2")
        np.testing.assert_array_equal(data["p"][0], [f.p for f in sc.followers])
        np.testing.assert_array_equal(data["v"][0], [f.v for f in sc.followers])
        assert not data["p0hat"][0].any() and not data["v0hat"][0].any()
        # Euler steps: p[k+1] = p[k] + dt v[k], v[k+1] = v[k] + dt u[k]
        np.testing.assert_array_equal(data["p"][1:], data["p"][:-1] + 0.01 * data["v"][:-1])
        np.testing.assert_array_equal(data["v"][1:], data["v"][:-1] + 0.01 * data["u"])


# --------------------------------------------------------------------------------------------
# The --json figures, recounted from the trajectory file without the code that computed them
# --------------------------------------------------------------------------------------------
#
# Every figure below is recomputed from the raw ``.npz`` arrays with plain Python loops, from
# its definition in docs/model.md ("Metrics") and docs/faults.md ("Metrics", "What a process
# fault means"), with the scenario's numbers written out here (docs/model.md: r = 1, R_out = 39,
# the default topology): no compute_metrics, pair_metrics, Trajectory, link model or offset code.

EDGES = [(1, 2), (1, 3), (2, 3), (2, 4), (3, 5), (4, 5)]
TWO_R, R_OUT, DT = 2.0, 39.0, 0.01


def _dist(a: list[float], b: list[float]) -> float:
    acc = 0.0
    for x, y in zip(a, b, strict=False):
        acc += (y - x) * (y - x)
    return math.sqrt(acc)


def _norm(x: list[float]) -> float:
    return _dist([0.0] * len(x), x)


def recount(
    data: Any, tau_p: Any, tau_v: Any, link_state: list[list[int]] | None = None
) -> dict[str, Any]:
    """The metrics of docs/model.md from the arrays of a trajectory file, by brute force.

    ``tau_p(t)``, ``tau_v(t)``: the offsets (lists of N vectors); ``link_state``: the expected
    state of every edge at every tick (0 up, 1 range, 2 a link fault, 3 an endpoint lost), else
    all from range."""
    p, p0, v, v0, u = (data[k].tolist() for k in ("p", "p0", "v", "v0", "u"))
    K, n = len(u), len(p[0])
    best, best_pair, best_tick, collisions = math.inf, [0, 0], 0, 0
    max_link, cut = 0.0, 0
    for k in range(K + 1):
        close = False
        for i in range(n):
            for j in range(i + 1, n):
                d = _dist(p[k][i], p[k][j])
                if d < best:
                    best, best_pair, best_tick = d, [i + 1, j + 1], k
                close = close or d < TWO_R
        collisions += close
        for a, b in EDGES:
            d = _dist(p[k][a - 1], p[k][b - 1])
            max_link = max(max_link, d)
            cut += d >= R_OUT
    T = K * DT
    taus_p, taus_v = tau_p(T), tau_v(T)
    pos = sum(
        _norm([p[K][i][c] - p0[K][c] - taus_p[i][c] for c in range(len(p0[K]))]) for i in range(n)
    )
    vel = sum(
        _norm([v[K][i][c] - v0[K][c] - taus_v[i][c] for c in range(len(v0[K]))]) for i in range(n)
    )
    jump = 0.0
    for k in range(K - 1):
        for i in range(n):
            for c in range(len(u[k][i])):
                jump = max(jump, abs(u[k + 1][i][c] - u[k][i][c]))
    if link_state is None:
        link_state = [
            [int(_dist(p[k][a - 1], p[k][b - 1]) >= R_OUT) for a, b in EDGES] for k in range(K + 1)
        ]
    down = {"range": 0, "fault": 0, "endpoint_lost": 0}
    for row in link_state:
        for s in row:
            if s:
                down[("range", "fault", "endpoint_lost")[s - 1]] += 1
    # the end of the run, and the window (by default the whole run: docs/results.md)
    p0hat = data["p0hat"].tolist()
    est = [
        sum(_norm([p0hat[k][i][c] - p0[k][c] for c in range(len(p0[k]))]) for i in range(n))
        for k in range(K + 1)
    ]
    errs_p, errs_v = [], []
    for k in range(K + 1):
        tp, tv = tau_p(k * DT), tau_v(k * DT)
        m = len(p0[k])
        errs_p.append(
            sum(_norm([p[k][i][c] - p0[k][c] - tp[i][c] for c in range(m)]) for i in range(n))
        )
        errs_v.append(
            sum(_norm([v[k][i][c] - v0[k][c] - tv[i][c] for c in range(m)]) for i in range(n))
        )
    first = K - max(1, round(K * 0.5))  # the last half: least squares of sum ||e_p|| against t
    ts = [k * DT for k in range(first, K + 1)]
    ys = errs_p[first:]
    t_mean, y_mean = sum(ts) / len(ts), sum(ys) / len(ys)
    slope = sum((t - t_mean) * (y - y_mean) for t, y in zip(ts, ys, strict=False)) / sum(
        (t - t_mean) ** 2 for t in ts
    )
    return {
        "schema": "formation.result/1",
        "command": "simulate",
        "mode": "simulate",
        "exit_code": 0,
        "error": None,
        "ticks_done": K,
        "min_pair_distance": best,
        "min_pair": best_pair,
        "min_pair_tick": best_tick,
        "collision_ticks": collisions,
        "max_link_length": max_link,
        "out_of_range_edge_ticks": cut,
        "final_pos_error": pos,
        "final_vel_error": vel,
        "max_control_jump": jump,
        "link_down_edge_ticks": down,
        "leader_link_down_ticks": 0,
        "connectivity": rc.connectivity(link_state, EDGES, n, DT),
        "followers_lost": [],
        "followers_rejoined": [],
        "estimator_reconverge_s": [],
        "estimator_error_final": est[K],
        "pos_error_trend": slope,
        "pos_error_growing": slope * (ts[-1] - ts[0]) > 0.1 * y_mean,
        "window": {
            "from_s": 0.0,
            "to_s": round(K * DT, 9),
            "min_pair_distance": best,
            "min_pair": best_pair,
            "min_pair_tick": best_tick,
            "collision_ticks": collisions,
            "max_link_length": max_link,
            "out_of_range_edge_ticks": cut,
            "max_pos_error": max(errs_p),
            "max_vel_error": max(errs_v),
            "max_estimator_error": max(est),
        },
        "aborted": None,
        "engine": "scalar",  # 5 followers: --engine auto runs the scalar engine (docs/scaling.md)
    }


# the row's keys a recount does not give: the inputs (test_json_line checks them), the build, the
# wall time; every other key of a simulate row is null (it is about a distributed run)
NOT_RECOUNTED = {*INPUT_KEYS, *BUILD_KEYS, "platform", "wall_s", "theorem1"}


def assert_reported(reported: dict[str, Any], want: dict[str, Any], elapsed: float) -> None:
    """Every key of the --json line equals its recount (floats to 1e-12), nothing unchecked."""
    assert list(reported) == list(ROW_KEYS), set(reported) ^ set(ROW_KEYS)
    for key in set(ROW_KEYS) - set(want) - NOT_RECOUNTED:
        assert reported[key] is None, (key, reported[key])
    assert_same_figures(reported, want)
    assert 0 < reported["wall_s"] < elapsed, (reported["wall_s"], elapsed)


def assert_same_figures(got: dict[str, Any], want: dict[str, Any]) -> None:
    """Each figure of ``want`` in ``got``: floats to 1e-12 (a trend, a difference of sums, also
    to 1e-12 absolute), nested objects (``window``) key by key, the rest equal."""
    for key, value in want.items():
        if isinstance(value, float):
            tol = 1e-12 if key == "pos_error_trend" else 0
            assert got[key] == pytest.approx(value, rel=1e-12, abs=tol), (key, got[key], value)
        elif isinstance(value, dict) and key == "window":
            assert set(got[key]) == set(value), key
            assert_same_figures(got[key], value)
        else:
            assert got[key] == value, (key, got[key], value)


S3 = math.sqrt(3.0)
EX2_BASE = [(0, 0, 0), (0, 8, -6), (-4 * S3, -4, -6), (4 * S3, -4, -6), (0, 0, -12)]
EX2_DIRS = [(0, 0, 0), (0, 1, 0), (-S3 / 2, -0.5, 0), (S3 / 2, -0.5, 0), (0, 0, 0)]


def ex2_tau_p(t: float) -> list[list[float]]:
    """docs/model.md, Example 2: tau_p(t) = tau_p(0) + 2 sin(0.5 t) w, tau_v(t) = cos(0.5 t) w."""
    return [
        [b + 2 * math.sin(0.5 * t) * w for b, w in zip(base, d, strict=False)]
        for base, d in zip(EX2_BASE, EX2_DIRS, strict=False)
    ]


def ex2_tau_v(t: float) -> list[list[float]]:
    return [[math.cos(0.5 * t) * w for w in d] for d in EX2_DIRS]


def test_json_is_the_metrics_of_the_trajectory(
    formation: Any,
    tmp_path: Path,
) -> None:
    """paper-example-2 for 5 s (3-D, breathing offsets, no faults): every figure recounted."""
    path = tmp_path / "ex2.npz"
    start = time.perf_counter()
    m = _run_with_trajectory(formation, path, *SHORT)
    elapsed = time.perf_counter() - start
    with np.load(path) as data:
        want = recount(data, ex2_tau_p, ex2_tau_v)
        assert not np.any(data["link_state"]), "no link goes down in this run"
    assert_reported(m, want, elapsed)
    assert want["ticks_done"] == 500 and want["collision_ticks"] == 0


FAULTY_SET = ["control.ca=false", "control.cp=false", "run.T=6", "run.on_agent_loss=continue"]
FAULTY_FAULTS = [
    "cut link=4-5 t0=0.5 t1=1",
    "kill follower=5 t=2",
    "restart follower=5 t=3",
    "partition group=1 t0=3.5 t1=4",
]
CUT, LOST, PARTITION = range(50, 100), range(200, 300), range(350, 400)  # their ticks, by hand
FAULTY = (
    "cp-stress",
    *(x for o in FAULTY_SET for x in ("--set", o)),
    *(x for f in FAULTY_FAULTS for x in ("--fault", f)),
)


def faulty_expected(data: Any, cause: str) -> dict[str, Any]:
    """The figures of the FAULTY run recounted from its arrays (``data``: name -> array), after
    checking its link states and its ``active`` mask against their definitions (docs/faults.md:
    range first, then a link fault, then a lost end; a killed follower is out from its kill tick
    until its restart tick). ``cause``: the loss cause as reported (it must name the kill)."""
    raw = tomllib.loads((SCENARIO_DIR / "cp-stress.toml").read_text())
    taus = [f["tau"] for f in raw["followers"]]
    p = data["p"].tolist()
    K = len(p) - 1
    state = []
    for k in range(K + 1):
        row = []
        for a, b in EDGES:
            if _dist(p[k][a - 1], p[k][b - 1]) >= R_OUT:
                row.append(1)
            elif (k in CUT and (a, b) == (4, 5)) or (k in PARTITION and (a == 1) != (b == 1)):
                row.append(2)
            elif k in LOST and 5 in (a, b):
                row.append(3)
            else:
                row.append(0)
        state.append(row)
    assert data["link_state"].tolist() == state
    assert data["active"].tolist() == [
        [not (k in LOST and i == 4) for i in range(5)] for k in range(K + 1)
    ]
    want = recount(data, lambda t: taus, lambda t: [[0.0, 0.0]] * 5, state)
    assert "kill" in cause, cause
    want["followers_lost"] = [{"follower": 5, "tick": 200, "cause": cause}]
    want["followers_rejoined"] = [{"follower": 5, "tick": 300}]
    want["estimator_reconverge_s"] = [reconvergence(data, fault=4, start=350, heal=400)]
    # the case exercises what it should
    assert want["collision_ticks"] > 0 and want["out_of_range_edge_ticks"] > 0
    assert all(want["link_down_edge_ticks"][c] > 0 for c in ("range", "fault", "endpoint_lost")), (
        want["link_down_edge_ticks"]
    )
    assert want["connectivity"]["range"]["disconnected_ticks"] > 0  # the range splits the graph
    assert sorted(map(str, want["estimator_reconverge_s"][0]["reconverge_s"].values())) == [
        "0.0",
        "0.83",
        "None",
        "None",
        "None",
    ]
    return want


def test_json_under_faults_is_the_recount_of_the_trajectory(formation: Any, tmp_path: Path) -> None:
    """cp-stress without CA and CP for 6 s, with a cut, a kill and its restart and a healing
    partition: collisions, range cuts and every cause of a down link happen; each figure, the
    link states and the re-convergence of the estimators are recounted from their definitions."""
    path = tmp_path / "faulty.npz"
    start = time.perf_counter()
    m = _run_with_trajectory(formation, path, *FAULTY)
    elapsed = time.perf_counter() - start
    with np.load(path) as data:
        want = faulty_expected(data, m["followers_lost"][0]["cause"])
    assert_reported(m, want, elapsed)


def reconvergence(data: Any, fault: int, start: int, heal: int) -> dict[str, Any]:
    """docs/faults.md: per follower, the time from the heal until ||p0hat_i - p0|| + ||v0hat_i -
    v0|| is back, for good, under its band (twice its largest error over the second before t0,
    or the ticks before it if the run is younger, at least 0.1); 0 if it never leaves it, None if
    it is not back by the end."""
    ph, vh, p0, v0 = (data[k].tolist() for k in ("p0hat", "v0hat", "p0", "v0"))
    K, n = len(p0) - 1, len(ph[0])
    err = [
        [_dist(ph[k][i], p0[k]) + _dist(vh[k][i], v0[k]) for i in range(n)] for k in range(K + 1)
    ]
    second = round(1.0 / DT)
    out: dict[str, Any] = {
        "fault": fault,
        "healed_at_s": heal * DT,
        "max_error_during": {},
        "band_before": {},
        "reconverge_s": {},
    }
    for i in range(n):
        before = [err[k][i] for k in range(max(0, start - second), start)]
        band = max(0.1, 2.0 * max(before)) if before else 0.1
        above = [k for k in range(heal, K + 1) if err[k][i] >= band]
        if not above:
            back: float | None = 0.0
        else:
            back = None if above[-1] == K else round((above[-1] + 1 - heal) * DT, 9)
        during = max(err[k][i] for k in range(start, heal + 1))
        out["max_error_during"][str(i + 1)] = round(during, 6)
        out["band_before"][str(i + 1)] = round(band, 6)
        out["reconverge_s"][str(i + 1)] = back
    return out


def test_deterministic(two_short_runs: tuple[Path, Path, dict[str, Any], dict[str, Any]]) -> None:
    """The same scenario twice gives identical trajectories, bit for bit; and the CLI's run is
    the in-process API's."""
    a, b, ma, mb = two_short_runs
    api = simulate("paper-example-2", overrides=["run.T=5"]).trajectory
    with np.load(a) as da, np.load(b) as db:
        assert sorted(da.files) == sorted(db.files)
        for key in da.files:
            assert np.array_equal(da[key], db[key]), f"{key} differs between two runs"
            if (
                key != "meta"
            ):  # the file's scenario and events (docs/logs.md, report), not an array of the run
                assert np.array_equal(da[key], getattr(api, key)), f"{key} differs from simulate()"
        assert "meta" in da.files
    ma, mb = dict(ma), dict(mb)
    ma.pop("wall_s"), mb.pop("wall_s")
    assert ma == mb


# --------------------------------------------------------------------------------------------
# --engine auto | scalar | batch (and its aliases --fast, --no-fast)
# --------------------------------------------------------------------------------------------

ENGINE_RUN = ("ring-20", "--set", "run.T=1")  # 20 followers: auto takes the batch engine


@pytest.fixture(scope="module")
def scalar_ring20() -> Any:
    """``ENGINE_RUN`` in this process with the scalar engine: what every spelling must print."""
    return simulate("ring-20", overrides=["run.T=1"], engine="scalar")


@pytest.mark.parametrize(
    ("flags", "engine"),
    [
        ((), "batch"),
        (("--engine", "auto"), "batch"),
        (("--engine", "batch"), "batch"),
        (("--engine", "scalar"), "scalar"),
        (("--fast",), "batch"),
        (("--no-fast",), "scalar"),
        (("--fast", "--engine", "scalar"), "scalar"),
        (("--engine", "scalar", "--fast"), "batch"),
    ],
    ids=[
        "none",
        "auto",
        "batch",
        "scalar",
        "--fast",
        "--no-fast",
        "last-wins-engine",
        "last-wins-alias",
    ],
)
def test_engine_flag_and_aliases(
    formation: Any,
    tmp_path: Path,
    flags: tuple[str, ...],
    engine: str,
    scalar_ring20: Any,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Each spelling runs the engine it names (``engine`` in --json, ``batch engine`` in the title);
    the figures and every array of the --trajectory file are the scalar engine's, bit for bit.
    The --json run is the real command; the human one goes through the CLI's entry point in this
    process (``formation.cli.main.main``, what the console script calls: the same parser)."""
    from formation.cli.main import main

    traj = tmp_path / "run.npz"
    m = _run_with_trajectory(formation, traj, *ENGINE_RUN, *flags)
    assert m.pop("engine") == engine
    capsys.readouterr()
    assert main(["simulate", *ENGINE_RUN, *flags]) == 0
    title = capsys.readouterr().out.splitlines()[0]
    batch = ", batch engine" if engine == "batch" else ""
    assert title == f"formation simulate ring-20 (in-process reference{batch})"
    want = scalar_ring20
    got = want.row()
    assert got.pop("engine") == "scalar"
    for summary in (m, got):
        summary.pop("wall_s")
    assert m == got
    with np.load(traj) as data:
        for key in TRAJECTORY_ARRAYS:
            assert data[key].tobytes() == getattr(want.trajectory, key).tobytes(), key


@pytest.mark.parametrize("flags", [("--engine", "warp"), ("--engine",), ("--engine", "Batch")])
def test_bad_engine_name_is_one_line_exit_2(formation: Any, flags: tuple[str, ...]) -> None:
    proc = formation("simulate", "paper-example-1", "--set", "run.T=0.1", *flags)
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr and proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--engine" in lines[0], proc.stderr
    if len(flags) == 2:
        assert repr(flags[1]) in lines[0] and "auto" in lines[0] and "scalar" in lines[0], lines[0]
