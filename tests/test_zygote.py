"""The run's fork server (``orchestrator/zygote.py``; docs/architecture.md, "Start-up and
shutdown"): a run's local children are forked by one server that imported their modules once;
``FORMATION_SPAWN=exec`` starts each as ``python -m`` instead. Both give the reference's
trajectory, bit for bit; a killed server ends the run at once, named, and leaves nothing behind.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from formation.orchestrator.api import run, simulate
from tests.helpers import (  # noqa: F401 (no_orphans: a fixture)
    FORK_SERVER,
    FORMATION,
    Proc,
    assert_same_trajectory,
    fork_server_of,
    no_orphans,
    proc_info,
    wait_for,
)

SHORT = ["run.T=0.3"]
KILL_ENDS_RUN_S = 5.0  # measured ~0.1 s; the margin is for a loaded machine


def _run_watching(
    monkeypatch: pytest.MonkeyPatch, spawn: str
) -> tuple[Any, dict[int, Proc], dict[int, str]]:
    """A short run of paper-example-1 with FORMATION_SPAWN=spawn; its children and their
    parents as /proc shows them once all are started, and the children's names (comm)."""
    monkeypatch.setenv("FORMATION_SPAWN", spawn)
    seen: dict[int, Proc] = {}
    names: dict[int, str] = {}

    def on_started(pids: list[int], keys: Any) -> None:
        for pid in pids:
            p = proc_info(pid)
            assert p is not None, f"child {pid} gone before the run started"
            seen[pid] = p
            names[pid] = Path(f"/proc/{pid}/comm").read_text().strip()
            parent = proc_info(p.ppid)
            if parent is not None:
                seen[p.ppid] = parent

    res = run("paper-example-1", overrides=SHORT, on_started=on_started)
    return res, seen, names


@pytest.mark.processes
def test_the_children_are_forked_by_one_fork_server(monkeypatch: pytest.MonkeyPatch) -> None:
    """Each child's parent is the run's fork server; /proc shows each as the ``python -m
    formation.<role>`` it runs, with a name of its own for ``ps -o comm`` and top (PR_SET_NAME);
    the trajectory is the reference's."""
    res, seen, names = _run_watching(monkeypatch, "fork")
    ref = simulate("paper-example-1", overrides=SHORT)
    assert_same_trajectory(res.trajectory, ref.trajectory)
    children = [p for p in seen.values() if p.role != FORK_SERVER]
    servers = {p.ppid for p in children}
    assert len(children) == 7 and len(servers) == 1, seen  # world, leader, 5 followers
    server = seen[servers.pop()]
    assert server.role == FORK_SERVER and server.ppid == os.getpid(), server
    assert sorted(str(p.role) for p in children) == ["agent"] * 5 + ["leader", "world"]
    assert all(p.argv[-1] == "--die-with-parent" for p in children), children
    assert res.info["processes"]["agent 3"]["exit"] == 0, res.info["processes"]
    assert sorted(names.values()) == [
        *(f"fm-agent-{i}" for i in range(1, 6)),
        "fm-leader",
        "fm-world",
    ], names


@pytest.mark.processes
def test_the_exec_path_still_runs_bit_equal(monkeypatch: pytest.MonkeyPatch) -> None:
    """FORMATION_SPAWN=exec: every child is this process's own, started as ``python -m``."""
    res, seen, _ = _run_watching(monkeypatch, "exec")
    ref = simulate("paper-example-1", overrides=SHORT)
    assert_same_trajectory(res.trajectory, ref.trajectory)
    children = [p for p in seen.values() if p.pid != os.getpid()]
    assert len(children) == 7 and {p.ppid for p in children} == {os.getpid()}, seen


@pytest.mark.processes
def test_a_killed_fork_server_ends_the_run_at_once_naming_it(tmp_path: Path) -> None:
    """SIGKILL to the server of a running run: its children die with it (their death signal),
    the run ends within seconds with a line that names the server, and no process is left (the
    autouse ``no_orphans`` checks every process tagged by this test)."""
    orch = subprocess.Popen(
        [*FORMATION, "run", "paper-example-1", "--set", "run.T=20", "--realtime", "--no-record"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    try:
        assert orch.stderr is not None
        for line in orch.stderr:  # until the run says it runs (its tick 0)
            if ": running (startup" in line:
                break
        server = wait_for(lambda: fork_server_of(orch.pid), 10, "the run's fork server")
        os.kill(server.pid, signal.SIGKILL)
        killed = time.monotonic()
        _, err = orch.communicate(timeout=60)
        took = time.monotonic() - killed
    finally:
        if orch.poll() is None:
            orch.kill()
            orch.communicate()
    assert orch.returncode == 1, err
    assert f"fork server (zygote, pid {server.pid}) was killed by signal 9" in err, err
    assert "Traceback" not in err, err
    assert took <= KILL_ENDS_RUN_S, f"the run ended {took:.1f} s after the kill: {err}"
