"""Campaign files (``contract.campaign``) and the statistics of a sweep (``analysis.sweep``), in
this process: the grid's expansion, seeds, placeholders, the fault axis, expectations; Student's
t against published values; the summary, Welch's interval, the result row's strictness."""

from __future__ import annotations

import json
import math

import pytest

from formation.analysis.sweep.stats import betainc, describe, t_cdf, t_quantile, welch
from formation.analysis.sweep.table import check_expectations, metric_columns, summarize
from formation.contract.campaign import Axis, campaign_from_dict, load_campaign, shipped_campaigns
from formation.contract.errors import CampaignError

pytestmark = pytest.mark.fast


def campaign(**table: object) -> object:
    grid = table.pop("grid", {})
    return campaign_from_dict(
        {"campaign": {"scenario": "cp-stress", **table}, "grid": grid}, source="<t>"
    )


def test_the_minimal_form_of_the_issue() -> None:
    c = campaign_from_dict(
        {
            "campaign": {"scenario": "faults-loss", "mode": "simulate", "seeds": [0, 1, 2]},
            "grid": {"faults.1.p": [0.0, 0.2]},
        },
        source="<t>",
    )
    jobs = c.jobs()
    assert [(j.values, j.seed) for j in jobs] == [
        ((("faults.1.p", p),), s) for p in (0.0, 0.2) for s in (0, 1, 2)
    ]
    assert jobs[4].overrides == ("faults.1.p=0.2", "run.seed=1") and jobs[4].faults == ()
    assert jobs[4].label() == "faults.1.p=0.2, seed=1"


def test_grid_kinds_seeds_and_placeholders() -> None:
    c = campaign(
        scenario=["paper-example-1", "cp-stress"],
        seeds="0:20:10",
        set=["run.T=1"],
        faults=["loss link=all p={p}"],
        grid={"p": [0, 0.25], "control.cp": [True, False], "fault": ["", ["cut link=1-2 t0=0.5"]]},
    )
    assert [(a.key, a.kind) for a in c.axes] == [
        ("scenario", "scenario"),
        ("p", "placeholder"),
        ("control.cp", "set"),
        ("fault", "fault"),
    ]
    assert c.seeds == (0, 10)  # Python's range
    jobs = c.jobs()
    assert len(jobs) == 2 * 2 * 2 * 2 * 2 and [j.index for j in jobs] == list(range(32))
    last = jobs[-1]
    assert last.scenario == "cp-stress" and last.seed == 10
    assert last.overrides == ("run.T=1", "control.cp=false", "run.seed=10")
    assert last.faults == ("loss link=all p=0.25", "cut link=1-2 t0=0.5")
    assert jobs[0].faults == ("loss link=all p=0",)  # "" on the fault axis: no extra fault
    assert c.axes[1].numeric and not c.axes[2].numeric and not c.axes[0].numeric


def test_without_seeds_the_scenario_keeps_its_own() -> None:
    jobs = campaign(grid={"run.dt": [0.01, 0.02]}).jobs()
    assert [j.seed for j in jobs] == [None, None] and all(
        "run.seed" not in " ".join(j.overrides) for j in jobs
    )


@pytest.mark.parametrize(
    ("table", "where", "message"),
    [
        ({"seeds": "0:0"}, "campaign.seeds", "is empty"),
        ({"seeds": [1, 1]}, "campaign.seeds", "listed twice"),
        ({"seeds": [-1]}, "campaign.seeds", "integers >= 0"),
        ({"seeds": "a:b"}, "campaign.seeds", "START:STOP"),
        ({"mode": "distributed"}, "campaign.mode", '"simulate" or "run"'),
        ({"record": True}, "campaign.record", 'only for mode = "run"'),
        ({"hosts": "nowhere.toml", "mode": "run"}, "campaign.hosts", "no such file"),
        ({"grid": {"seed": [1]}}, "grid.seed", "campaign.seeds"),
        ({"grid": {"scenario": ["cp-stress"]}}, "grid.scenario", "campaign.scenario (a list)"),
        ({"grid": {"control.cp": []}}, 'grid."control.cp"', "non-empty array"),
        (
            {
                "grid": {"control.cp": [True, False]},
                "expect": ["collision_ticks == 0 where control.cp == 1"],
            },
            "campaign.expect[1]",
            "1 is not a value of control.cp",
        ),
        ({"expect": ["collision_ticks == nan"]}, "campaign.expect[1]", "not a finite number"),
        (
            {
                "grid": {"control.cp": [True, False]},
                "expect": ["collision_ticks == 0 where control.cp < 1"],
            },
            "campaign.expect[1]",
            "< compares numbers",
        ),
        ({"set": ["control.cp"]}, "campaign.set[1]", "KEY=VALUE"),
        ({"scenario": ["cp-stress", "cp-stress"]}, "campaign.scenario[2]", "listed twice"),
    ],
)
def test_errors_name_the_key(table: dict[str, object], where: str, message: str) -> None:
    with pytest.raises(CampaignError) as info:
        campaign(**table)
    text = str(info.value)
    assert text.startswith(f"<t>: {where}: ") and message in text and "\n" not in text, text


def test_expectations() -> None:
    c = campaign(
        grid={"control.cp": [True, False], "p": [0.0, 0.5]},
        faults=["loss link=all p={p}"],
        expect=[
            "out_of_range_edge_ticks == 0 where control.cp == true and p == 0",
            "min_pair_distance >= 2",
        ],
    )
    cut, dist = c.expect
    assert (cut.metric, cut.op, cut.number, cut.where) == (
        "out_of_range_edge_ticks",
        "==",
        0,
        (("control.cp", "==", True), ("p", "==", 0)),
    )
    assert cut.applies({"control.cp": True, "p": 0.0}) and not cut.applies(
        {"control.cp": 1, "p": 0.0}
    )
    small = campaign(
        grid={"run.dt": [0.01, 0.02]}, expect=["collision_ticks == 0 where run.dt < 0.015"]
    ).expect[0]
    assert small.applies({"run.dt": 0.01}) and not small.applies({"run.dt": 0.02})
    assert (
        not dist.holds(None)
        and not dist.holds(float("nan"))
        and dist.holds(2)
        and not dist.holds(1.99)
    )
    rows = [
        {
            "job": i,
            "control.cp": cp,
            "p": p,
            "seed": 0,
            "exit_code": 0 if i != 3 else 4,
            "out_of_range_edge_ticks": cuts,
            "min_pair_distance": d,
        }
        for i, (cp, p, cuts, d) in enumerate(
            [(True, 0.0, 0, 3.0), (True, 0.5, 7, 3.0), (False, 0.0, 9, 1.5), (False, 0.5, 9, None)]
        )
    ]
    failures = check_expectations(rows, c.expect, c.axes)
    assert [f.expectation.text for f in failures] == [
        "min_pair_distance >= 2"
    ]  # the cut one holds where it applies
    assert [j for j, _, _ in failures[0].rows] == [2]  # job 3 failed: not checked
    assert (
        "job 2 (control.cp=false, p=0.0, seed=0): min_pair_distance = 1.5" in failures[0].describe()
    )


def test_shipped_campaigns_load() -> None:
    assert shipped_campaigns() == ["cp-loss", "delay-ex2", "dt-guarantees"]
    cp = load_campaign("cp-loss")
    assert len(cp.jobs()) == 6 * 2 * 20 and cp.seeds == tuple(range(20))
    assert len(load_campaign("dt-guarantees").jobs()) == 2 * 9 * 2
    delay = load_campaign("delay-ex2")
    assert len(delay.jobs()) == 2 * 5 * 5 and delay.axes[1].numeric  # d = 0 .. 10: numeric


@pytest.mark.parametrize(
    ("df", "want"),
    [
        (1, 12.706204736174707),
        (2, 4.302652729749464),
        (3, 3.182446305284263),
        (5, 2.570581835636314),
        (10, 2.228138851986273),
        (19, 2.093024054408263),
        (30, 2.042272456301238),
        (100, 1.983971518523552),
    ],
)
def test_student_t_against_the_tables(df: int, want: float) -> None:
    assert t_quantile(0.975, df) == pytest.approx(want, rel=1e-11)
    assert t_cdf(want, df) == pytest.approx(0.975, abs=1e-13)


def test_incomplete_beta_identities() -> None:
    for a, b, x in ((0.5, 0.5, 0.3), (2.0, 3.0, 0.7), (9.5, 0.5, 0.95)):
        assert betainc(a, b, x) + betainc(b, a, 1 - x) == pytest.approx(1.0, abs=1e-14)
    assert betainc(1.0, 1.0, 0.37) == pytest.approx(0.37, abs=1e-15)  # the uniform distribution
    assert t_cdf(0.0, 7) == 0.5 and t_cdf(-1.5, 4) == pytest.approx(1 - t_cdf(1.5, 4), abs=1e-15)
    # df = 1 is Cauchy: the quantile is tan(pi (p - 1/2))
    assert t_quantile(0.9, 1) == pytest.approx(math.tan(math.pi * 0.4), rel=1e-11)


def test_describe_and_welch() -> None:
    s = describe([2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0])
    assert (s.n, s.mean, s.min, s.max) == (8, 5.0, 2.0, 9.0)
    assert s.std == pytest.approx(math.sqrt(32 / 7))
    assert s.ci95_high - s.mean == pytest.approx(
        2.364624251592785 * math.sqrt(32 / 7) / math.sqrt(8)
    )
    one = describe([3.0])
    assert (one.n, one.mean, one.std, one.ci95_low) == (1, 3.0, None, None)
    assert describe([]).mean is None
    same = describe([1.0, 1.0, 1.0])
    assert (same.std, same.ci95_low, same.ci95_high) == (0.0, 1.0, 1.0)
    a, b = describe([1.0, 2.0, 3.0]), describe([2.0, 4.0, 6.0, 8.0])
    diff, low, high = welch(a, b)
    assert diff == 3.0 and low < 3.0 < high
    # Welch-Satterthwaite by hand: s_a^2/n_a = 1/3, s_b^2/n_b = (20/3)/4 = 5/3,
    # df = (1/3 + 5/3)^2 / ((1/3)^2/2 + (5/3)^2/3) = 4 / (1/18 + 25/27) = 4.0755
    df = 4 / (1 / 18 + 25 / 27)
    assert df == pytest.approx(4.0755, abs=1e-4)
    assert (high - low) / 2 == pytest.approx(t_quantile(0.975, df) * math.sqrt(2.0), rel=1e-12)
    assert t_quantile(0.975, 5) < t_quantile(0.975, df) < t_quantile(0.975, 4)  # between whole df


def test_summary_groups_by_point_and_skips_failed_jobs() -> None:
    axes = (Axis("p", "placeholder", (0.0, 0.5)),)
    rows = [
        {"job": 0, "p": 0.0, "seed": 0, "exit_code": 0, "m": 1.0, "ticks": 5},
        {"job": 1, "p": 0.0, "seed": 1, "exit_code": 0, "m": 3.0, "ticks": 5},
        {"job": 2, "p": 0.5, "seed": 0, "exit_code": 3, "m": None, "ticks": 5},
        {"job": 3, "p": 0.5, "seed": 1, "exit_code": 0, "m": 4.0, "ticks": 5},
    ]
    assert metric_columns(rows, axes) == ["m"]  # ticks, seed, job, p and exit_code are not metrics
    points = summarize(rows, axes, ["m"])
    assert [(p.values, p.jobs, p.failed, p.stats["m"].n, p.stats["m"].mean) for p in points] == [
        ((("p", 0.0),), 2, 0, 2, 2.0),
        ((("p", 0.5),), 2, 1, 1, 4.0),
    ]


def test_the_row_is_strict_json() -> None:
    from formation.orchestrator import simulate
    from formation.orchestrator.api import failure_row, flatten_row

    one = simulate(
        "paper-example-1",
        overrides=["run.T=0.1", "followers=[{p=[0.0, 0.0], tau=[0.0, 0.0]}]", "topology.edges=[]"],
    )
    row = one.row()
    assert row["min_pair_distance"] is None  # inf for one follower: null
    json.dumps(row, allow_nan=False)
    flat = flatten_row(row)
    assert all(v is None or isinstance(v, (str, int, float)) for v in flat.values())
    assert flat["link_down_edge_ticks.range"] == 0 and flat["overrides"].startswith('["run.T=0.1"')
    fail = failure_row(None, "run", "run", 3, "a process did not join", scenario="x", seed=4)
    assert (fail["scenario"], fail["seed"], fail["exit_code"], fail["min_pair_distance"]) == (
        "x",
        4,
        3,
        None,
    )
    json.dumps(fail, allow_nan=False)


def test_a_jobs_key_names_its_scenario_mode_and_code(tmp_path: object) -> None:
    import dataclasses

    from formation.contract.version import build_info
    from formation.orchestrator.campaign.sweep import plan_jobs

    build = build_info()
    c = campaign(seeds=[0, 1], grid={"control.cp": [True, False]})
    keys = [p.spec.key for p in plan_jobs(c, tmp_path, build)]  # type: ignore[arg-type]
    assert len(set(keys)) == 4 and keys == [p.spec.key for p in plan_jobs(c, tmp_path, build)]  # type: ignore[arg-type]
    other_code = dataclasses.replace(build, sources="0" * 16)
    assert not set(keys) & {p.spec.key for p in plan_jobs(c, tmp_path, other_code)}  # type: ignore[arg-type]
    other_version = dataclasses.replace(build, version="9.9.9")
    assert not set(keys) & {p.spec.key for p in plan_jobs(c, tmp_path, other_version)}  # type: ignore[arg-type]
    other_engine = dataclasses.replace(c, engine="batch")
    assert not set(keys) & {p.spec.key for p in plan_jobs(other_engine, tmp_path, build)}  # type: ignore[arg-type]
    # a campaign file that changes nothing of a job's run keeps its key (the name is not in it)
    renamed = dataclasses.replace(c, name="other", description="x")
    assert [p.spec.key for p in plan_jobs(renamed, tmp_path, build)] == keys  # type: ignore[arg-type]
