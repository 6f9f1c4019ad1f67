"""What a study needs of the tool (issue 26): metrics over a window, the still-growing flag and
the final estimator error; exact means and identical-seed points flagged; one "none" level for
no fault; labels with units, short category labels and figures in PNG and SVG; the sweep saying
each expectation's verdict and where its jobs ran. All in-process and short."""

from __future__ import annotations

import math
import random
from pathlib import Path

import numpy as np
import pytest

from formation.analysis.metrics import (
    block_pair_metrics,
    compute_metrics,
    estimator_errors,
    link_metrics,
    tracking_errors,
)
from formation.analysis.sweep.labels import key_label, metric_label, short_labels
from formation.analysis.sweep.plots import SweepView, plot_sweeps
from formation.analysis.sweep.stats import describe
from formation.analysis.sweep.table import identical_note, summarize, verdicts
from formation.cli.main import main
from formation.contract.campaign import campaign_from_dict, fmt_label
from formation.contract.errors import CampaignError, ScenarioError
from formation.contract.scenario import load_scenario
from formation.simulation.reference import run_reference

# ---- metrics over a window ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def ex2() -> tuple:
    sc = load_scenario("paper-example-2", ["run.T=2", "metrics.after_s=0.5", "metrics.until_s=1.5"])
    out = run_reference(sc)
    return sc, out.trajectory, compute_metrics(out.trajectory, sc)


@pytest.mark.fast
def test_the_window_figures_are_those_of_the_window_ticks(ex2: tuple) -> None:
    sc, traj, m = ex2
    w = m.window
    assert (w["from_s"], w["to_s"]) == (0.5, 1.5)
    block = traj.p[50:151]
    d, pair, tick, collisions = block_pair_metrics(block, 2.0 * sc.law.r)
    assert (w["min_pair_distance"], w["min_pair"], w["min_pair_tick"]) == (d, pair, 50 + tick)
    assert w["collision_ticks"] == collisions
    assert (w["max_link_length"], w["out_of_range_edge_ticks"]) == link_metrics(
        block, sc.topology.edges, sc.law.R_out
    )
    ep, ev = tracking_errors(traj, sc)
    assert w["max_pos_error"] == pytest.approx(ep[50:151].sum(axis=1).max(), rel=1e-12)
    assert w["max_vel_error"] == pytest.approx(ev[50:151].sum(axis=1).max(), rel=1e-12)
    est = np.linalg.norm(traj.p0hat - traj.p0[:, None, :], axis=-1).sum(axis=1)
    assert w["max_estimator_error"] == pytest.approx(est[50:151].max(), rel=1e-12)
    assert m.estimator_error_final == pytest.approx(est[-1], rel=1e-12)
    assert m.min_pair_tick == 0 and w["min_pair_distance"] > m.min_pair_distance  # the start
    assert estimator_errors(traj).shape == ep.shape


@pytest.mark.fast
def test_the_default_window_is_the_whole_run_and_the_top_level_is_unchanged(ex2: tuple) -> None:
    sc, traj, windowed = ex2
    plain = load_scenario("paper-example-2", ["run.T=2"])
    m = compute_metrics(traj, plain)
    assert m.window["min_pair_distance"] == m.min_pair_distance
    assert m.window["collision_ticks"] == m.collision_ticks
    assert (m.window["from_s"], m.window["to_s"]) == (0.0, 2.0)
    top = {k: v for k, v in m.as_dict().items() if k != "window"}
    assert top == {k: v for k, v in windowed.as_dict().items() if k != "window"}


@pytest.mark.fast
def test_the_trend_is_the_least_squares_slope_over_the_last_half(ex2: tuple) -> None:
    sc, traj, m = ex2
    ep, _ = tracking_errors(traj, sc)
    s, t = ep.sum(axis=1)[100:], traj.t[100:]
    slope = np.polyfit(t, s, 1)[0]
    assert m.pos_error_trend == pytest.approx(slope, rel=1e-9)
    assert m.pos_error_growing == (slope * (t[-1] - t[0]) > 0.1 * s.mean())


@pytest.mark.fast
@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["metrics.after_s=70"], "metrics.after_s: must be in [0, T = 60], got 70"),
        (["metrics.after_s=-1"], "metrics.after_s: must be in [0, T = 60], got -1"),
        (["metrics.after_s=2", "metrics.until_s=1"], "metrics.until_s: must be in (after_s = 2"),
        (["metrics.after"], "metrics.after"),
    ],
)
def test_a_window_outside_the_run_is_one_line_naming_the_key(
    overrides: list[str], message: str
) -> None:
    with pytest.raises(ScenarioError) as err:
        load_scenario("paper-example-2", overrides)
    assert message in str(err.value) and "\n" not in str(err.value)


# ---- statistics ----------------------------------------------------------------------------------


@pytest.mark.fast
def test_equal_values_give_their_own_value_and_a_zero_width_interval() -> None:
    x = 3.7416573867739413
    assert sum([x] * 5) / 5 > x  # the naive mean is above the max
    s = describe([x] * 5)
    assert (s.mean, s.std, s.min, s.max, s.ci95_low, s.ci95_high) == (x, 0.0, x, x, x, x)
    rng = random.Random(3)
    for _ in range(200):
        xs = [rng.choice([x, math.nextafter(x, 9.0)]) for _ in range(rng.randint(2, 9))]
        d = describe(xs)
        assert d.min <= d.mean <= d.max


def _rows(values: dict[str, list[float]]) -> list[dict]:
    rows = []
    for level, xs in values.items():
        for seed, x in enumerate(xs):
            rows.append(
                {"job": len(rows), "d": level, "seed": seed, "exit_code": 0, "err": x, "wall_s": 1}
            )
    return rows


@pytest.mark.fast
def test_identical_seeds_are_flagged_once() -> None:
    c = campaign_from_dict(
        {
            "campaign": {
                "scenario": "paper-example-2",
                "seeds": "0:3",
                "faults": ["delay link=all ticks={d}"],
            },
            "grid": {"d": [0, 1]},
        }
    )
    rows = _rows({0: [1.0, 1.0, 1.0], 1: [1.0, 2.0, 1.0]})
    rows[1]["wall_s"] = 7  # not a metric: does not make the rows differ
    points = summarize(rows, c.axes, ["err"])
    assert [p.identical for p in points] == [True, False]
    assert points[0].as_row(["err"])["identical_runs"] is True
    note = identical_note(points)
    assert note is not None and note.startswith(
        "1 of 2 grid points gave identical rows over their 3"
    )


@pytest.mark.fast
def test_the_no_fault_level_is_none_everywhere() -> None:
    c = campaign_from_dict(
        {
            "campaign": {
                "scenario": "paper-example-2",
                "expect": ['collision_ticks == 0 where fault == ""'],
            },
            "grid": {"fault": ["", "cut link=1-2"]},
        }
    )
    assert c.axes[0].values == ("none", "cut link=1-2")
    assert [j.faults for j in c.jobs()] == [(), ("cut link=1-2",)]
    assert c.jobs()[0].label() == "fault=none"
    assert c.expect[0].where == (("fault", "==", "none"),)
    with pytest.raises(CampaignError, match="listed twice"):
        campaign_from_dict(
            {"campaign": {"scenario": "paper-example-2"}, "grid": {"fault": ["", "none"]}}
        )


@pytest.mark.fast
def test_verdicts_count_the_rows_each_expectation_applies_to() -> None:
    c = campaign_from_dict(
        {
            "campaign": {
                "scenario": "paper-example-2",
                "seeds": "0:3",
                "faults": ["delay link=all ticks={d}"],
                "expect": ["err < 1.5", "err == 1 where d == 0", "err > 0 where seed > 7"],
            },
            "grid": {"d": [0, 1]},
        }
    )
    said = [v.describe() for v in verdicts(_rows({0: [1.0] * 3, 1: [1.0, 2.0, 1.0]}), c.expect)]
    assert said == [
        "'err < 1.5': FAILS in 1 of 6 rows",
        "'err == 1 where d == 0': holds in all 3 rows",
        "'err > 0 where seed > 7': applies to no row that ran (nothing checked)",
    ]


# ---- figures -------------------------------------------------------------------------------------


@pytest.mark.fast
def test_labels_name_the_metric_and_its_unit() -> None:
    assert metric_label("final_pos_error") == "final Σ‖e_p‖ (m)"
    assert metric_label("window.min_pair_distance").endswith(", in the window (m)")
    assert metric_label("some.column") == "some.column"
    assert key_label("run.dt") == "control period dt (s)"
    assert key_label("d", ["delay link=all ticks={d}"]) == "d in “delay link=all ticks={d}” (ticks)"
    levels = ["", "delay link=1-2,1-3 ticks=1", "delay link=1-2,1-3 ticks=2", "loss link=all p=0.3"]
    assert short_labels(levels, fmt_label) == [
        "none",
        "delay ticks=1",
        "delay ticks=2",
        "loss link=all p=0.3",
    ]
    assert short_labels(["cut link=1-2", "cut link=2-3"], fmt_label) == ["link=1-2", "link=2-3"]


@pytest.mark.fast
def test_figures_in_png_and_svg_numeric_and_categorical(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    for grid in ({"d": [0, 1, 2]}, {"fault": ["", "cut link=1-2", "cut link=2-3"]}):
        c = campaign_from_dict(
            {
                "campaign": {
                    "scenario": "paper-example-2",
                    "seeds": "0:3",
                    "faults": ["delay link=all ticks={d}"] if "d" in grid else [],
                },
                "grid": grid,
            }
        )
        key = c.axes[0].key
        values = c.axes[0].values
        rows = _rows({v: [1.0, 1.0, 1.0] if i else [1.0, 2.0, 3.0] for i, v in enumerate(values)})
        for r in rows:
            r[key] = r.pop("d")
        view = SweepView(c.name, c.axes, tuple(summarize(rows, c.axes, ["err"])), 3, c.faults)
        (png,) = plot_sweeps([view], ["err"], tmp_path / key)
        assert png.name == f"err-vs-{key}.png" and png.with_suffix(".svg").is_file()


# ---- the sweep says what happened ---------------------------------------------------------------


@pytest.mark.slow  # a sweep of 4 short runs, its tables and figures: several seconds
def test_the_sweep_prints_each_verdict_where_it_ran_and_the_identical_note(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("matplotlib")
    (tmp_path / "d.toml").write_text(
        "[campaign]\n"
        'scenario = "paper-example-2"\n'
        'seeds = "0:2"\n'
        'set = ["run.T=0.3", "metrics.after_s=0.1"]\n'
        'faults = ["delay link=all,leader ticks={d}"]\n'
        'metrics = ["window.min_pair_distance", "pos_error_growing"]\n'
        'expect = ["collision_ticks == 0", "window.min_pair_distance > 3 where d == 0"]\n'
        "[grid]\n"
        "d = [0, 1]\n",
        encoding="utf-8",
    )
    code = main(
        [
            "sweep",
            str(tmp_path / "d.toml"),
            "--out",
            str(tmp_path / "o"),
            "--jobs",
            "1",
            "--no-progress",
        ]
    )
    out = capsys.readouterr().out
    assert code == 0, out
    assert "simulate mode, on this machine, in the sweep's own process (1 job at a time)" in out
    assert "  expect  'collision_ticks == 0': holds in all 4 rows" in out
    assert "  expect  'window.min_pair_distance > 3 where d == 0': holds in all 2 rows" in out
    assert "2 of 2 grid points gave identical rows over their 2 seeds" in out
    header = (tmp_path / "o" / "summary.csv").read_text(encoding="utf-8").splitlines()[0]
    assert header.startswith("d,jobs,failed,identical_runs,window.min_pair_distance.n")
