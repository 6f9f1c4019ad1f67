"""``formation sweep``: a campaign's rows equal single runs to the bit, ``--resume`` after Ctrl-C
runs only what is missing, a run-mode sweep equals the simulate-mode one, a Dask LocalCluster
gives the same table, bad campaign files are one line and exit 2, a failing expectation exits 6
naming the rows, a failing job is a row (exit 1), and ``formation report`` on sweep directories.

One 2 x 3 sweep (two loss rates x three seeds, 5 s each: 500 ticks, enough for the loss rate and
the seeds to change every row) is run once by the CLI (module fixture) and is the table the other
tests compare with; three more sweeps of it (killed, interrupted and resumed, on a Dask cluster)
run its six jobs again.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
from pathlib import Path
from typing import Any

import pytest

from formation.contract.campaign import campaign_from_dict, load_campaign
from tests.helpers import (  # noqa: F401
    FORMATION,
    TAG_VAR,
    all_processes,
    formation,
    has_tag,
    no_orphans,
    wait_for,
)

GRID = """\
[campaign]
scenario = "faults-loss"
seeds = [0, 1, 2]
set = ["run.T=5"]
metrics = ["min_pair_distance", "collision_ticks", "link_down_edge_ticks.fault", "final_pos_error"]
expect = ["collision_ticks == 0"]

[grid]
"faults.1.p" = [0.0, 0.2]
"""
# What differs between two runs of the same job: how long it took.
WALL_CLOCK = {"wall_s", "ticks_per_s", "startup_s", "recorder_cpu_s", "processes"}


def same_except_wall_clock(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """The keys whose values differ (floats compared bit for bit: JSON keeps every float's repr)."""
    keys = (set(a) | set(b)) - WALL_CLOCK
    return sorted(k for k in keys if k.split(".")[0] not in WALL_CLOCK and a.get(k) != b.get(k))


def read_index(out: Path) -> dict[str, Any]:
    return json.loads((out / "sweep.json").read_text())


def tagged(tag: str) -> list[int]:
    """Live processes carrying this test's tag (the sweep, its pool workers, its runs)."""
    me = os.getpid()
    return [
        p.pid for p in all_processes() if p.pid != me and p.state != "Z" and has_tag(p.pid, tag)
    ]


@pytest.fixture(scope="module")
def grid_sweep(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    base = tmp_path_factory.mktemp("grid")
    (base / "grid.toml").write_text(GRID)
    proc = formation(
        "sweep", base / "grid.toml", "--out", base / "out", "--jobs", "2", "--json", timeout_s=180
    )
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    return {
        "dir": base / "out",
        "campaign": base / "grid.toml",
        "json": json.loads(proc.stdout.splitlines()[-1]),
        "index": read_index(base / "out"),
    }


@pytest.mark.slow
def test_grid_rows_equal_single_simulate_runs(grid_sweep: dict[str, Any]) -> None:
    out, index = grid_sweep["dir"], grid_sweep["index"]
    rows = index["rows"]
    assert [(r["faults.1.p"], r["seed"]) for r in rows] == [
        (p, s) for p in (0.0, 0.2) for s in (0, 1, 2)
    ]
    assert grid_sweep["json"]["ran"] == 6 and grid_sweep["json"]["exit_code"] == 0
    # Each job as its own single run, with the same sets and seed: the row `formation simulate
    # --json` prints (`RunResult.row()` as strict JSON), here in-process (that the CLI's line is
    # the row: tests/test_cli_simulate.py).
    from formation.orchestrator import simulate

    for r in rows:
        sets = ["run.T=5", f"faults.1.p={r['faults.1.p']!r}", f"run.seed={r['seed']}"]
        single = json.loads(
            json.dumps(simulate("faults-loss", overrides=sets).row(), allow_nan=False)
        )
        job = json.loads((out / r["job_dir"] / "result.json").read_text())
        common = set(single) & set(job)
        assert {
            "min_pair_distance",
            "collision_ticks",
            "link_down_edge_ticks",
            "final_pos_error",
        } <= common
        assert (
            same_except_wall_clock({k: single[k] for k in common}, {k: job[k] for k in common})
            == []
        ), r["job"]
        # the table's row is the job's row, flattened
        assert r["link_down_edge_ticks.fault"] == single["link_down_edge_ticks"]["fault"]
        assert r["min_pair_distance"] == single["min_pair_distance"]
    # the loss rate did something (on top of the scenario's bursts on 1-2), and the seeds too
    injected = [r["link_down_edge_ticks.fault"] for r in rows]
    assert all(injected[3 + s] > injected[s] for s in range(3)) and len(set(injected[3:])) == 3, (
        injected
    )


@pytest.mark.slow
def test_results_csv_and_job_directories(grid_sweep: dict[str, Any]) -> None:
    from formation.contract.scenario import load_scenario, scenario_from_dict

    out, rows = grid_sweep["dir"], grid_sweep["index"]["rows"]
    with (out / "results.csv").open(newline="") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 6
    assert list(table[0])[:3] == ["job", "faults.1.p", "seed"]
    metrics = grid_sweep["json"]["metrics"]
    for line, row in zip(table, rows, strict=False):
        for key in ("faults.1.p", *metrics):
            assert float(line[key]) == row[key], key  # the CSV's floats are the exact ones
        assert (
            line["exit_code"] == "0" and line["error"] == "" and line["version"] == row["version"]
        )
    # the job directory: the resolved scenario reads back to the very scenario the job ran
    import tomllib

    for row in rows:
        d = out / row["job_dir"]
        back = scenario_from_dict(
            tomllib.loads((d / "scenario.toml").read_text()), source=row["source"]
        )
        want = load_scenario(
            "faults-loss",
            ["run.T=5", f"faults.1.p={row['faults.1.p']!r}", f"run.seed={row['seed']}"],
        )
        assert back == want
    pq = pytest.importorskip("pyarrow.parquet")  # the parquet extra (in the test extra)
    frame = pq.read_table(out / "results.parquet").to_pylist()
    assert [f["min_pair_distance"] for f in frame] == [r["min_pair_distance"] for r in rows]


@pytest.mark.slow
def test_summary_is_the_statistics_of_the_rows(grid_sweep: dict[str, Any]) -> None:
    from formation.analysis.sweep.stats import t_quantile

    out, rows = grid_sweep["dir"], grid_sweep["index"]["rows"]
    with (out / "summary.csv").open(newline="") as fh:
        summary = list(csv.DictReader(fh))
    assert [s["faults.1.p"] for s in summary] == ["0.0", "0.2"]
    for s in summary:
        xs = [r["final_pos_error"] for r in rows if repr(r["faults.1.p"]) == s["faults.1.p"]]
        mean = sum(xs) / 3
        std = math.sqrt(sum((x - mean) ** 2 for x in xs) / 2)
        half = t_quantile(0.975, 2) * std / math.sqrt(3)  # 4.303 for two degrees of freedom
        assert s["jobs"] == "3" and s["failed"] == "0" and s["final_pos_error.n"] == "3"
        assert float(s["final_pos_error.mean"]) == pytest.approx(mean, rel=1e-12)
        assert float(s["final_pos_error.std"]) == pytest.approx(std, rel=1e-9)
        assert float(s["final_pos_error.ci95_low"]) == pytest.approx(mean - half, rel=1e-9)
        assert float(s["final_pos_error.ci95_high"]) == pytest.approx(mean + half, rel=1e-9)
        assert float(s["final_pos_error.min"]) == min(xs) and float(
            s["final_pos_error.max"]
        ) == max(xs)
    figures = sorted(p.name for p in (out / "plots").glob("*.png"))
    assert figures == sorted(f"{m}-vs-faults.1.p.png" for m in grid_sweep["json"]["metrics"])


@pytest.mark.slow
def test_a_sigkilled_sweep_leaves_no_pool_worker_behind(
    grid_sweep: dict[str, Any], tmp_path: Path
) -> None:
    """SIGKILL (no handler runs): the pool's workers die with the sweep (PR_SET_PDEATHSIG), and a
    run-mode job's children with their worker in turn; nothing carrying this test's tag is left."""
    out = tmp_path / "out"
    sweep = subprocess.Popen(
        [*FORMATION, "sweep", str(grid_sweep["campaign"]), "--out", str(out), "--jobs", "2"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        tag = os.environ[TAG_VAR]
        workers = wait_for(
            lambda: (
                [
                    p.pid
                    for p in all_processes()
                    if p.ppid == sweep.pid
                    and p.state != "Z"
                    and "--multiprocessing-fork" in p.argv
                    and has_tag(p.pid, tag)
                ]
                or None
            ),
            60,
            "the sweep's pool workers to start",
        )
        wait_for(
            lambda: len(list(out.glob("jobs/*/result.json"))) >= 1,
            120,
            "a first job of the sweep to finish",
        )
        sweep.kill()
        sweep.wait(timeout=30)
    finally:
        if sweep.poll() is None:
            sweep.kill()
            sweep.wait(timeout=30)
    assert workers, "no pool worker seen"
    wait_for(
        lambda: not tagged(os.environ[TAG_VAR]) or None,
        30,
        "the sweep's worker processes to die with it",
    )


@pytest.mark.slow
# three sweeps by the CLI (and the module's fixture, when this test comes first), on a loaded
# machine
@pytest.mark.timeout(360)
def test_resume_after_sigint_runs_only_the_missing_jobs(
    grid_sweep: dict[str, Any], tmp_path: Path
) -> None:
    """Ctrl-C once two jobs have finished: at most the two jobs running then finish too (the
    sweep hands the pool at most --jobs at a time, and a job takes far longer than the signal's
    way), so the sweep ends mid-way; --resume runs only the missing jobs. Each wait is for its
    event (a job's result file, the sweep's exit), with deadlines for a loaded machine."""
    out = tmp_path / "out"
    sweep = subprocess.Popen(
        [*FORMATION, "sweep", str(grid_sweep["campaign"]), "--out", str(out), "--jobs", "2"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        wait_for(
            lambda: len(list(out.glob("jobs/*/result.json"))) >= 2,
            240,
            "two jobs of the sweep to finish",
            interval_s=0.005,
        )
        sweep.send_signal(signal.SIGINT)
        _, stderr = sweep.communicate(timeout=120)
    finally:
        if sweep.poll() is None:
            sweep.kill()
    assert sweep.returncode == 130, stderr
    assert "--resume" in stderr and "Traceback" not in stderr
    wait_for(lambda: not tagged(os.environ[TAG_VAR]), 30, "the sweep's worker processes to exit")
    done = {
        p.parent.name: (p.stat().st_mtime_ns, p.read_bytes())
        for p in out.glob("jobs/*/result.json")
    }
    assert 2 <= len(done) < 6, f"{len(done)} jobs done: not interrupted mid-way"
    assert len(read_index(out)["rows"]) == len(done)  # the partial tables hold what finished

    proc = formation(
        "sweep", grid_sweep["campaign"], "--out", out, "--resume", "--json", timeout_s=240
    )
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout.splitlines()[-1])
    assert (res["ran"], res["skipped"]) == (6 - len(done), len(done))
    for name, (mtime, data) in done.items():  # not run again, not rewritten
        path = out / "jobs" / name / "result.json"
        assert (path.stat().st_mtime_ns, path.read_bytes()) == (mtime, data)
    a, b = read_index(out)["rows"], grid_sweep["index"]["rows"]
    assert len(a) == len(b) == 6
    for x, y in zip(a, b, strict=False):
        assert same_except_wall_clock(x, y) == [], x["job"]
    # a second --resume has nothing left to do
    again = formation(
        "sweep", grid_sweep["campaign"], "--out", out, "--resume", "--json", timeout_s=120
    )
    assert json.loads(again.stdout.splitlines()[-1])["ran"] == 0, again.stderr


@pytest.mark.slow
# a Dask LocalCluster of two worker processes starts and runs the six jobs (~30 s alone)
@pytest.mark.timeout(300)
def test_local_cluster_gives_the_same_table(grid_sweep: dict[str, Any], tmp_path: Path) -> None:
    from distributed import LocalCluster

    from formation.orchestrator import sweep

    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        frame = sweep(
            str(grid_sweep["campaign"]),
            out=tmp_path / "dask",
            cluster=cluster.scheduler_address,
            progress=False,
        )
    want = grid_sweep["index"]["rows"]
    assert type(frame).__name__ == "DataFrame" and len(frame) == 6  # pandas, from the pandas extra
    got = read_index(tmp_path / "dask")["rows"]
    for x, y in zip(got, want, strict=False):
        assert same_except_wall_clock(x, y) == [], x["job"]
    assert list(frame["min_pair_distance"]) == [r["min_pair_distance"] for r in want]
    assert list(frame.columns[:3]) == ["job", "faults.1.p", "seed"]


@pytest.mark.processes
def test_run_mode_rows_equal_simulate_rows(tmp_path: Path) -> None:
    from formation.analysis.sweep.table import metric_columns
    from formation.orchestrator.campaign import run_sweep

    raw: dict[str, Any] = {
        "campaign": {
            "scenario": "faults-loss",
            "mode": "run",
            "seeds": [0, 1],
            "set": ["run.T=1"],
            "record": True,
        }
    }
    ran = run_sweep(
        campaign_from_dict(raw, source="<run-mode>"), out=tmp_path / "run", progress=False
    )
    for row in ran.rows:  # each job's log in its directory, whole
        log = tmp_path / "run" / row["job_dir"] / "run.mcap"
        assert log.stat().st_size > 0 and row["recording"] == str(log) and row["messages_lost"] == 0
    raw["campaign"]["mode"] = "simulate"
    del raw["campaign"]["record"]
    ref = run_sweep(
        campaign_from_dict(raw, source="<simulate-mode>"), out=tmp_path / "sim", progress=False
    )
    assert ran.exit_code == ref.exit_code == 0
    assert [r["mode"] for r in ran.rows] == ["run", "run"] and [r["n"] for r in ran.rows] == [5, 5]
    assert [r["engine"] for r in ran.rows] == ["distributed"] * 2
    metrics = metric_columns(ref.rows)
    assert {"min_pair_distance", "collision_ticks", "final_vel_error"} <= set(metrics)
    for a, b in zip(ran.rows, ref.rows, strict=False):
        for key in (*metrics, "seed", "overrides", "faults", "ticks", "scenario", "exit_code"):
            assert a[key] == b[key], key
    assert ran.rows[0]["final_pos_error"] != ran.rows[1]["final_pos_error"]  # the seeds differ


@pytest.mark.processes
def test_a_failing_job_is_a_row_and_exit_1(tmp_path: Path) -> None:
    from formation.orchestrator.campaign import run_sweep

    raw = {
        "campaign": {
            "scenario": "paper-example-1",
            "set": ["run.T=0.5"],
            "metrics": ["collision_ticks"],
        },
        "grid": {"fault": ["", "kill follower=3 t=0.2"]},
    }  # run.on_agent_loss = "abort": the kill ends it
    res = run_sweep(campaign_from_dict(raw, source="<kill>"), out=tmp_path / "k", progress=False)
    assert res.exit_code == 1
    assert [r["exit_code"] for r in res.rows] == [0, 4]
    assert "follower 3" in res.rows[1]["error"]
    with (tmp_path / "k" / "summary.csv").open(newline="") as fh:
        assert [(s["jobs"], s["failed"]) for s in csv.DictReader(fh)] == [("1", "0"), ("1", "1")]


@pytest.mark.processes
def test_failing_expectation_exits_6_naming_the_rows(tmp_path: Path) -> None:
    (tmp_path / "e.toml").write_text(
        "[campaign]\n"
        'scenario = "paper-example-1"\n'
        'set = ["run.T=0.5"]\n'
        'metrics = ["min_pair_distance"]\n'
        'expect = ["min_pair_distance > 3.5 where control.ca == true", '
        '"collision_ticks == 0 where control.ca == true"]\n'
        "[grid]\n"
        '"control.ca" = [true, false]\n'
    )
    proc = formation("sweep", tmp_path / "e.toml", "--out", tmp_path / "o", "--jobs", "1")
    assert proc.returncode == 6, proc.stderr
    line = next(ln for ln in proc.stderr.splitlines() if "expectation" in ln)
    assert (
        "'min_pair_distance > 3.5 where control.ca == true' fails in 1 row(s): "
        "job 0 (control.ca=true, seed=0): min_pair_distance = 3.33"
    ) in line
    assert "collision_ticks" not in proc.stderr  # it holds


BAD = [
    ("[campaign]\nscenario = 'faults-loss'\nseeds = '5:2'\n", "campaign.seeds: '5:2' is empty"),
    (
        "[campaign]\nscenario = 'faults-los'\n",
        "campaign.scenario: neither a file nor a shipped scenario (did you mean faults-loss?)",
    ),
    (
        "[campaign]\nscenario = 'faults-loss'\nmod = 'run'\n",
        "campaign.mod: unknown key (did you mean campaign.mode?)",
    ),
    (
        "[campaign]\nscenario = 'faults-loss'\n[grid]\n'control.caa' = [true]\n",
        "job 0 (control.caa=true): ",
    ),
    (
        "[campaign]\nscenario = 'cp-stress'\nfaults = ['loss link=all p={p}']\n",
        "placeholder {p} has no values",
    ),
    (
        "[campaign]\nscenario = 'faults-loss'\nexpect = ['colision_ticks == 0']\n",
        "campaign.expect[1]: 'colision_ticks' is not a column of the result row "
        "(did you mean collision_ticks?)",
    ),
    (
        "[campaign]\nscenario = 'faults-loss'\nexpect = ['collision_ticks = 0']\n",
        'expected "METRIC OP NUMBER',
    ),
    (
        "[campaign]\nscenario = 'faults-loss'\nexpect = ['collision_ticks == 0 where p == 1']\n"
        "[grid]\n'faults.1.p' = [0.1]\n",
        "p is not a key of the grid",
    ),
    (
        "[campaign]\nscenario = 'faults-loss'\n[grid]\n'faults.1.p' = [0.1, 0.1]\n",
        "0.1 is listed twice",
    ),
    ("[campaign]\nscenario = 'faults-loss'\n[grid]\n'run.dt' = [0.007]\n", "job 0 (run.dt=0.007)"),
    ("[campaign\n", "not valid TOML"),
    (
        "[campaign]\nscenario = 'faults-loss'\nmode = 'run'\nengine = 'batch'\n",
        "campaign.engine: only for mode",
    ),
]


@pytest.mark.fast
@pytest.mark.parametrize(("text", "message"), BAD)
def test_bad_campaign_files_are_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, message: str
) -> None:
    from formation.cli.main import main

    path = tmp_path / "bad.toml"
    path.write_text(text)
    code = main(["sweep", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and err.startswith(f"formation: error: {path}: "), err
    assert message in err, err
    assert not (tmp_path / "o" / "jobs").exists()  # nothing ran


@pytest.mark.processes
def test_bad_flags_and_the_real_command(tmp_path: Path) -> None:
    proc = formation("sweep", "cp-los")
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "did you mean cp-loss?" in proc.stderr
    (tmp_path / "m.toml").write_text("[campaign]\nscenario = 'faults-loss'\nmode = 'run'\n")
    proc = formation("sweep", tmp_path / "m.toml", "--cluster", "tcp://127.0.0.1:9")
    assert proc.returncode == 2 and "cannot reach a Dask scheduler" in proc.stderr, proc.stderr
    proc = formation("sweep", "cp-loss", "--jobs", "0")
    assert proc.returncode == 2 and "--jobs 0" in proc.stderr, proc.stderr


@pytest.mark.slow
def test_an_existing_sweep_needs_resume(grid_sweep: dict[str, Any]) -> None:
    proc = formation("sweep", grid_sweep["campaign"], "--out", grid_sweep["dir"])
    assert proc.returncode == 2 and "already holds a sweep; add --resume" in proc.stderr, (
        proc.stderr
    )


@pytest.mark.slow
def test_report_redraws_and_compares_sweeps(grid_sweep: dict[str, Any], tmp_path: Path) -> None:
    out = grid_sweep["dir"]
    proc = formation("report", out, "--out", tmp_path / "again", "--json")
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout.splitlines()[-1])
    assert (tmp_path / "again" / "summary.csv").read_text() == (out / "summary.csv").read_text()
    assert len(res["figures"]) == len(grid_sweep["json"]["metrics"])
    # the same sweep against one with the loss rates of its second level only, at T = 3 (run
    # in-process: what is tested here is the report)
    from formation.orchestrator.campaign import run_sweep

    (tmp_path / "b.toml").write_text(
        GRID.replace("run.T=5", "run.T=3").replace("[0.0, 0.2]", "[0.2]")
    )
    b = run_sweep(load_campaign(tmp_path / "b.toml"), out=tmp_path / "b", jobs=1, progress=False)
    assert b.exit_code == 0 and len(b.rows) == 3
    proc = formation("report", out, tmp_path / "b", "--out", tmp_path / "cmp", "--json")
    assert proc.returncode == 0, proc.stderr
    with (tmp_path / "cmp" / "compare.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert {r["faults.1.p"] for r in rows} == {"0.2"}  # the one grid point both have
    assert {r["metric"] for r in rows} == set(grid_sweep["json"]["metrics"])
    final = next(r for r in rows if r["metric"] == "final_pos_error")
    assert float(final["diff"]) == pytest.approx(float(final["mean_b"]) - float(final["mean_a"]))
    bad = formation("report", tmp_path)
    assert bad.returncode == 2 and "not a sweep directory" in bad.stderr, bad.stderr


@pytest.mark.slow
def test_a_shipped_campaign_with_two_seeds_and_a_short_T(tmp_path: Path) -> None:
    import tomllib

    from formation.orchestrator.campaign import run_sweep

    path = load_campaign("cp-loss").source
    raw = tomllib.loads(Path(path).read_text())
    raw["campaign"]["seeds"] = [0, 1]
    raw["campaign"]["set"] = ["run.T=1"]
    res = run_sweep(
        campaign_from_dict(raw, source=path), out=tmp_path / "cp", jobs=1, progress=False
    )
    assert len(res.rows) == 6 * 2 * 2 and res.exit_code == 0
    assert {p.name for p in res.figures} == {f"{m}-vs-p.png" for m in raw["campaign"]["metrics"]}
    assert [a.key for a in res.campaign.axes] == ["p", "control.cp"]
    assert {r["faults"].count('"kind":"loss"') for r in res.rows} == {1}
    # the other shipped campaign expands into valid jobs (not run here)
    from formation.contract.version import build_info
    from formation.orchestrator.campaign.sweep import plan_jobs

    planned = plan_jobs(load_campaign("dt-guarantees"), tmp_path / "dt", build_info())
    assert len(planned) == 2 * 9 * 2 and planned[-1].scenario.run.dt == 0.02


@pytest.mark.fast
def test_to_dataset() -> None:
    from formation.orchestrator import simulate

    res = simulate("faults-loss", overrides=["run.T=0.5"])
    ds = res.to_dataset()
    assert dict(ds.sizes) == {"t": 51, "t_u": 50, "follower": 5, "axis": 2, "edge": 6}
    assert (ds["p"].values == res.trajectory.p).all() and (
        ds["link_state"].values == res.trajectory.link_state
    ).all()
    assert list(ds["edge"].values[:2]) == ["1-2", "1-3"]
    assert json.loads(ds.attrs["row"]) == res.row() and ds.attrs["seed"] == 7


@pytest.mark.fast
def test_progress_shows_jobs_and_eta() -> None:
    import io

    from formation.orchestrator.campaign.progress import JobProgress

    stream = io.StringIO()
    progress = JobProgress("c", total=20, skipped=5, stream=stream)
    assert progress.mode == "log"  # not a terminal, not Jupyter
    for _ in range(14):
        progress.done("x", {"exit_code": 0})
    progress.done("y", {"exit_code": 3, "error": "boom"})
    lines = stream.getvalue().splitlines()
    assert lines[-2] == "formation sweep: job y failed (exit 3): boom"
    assert (
        lines[-1].startswith("sweep c: 20/20 jobs, 5 from before, 1 failed")
        and "ETA 0 s" in lines[-1]
    )
    assert 3 <= len(lines) <= 10  # a line a tenth, not one a job


@pytest.mark.fast
def test_resume_finds_jobs_the_campaign_numbers_anew(tmp_path: Path) -> None:
    from formation.orchestrator.campaign import run_sweep

    raw: dict[str, Any] = {
        "campaign": {
            "scenario": "faults-loss",
            "set": ["run.T=0.2"],
            "metrics": ["collision_ticks"],
        },
        "grid": {"faults.1.p": [0.1, 0.3]},
    }
    first = run_sweep(
        campaign_from_dict(raw, source="<a>"), out=tmp_path / "s", jobs=1, progress=False
    )
    raw["grid"]["faults.1.p"] = [0.0, 0.1, 0.3]  # a value before the others: jobs 0, 1 become 1, 2
    again = run_sweep(
        campaign_from_dict(raw, source="<b>"),
        out=tmp_path / "s",
        jobs=1,
        resume=True,
        progress=False,
    )
    assert (again.ran, again.skipped) == (1, 2)
    assert [r["job_dir"][5:9] for r in again.rows] == ["0000", "0001", "0002"]
    assert sorted(p.name for p in (tmp_path / "s" / "jobs").iterdir()) == [
        r["job_dir"][5:] for r in again.rows
    ]
    for old, new in zip(first.rows, again.rows[1:], strict=False):
        assert (
            same_except_wall_clock(old, {**new, "job": old["job"], "job_dir": old["job_dir"]}) == []
        )
