"""``formation simulate``: the --json line, the --trajectory file, determinism.

Short runs (``--set run.T=...``) keep these fast; the full runs are in test_claims.py.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from analysis.metrics import compute_metrics
from contract.scenario import load_scenario
from contract.trajectory import TRAJECTORY_ARRAYS, Trajectory
from orchestrator import simulate

JSON_KEYS = {
    "ticks", "min_pair_distance", "min_pair", "collision_ticks", "max_link_length",
    "link_cut_ticks", "final_pos_error", "final_vel_error", "max_control_jump", "wall_s",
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
    assert m["ticks"] == 200
    assert isinstance(m["min_pair"], list) and len(m["min_pair"]) == 2
    assert all(isinstance(x, int) and 1 <= x <= 5 for x in m["min_pair"])
    for key in ("collision_ticks", "link_cut_ticks", "ticks"):
        assert isinstance(m[key], int), (key, m[key])
    for key in ("min_pair_distance", "max_link_length", "final_pos_error", "final_vel_error",
                "max_control_jump", "wall_s"):
        assert isinstance(m[key], float) and np.isfinite(m[key]), (key, m[key])
    assert m["wall_s"] > 0
    # --json prints only the JSON line on stdout
    assert len(proc.stdout.strip().splitlines()) == 1, proc.stdout


def test_human_summary(formation: Any) -> None:
    proc = formation("simulate", "paper-example-1", "--set", "run.T=0.5")
    assert proc.returncode == 0, proc.stderr
    assert "min pair distance" in proc.stdout and "ticks                50" in proc.stdout, proc.stdout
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


def test_trajectory_file_arrays(two_short_runs: tuple[Path, Path, dict[str, Any], dict[str, Any]]) -> None:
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


def test_json_is_the_metrics_of_the_trajectory(
    two_short_runs: tuple[Path, Path, dict[str, Any], dict[str, Any]],
) -> None:
    path, _, m, _ = two_short_runs
    sc = load_scenario("paper-example-2", ["run.T=5"])
    metrics = compute_metrics(Trajectory.load(path), sc).as_dict()
    for key, value in metrics.items():
        assert m[key] == value, f"{key}: --json {m[key]} vs recomputed {value}"


def test_deterministic(two_short_runs: tuple[Path, Path, dict[str, Any], dict[str, Any]]) -> None:
    """The same scenario twice gives identical trajectories, bit for bit; and the CLI's run is
    the in-process API's."""
    a, b, ma, mb = two_short_runs
    api = simulate("paper-example-2", ["run.T=5"]).trajectory
    with np.load(a) as da, np.load(b) as db:
        assert sorted(da.files) == sorted(db.files)
        for key in da.files:
            assert np.array_equal(da[key], db[key]), f"{key} differs between two runs"
            assert np.array_equal(da[key], getattr(api, key)), f"{key} differs from simulate()"
    ma, mb = dict(ma), dict(mb)
    ma.pop("wall_s"), mb.pop("wall_s")
    assert ma == mb
