"""A run-mode campaign on a Dask cluster across network namespaces (docs/experiments.md, "Run
mode on a cluster"): the scheduler and the sweep in one namespace, a ``run=1`` worker in each of
two others, eight short recorded runs. Each run's processes ran in its worker's namespace (by the
inode of /proc/PID/ns/net, as tests/test_multihost.py checks), both workers got jobs, every file
came home and verifies, and one worker killed mid-campaign still lets the campaign complete (a
job it finished whose result the sweep had not fetched yet is redone on the other: its result
died with it)."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests import netns

REASON = netns.unavailable()
pytestmark = [
    pytest.mark.multihost,
    pytest.mark.skipif(REASON is not None, reason=f"multi-host test: {REASON}"),
    pytest.mark.timeout(420),
]
DASK = str(Path(sys.executable).with_name("dask"))
ROLES = (b"formation.world", b"formation.leader", b"formation.agent", b"formation.recorder")


def live_runs() -> dict[str, set[int]]:
    """Every live run process's run id -> the inodes of the namespaces its processes run in."""
    runs: dict[str, set[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            args = (entry / "cmdline").read_bytes().split(b"\0")
            inode = os.stat(entry / "ns" / "net").st_ino
        except OSError:
            continue
        if len(args) > 3 and args[2] in ROLES and b"--run" in args:
            runs.setdefault(args[args.index(b"--run") + 1].decode(), set()).add(inode)
    return runs


def run_namespaces(seen: dict[str, set[int]], stop: threading.Event) -> None:
    """Until ``stop``: every run's id -> the inodes of the namespaces it ran in."""
    while not stop.is_set():
        for run, inodes in live_runs().items():
            seen.setdefault(run, set()).update(inodes)
        stop.wait(0.1)


def home_from(out: Path, address: str) -> bool:
    """A job that worker ``address`` ran is home (its result.json in place)."""
    for path in out.glob("jobs/*/result.json"):
        try:
            if f"//{address}:" in json.loads(path.read_text()).get("worker", ""):
                return True
        except (OSError, ValueError):
            continue
    return False


def test_a_campaign_across_two_worker_hosts(tmp_path: Path) -> None:
    h = netns.create(tmp_path)
    procs: list[subprocess.Popen[bytes]] = []
    stop = threading.Event()
    try:
        inode = {os.stat(f"/run/netns/{n}").st_ino: i for i, n in enumerate(h.names)}
        address = f"tcp://{h.addresses[0]}:8786"
        env = dict(os.environ, PYTHONPATH=os.environ.get("PYTHONPATH", ""))
        procs.append(
            subprocess.Popen(
                h.exec(
                    0,
                    DASK,
                    "scheduler",
                    "--host",
                    h.addresses[0],
                    "--port",
                    "8786",
                    "--no-dashboard",
                ),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                start_new_session=True,
                env=env,
            )
        )
        for i in (1, 2):
            (tmp_path / f"host{i}").mkdir()
            wenv = dict(env, TMPDIR=str(tmp_path / f"host{i}"))  # its own lock and attempt dirs
            procs.append(
                subprocess.Popen(
                    h.exec(
                        i,
                        DASK,
                        "worker",
                        address,
                        "--nworkers",
                        "1",
                        "--nthreads",
                        "1",
                        "--resources",
                        "run=1",
                        "--host",
                        h.addresses[i],
                        "--no-dashboard",
                    ),
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                    start_new_session=True,
                    env=wenv,
                )
            )
        (tmp_path / "c.toml").write_text(
            "[campaign]\nscenario = 'faults-loss'\nmode = 'run'\nseeds = '0:8'\n"
            "set = ['run.T=2']\nrecord = true\n"
        )
        seen: dict[str, set[int]] = {}
        watcher = threading.Thread(target=run_namespaces, args=(seen, stop), daemon=True)
        watcher.start()
        out = tmp_path / "out"
        sweep = subprocess.Popen(
            h.exec(
                0,
                sys.executable,
                "-m",
                "formation.cli",
                "sweep",
                str(tmp_path / "c.toml"),
                "--cluster",
                address,
                "--out",
                str(out),
                "--json",
                "--no-progress",
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=env,
        )
        procs.append(sweep)
        # kill worker 2 (its whole group: nanny and worker) when one of its runs has ended and
        # another is under way
        deadline = time.monotonic() + 240
        while True:
            assert sweep.poll() is None, "the sweep ended before worker 2 could be killed"
            assert time.monotonic() < deadline, "no run started on worker 2 within 240 s"
            live = live_runs()
            on_2 = {r for r, inos in live.items() if {inode.get(x) for x in inos} == {2}}
            ended_on_2 = {
                r for r, inos in list(seen.items()) if {inode.get(x) for x in inos} == {2}
            } - set(live)
            if on_2 and (ended_on_2 or home_from(out, h.addresses[2])):
                os.killpg(procs[2].pid, signal.SIGKILL)
                break
            time.sleep(0.05)
        stdout, stderr = sweep.communicate(timeout=300)
        stop.set()
        summary = json.loads(stdout.decode().splitlines()[-1])
        assert summary["exit_code"] == 0 and summary["ran"] == 8, stderr.decode()[-2000:]
        rows = json.loads((out / "sweep.json").read_text())["rows"]
        hosts_used = set()
        for row in rows:
            host = next(i for i in (1, 2) if f"//{h.addresses[i]}:" in row["worker"])
            hosts_used.add(host)
            assert {inode.get(x) for x in seen[row["run_id"]]} == {host}, row["job"]
            for f in json.loads(row["files"]):
                data = (out / row["job_dir"] / f["path"]).read_bytes()
                assert hashlib.sha256(data).hexdigest() == f["sha256"], f["path"]
        ran_in = {inode.get(x) for r in rows for x in seen[r["run_id"]]}
        ran_in |= {inode.get(x) for inos in seen.values() for x in inos} & {2}
        assert hosts_used <= {1, 2} and ran_in == {1, 2}  # both workers ran jobs
        assert any(r["attempt"] == 2 for r in rows)  # the killed worker's job, on worker 1
        assert "cluster: tcp://" in stderr.decode()
    finally:
        stop.set()
        for p in reversed(procs):
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except (ProcessLookupError, PermissionError):
                    p.terminate()
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait(timeout=5)
        netns.destroy(h)
