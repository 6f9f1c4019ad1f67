"""Run-mode campaigns on a Dask cluster (docs/experiments.md, "Run mode on a cluster"): a
LocalCluster of two ``run=1`` worker processes runs two short recorded runs; their rows equal the
same campaign's rows made locally in every field but those the docs allow to differ, every file
came home with its sha256, a resume checks them; bad clusters and spanning runs are one line."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from formation.contract.campaign import campaign_from_dict
from tests.helpers import formation

# docs/experiments.md, "Run mode on a cluster": the fields a cluster row may differ in (by the
# first part of a flattened column's name): wall-clock measurements, hosts, pids, run id, paths
MAY_DIFFER = {
    "wall_s",
    "ticks_per_s",
    "startup_s",
    "recorder_cpu_s",
    "cpu_saturated_ticks",
    "cpu_measured_ticks",
    "cpu_max_stall_share",
    "network_drops_while_saturated",
    "cpu_saturation_warning",
    "neighbour_lateness_ms",
    "messages_sent",
    "messages_recorded",
    "log_messages_total",
    "processes",
    "run_id",
    "recording",
    "logs",
    "files",
    "worker",
    "worker_host",
    "attempt",
    "commit",
}
RAW: dict[str, Any] = {
    "campaign": {
        "scenario": "faults-loss",
        "mode": "run",
        "seeds": [0, 1],
        "set": ["run.T=1"],
        "record": True,
    }
}


def differing(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    keys = set(a) | set(b)
    return sorted(k for k in keys if k.split(".")[0] not in MAY_DIFFER and a.get(k) != b.get(k))


@pytest.fixture(scope="module")
def cluster_and_local(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    from distributed import LocalCluster

    from formation.orchestrator.campaign import run_sweep

    base = tmp_path_factory.mktemp("cluster-run")
    with LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        resources={"run": 1},
    ) as cluster:
        remote = run_sweep(
            campaign_from_dict(RAW, source="<run>"),
            out=base / "cluster",
            cluster=cluster.scheduler_address,
            progress=False,
        )
    local = run_sweep(campaign_from_dict(RAW, source="<run>"), out=base / "local", progress=False)
    yield {"remote": remote, "local": local, "base": base}


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_cluster_row_equals_the_local_row(cluster_and_local: dict[str, Any]) -> None:
    remote, local = cluster_and_local["remote"], cluster_and_local["local"]
    assert remote.exit_code == local.exit_code == 0, [r.get("error") for r in remote.rows]
    for a, b in zip(remote.rows, local.rows, strict=True):
        assert differing(a, b) == [], a["job"]
        assert a["worker"].startswith("tcp://") and a["mode"] == "run" and a["attempt"] == 1
    assert remote.rows[0]["final_pos_error"] != remote.rows[1]["final_pos_error"]  # two seeds
    assert any(n.startswith("cluster: tcp://") and "s of job wall time" in n for n in remote.notes)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_every_file_came_home_with_its_sha256(cluster_and_local: dict[str, Any]) -> None:
    out = cluster_and_local["base"] / "cluster"
    for row in cluster_and_local["remote"].rows:
        job = out / row["job_dir"]
        files = json.loads(row["files"])
        names = {f["path"] for f in files}
        assert {"run.mcap", "logs/world.log", "logs/leader.log"} <= names, names
        for f in files:
            data = (job / f["path"]).read_bytes()
            assert len(data) == f["bytes"] and hashlib.sha256(data).hexdigest() == f["sha256"]
        assert row["recording"] == str(job / "run.mcap") and row["messages_lost"] == 0
        kept = json.loads((job / "result.json").read_text())
        assert kept["files"] == files
    assert not list((out / "jobs").glob("*.attempt-*"))  # every attempt folder renamed into place


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_resume_checks_the_files_it_keeps(cluster_and_local: dict[str, Any]) -> None:
    from formation.orchestrator.campaign import run_sweep

    out = cluster_and_local["base"] / "cluster"
    first = cluster_and_local["remote"].rows[0]
    (out / first["job_dir"] / "logs" / "world.log").write_text("not the run's log\n")
    again = run_sweep(campaign_from_dict(RAW, source="<run>"), out=out, resume=True, progress=False)
    assert (again.ran, again.skipped) == (1, 1)  # the damaged job ran again (here, locally)
    assert again.exit_code == 0


@pytest.mark.fast
def test_files_intact_and_the_disk_check(tmp_path: Path) -> None:
    from formation.orchestrator.campaign.cluster_run import DISK_MARGIN, files_intact, too_large
    from formation.orchestrator.campaign.cluster_task import folder_files

    (tmp_path / "logs").mkdir()
    (tmp_path / "run.mcap").write_bytes(b"x" * 3000)
    (tmp_path / "logs" / "world.log").write_text("ok\n")
    files = [f.as_dict() for f in folder_files(tmp_path)]
    assert [f["path"] for f in files] == ["logs/world.log", "run.mcap"]
    assert files_intact(tmp_path, files) and files_intact(tmp_path, None)
    (tmp_path / "run.mcap").write_bytes(b"y" * 3000)  # same size, other bytes
    assert not files_intact(tmp_path, files)
    (tmp_path / "run.mcap").unlink()
    assert not files_intact(tmp_path, files)
    assert too_large(10, DISK_MARGIN) and not too_large(10, DISK_MARGIN + 10)


@pytest.mark.fast
def test_the_cluster_note_names_workers_and_the_speed_up() -> None:
    from formation.orchestrator.campaign.cluster_run import cluster_note

    rows = [
        {"job": 0, "worker": "tcp://a:1", "wall_s": 4.0},
        {"job": 1, "worker": "tcp://b:1", "wall_s": 4.0},
        {"job": 2, "worker": "tcp://a:1", "wall_s": 4.0},
    ]
    assert cluster_note(rows, 6.0) == (
        "cluster: tcp://a:1: jobs 0, 2; tcp://b:1: jobs 1; 6.0 s for 12.0 s of job wall time "
        "(2.00x)"
    )


@pytest.mark.processes
def test_bad_clusters_and_spanning_runs_are_one_line(tmp_path: Path) -> None:
    (tmp_path / "m.toml").write_text("[campaign]\nscenario = 'faults-loss'\nmode = 'run'\n")
    proc = formation(
        "sweep", tmp_path / "m.toml", "--cluster", "tcp://127.0.0.1:9", "--out", tmp_path / "o"
    )
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "cannot reach a Dask scheduler" in proc.stderr and not (tmp_path / "o").exists()
    (tmp_path / "inv.toml").write_text("[hosts]\n")
    (tmp_path / "h.toml").write_text(
        "[campaign]\nscenario = 'faults-loss'\nmode = 'run'\nhosts = 'inv.toml'\n"
    )
    proc = formation(
        "sweep", tmp_path / "h.toml", "--cluster", "tcp://127.0.0.1:9", "--out", tmp_path / "o"
    )
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "its runs span hosts by themselves" in proc.stderr and not (tmp_path / "o").exists()


@pytest.mark.processes
@pytest.mark.timeout(120)
def test_a_cluster_without_run_workers_is_one_line(tmp_path: Path) -> None:
    from distributed import LocalCluster

    from formation.contract.errors import UserError
    from formation.orchestrator.campaign import run_sweep

    with LocalCluster(
        n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None
    ) as cluster:
        with pytest.raises(UserError, match="no worker has the 'run' resource") as err:
            run_sweep(
                campaign_from_dict(RAW, source="<run>"),
                out=tmp_path / "o",
                cluster=cluster.scheduler_address,
                progress=False,
            )
    assert "--resources run=1" in str(err.value) and "\n" not in str(err.value)
    assert not (tmp_path / "o").exists()


def _run_children(parent_of: int) -> list[tuple[int, int]]:
    """(pid, its parent) of every live run_child process whose grandparent is ``parent_of``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes()
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            gpid = int(
                (Path("/proc") / str(ppid) / "stat").read_text().rsplit(")", 1)[1].split()[1]
            )
        except (OSError, ValueError, IndexError):
            continue
        if b"formation.orchestrator.campaign.run_child" in cmd and gpid == parent_of:
            found.append((int(entry.name), ppid))
    return found


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_worker_killed_mid_run_is_retried_on_another(tmp_path: Path) -> None:
    import os
    import signal
    import threading
    import time

    from distributed import LocalCluster

    from formation.orchestrator.campaign import run_sweep

    raw = {"campaign": dict(RAW["campaign"], set=["run.T=3"])}
    result: dict[str, Any] = {}
    with LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        resources={"run": 1},
    ) as cluster:

        def sweep() -> None:
            result["outcome"] = run_sweep(
                campaign_from_dict(raw, source="<kill>"),
                out=tmp_path / "k",
                cluster=cluster.scheduler_address,
                progress=False,
            )

        thread = threading.Thread(target=sweep)
        thread.start()
        deadline = time.monotonic() + 120
        while not (children := _run_children(os.getpid())):
            assert time.monotonic() < deadline, "no job's run started on a worker within 120 s"
            time.sleep(0.2)
        orphan, worker_pid = children[0]
        os.kill(worker_pid, signal.SIGKILL)  # the worker of the running job, mid-run
        thread.join(timeout=240)
        assert not thread.is_alive(), "the sweep did not end within 240 s of the kill"
    outcome = result["outcome"]
    assert outcome.exit_code == 0, [r.get("error") for r in outcome.rows]
    assert [r["exit_code"] for r in outcome.rows] == [0, 0]
    assert sorted(r["attempt"] for r in outcome.rows) == [1, 2]  # the killed job's second attempt
    deadline = time.monotonic() + 30
    while Path(f"/proc/{orphan}").exists() and "Z" not in _state(orphan):
        assert time.monotonic() < deadline, "the killed worker's run still runs 30 s later"
        time.sleep(0.2)


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "Z"
