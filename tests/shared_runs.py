"""Runs that tests of several files assert on, each started once per session (docs/testing.md,
"Shared runs"). ``tests/conftest.py`` imports the fixtures, so every test file can ask for them.

A distributed run costs some 3 s of CPU in start-ups alone (8 or 9 Python processes): a test
that asserts on a plain run (its row, its log, its trajectory) takes one of these instead of
starting its own. A test that needs its own flags, faults or timing starts its own run.

A shared run is not one test's: its processes carry a tag of their own (``own_tag``), and the
fixture checks that none of them is left once the run is over, as ``tests.helpers.no_orphans``
does for a test's own processes.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import uuid
from collections.abc import Iterator
from typing import Any

import pytest

from tests.helpers import FORMATION, TAG_VAR, assert_no_project_processes

# paper-example-1 for 2 s, recorded (test_recording.py, test_replay_report.py)
EX1_T = 2.0


@contextlib.contextmanager
def own_tag() -> Iterator[str]:
    """While in the block, processes started from this one carry a tag of their own; at its end
    none of them may be alive (``assert_no_project_processes``: the test fails naming them)."""
    tag = f"shared-{uuid.uuid4().hex}"
    before = os.environ.get(TAG_VAR)
    os.environ[TAG_VAR] = tag
    try:
        yield tag
    finally:
        if before is None:
            del os.environ[TAG_VAR]
        else:
            os.environ[TAG_VAR] = before
    assert_no_project_processes(tag=tag)


@pytest.fixture(scope="session")
def recorded_ex1(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One ``formation run paper-example-1 --set run.T=2.0`` by the CLI, recorded to the default
    path (``runs/<UTC stamp>-paper-example-1/run.mcap`` under ``cwd``), with ``--run-id``,
    ``--json`` and ``--trajectory cwd/traj.npz``. The dict: ``cwd``, ``log`` (the run.mcap),
    ``summary`` (the --json row), ``stdout``, ``stderr``, ``run_id``, ``T``."""
    cwd = tmp_path_factory.mktemp("rec")
    run_id = f"rec-{uuid.uuid4().hex[:8]}"
    args = ["run", "paper-example-1", "--set", f"run.T={EX1_T}", "--run-id", run_id]
    args += ["--json", "--trajectory", str(cwd / "traj.npz")]
    with own_tag():
        proc = subprocess.run(
            [*FORMATION, *args], capture_output=True, text=True, timeout=120, cwd=cwd, check=False
        )
    assert proc.returncode == 0, proc.stderr
    logs = sorted(cwd.glob("runs/*/run.mcap"))
    assert len(logs) == 1, list(cwd.rglob("*"))
    return {
        "cwd": cwd,
        "log": logs[0],
        "summary": json.loads(proc.stdout.strip().splitlines()[-1]),
        "stdout": proc.stdout,
        "stderr": proc.stderr,
        "run_id": run_id,
        "T": EX1_T,
    }
