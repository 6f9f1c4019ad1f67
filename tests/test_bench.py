"""``formation bench --scale`` (a smoke test at N = 3: it runs, plots and reports; the figures
are docs/benchmarks.md's). After the test no process of the project is left (``no_orphans``)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.helpers import formation, no_orphans  # noqa: F401 - no_orphans is an autouse fixture

pytestmark = pytest.mark.processes


def test_bench_scale_writes_the_png_and_one_json_line_with_the_documented_keys(
    tmp_path: Path,
) -> None:
    png = tmp_path / "scale.png"
    res = formation(
        "bench",
        "--scale",
        "--n",
        "3",
        "--ticks",
        "50",
        "--repeat",
        "2",
        "--json",
        "--png",
        png,
        timeout_s=180,
    )
    assert "Traceback" not in res.stderr, res.stderr
    assert res.returncode == 0, res.stderr
    assert png.stat().st_size > 1000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    line = json.loads(res.stdout.strip().splitlines()[-1])
    assert line["n"] == [3] and line["errors"] == {} and line["clean"] == {"3": True}
    assert (
        line["repeat"] == 2 and "run (50 ticks) #2" in res.stderr
    )  # floors and run in turn, twice
    assert "neighbour floor (50 ticks) #2" in res.stderr
    for key in (
        "ticks_per_s",
        "floor_ticks_per_s",
        "neighbour_floor_ticks_per_s",
        "ratio",
        "neighbour_ratio",
        "startup_s",
        "total_rss_mb",
        "cpu_per_follower_tick_us",
    ):
        assert (line[key]["3"] or 0) > 0, (key, line[key], line)
    assert set(line["targets"]) == {
        "N = 100 starts, runs 1,000 ticks and shuts down cleanly",
        "ticks/s >= 0.75 x neighbour floor at every N",
        "startup < 10 s at N = 100",
    }
    assert line["targets"]["startup < 10 s at N = 100"]["met"] is None  # N = 100 not measured
    assert "total RSS MB" in res.stdout


def test_bench_measures_the_recordings_cost_at_n_5_beside_the_plain_run() -> None:
    """``formation bench --n 5``: the floors, the run and the same run recorded (every message in
    the log, or the bench fails); the cost is 1 - recorded / plain ticks/s, and its target is
    judged (a smoke test: 100 ticks say nothing of the figure itself)."""
    res = formation("bench", "--n", "5", "--ticks", "100", "--json", timeout_s=180)
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr
    assert "N = 5: run, recorded (100 ticks)" in res.stderr
    line = json.loads(res.stdout.strip().splitlines()[-1])
    plain, recorded = line["ticks_per_s"]["5"], line["recorded_ticks_per_s"]["5"]
    assert plain > 0 and recorded > 0
    assert line["recording_cost_pct"]["5"] == round(100.0 * (1.0 - recorded / plain), 1)
    assert line["recording_cost_pct_each"]["5"] == [line["recording_cost_pct"]["5"]]  # one repeat
    target = "recording costs <= 10 % of ticks/s at N = 5 (median of the repeats)"
    met = line["targets_met"][target]
    assert met is (line["recording_cost_pct"]["5"] <= 10.0)
    assert target in res.stdout
