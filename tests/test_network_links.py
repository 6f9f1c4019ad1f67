"""Network links (``run.links = "network"``, ``--links network``) on one host: real processes,
real Zenoh on 127.0.0.1.

With nothing wrong on the network no neighbour's data is late, so the run drops nothing and
equals the reference to the bit, and its log verifies: ``replay --verify`` re-runs every law on
exactly the neighbour data the recording says it used. (A frozen follower stalls the whole
lockstep, so it cannot cause a network drop; only a path that fails between two followers while
both still reach the world does: the netns test of tests/test_multihost.py.)
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from formation.analysis.verify import verify
from formation.contract.trajectory import Trajectory
from formation.orchestrator import simulate
from tests.helpers import FORMATION, assert_same_trajectory, no_orphans  # noqa: F401  (autouse)

pytestmark = pytest.mark.processes

OVERRIDES = ["run.T=3"]


@pytest.fixture(scope="module")
def network_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path, Path]:
    d = tmp_path_factory.mktemp("network")
    proc = subprocess.run(
        [
            *FORMATION,
            "run",
            "paper-example-1",
            *[x for o in OVERRIDES for x in ("--set", o)],
            "--links",
            "network",
            "--set",
            "run.link_timeout_ms=1000",
            "--out",
            str(d / "run"),
            "--trajectory",
            str(d / "t.npz"),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1]), d / "run" / "run.mcap", d / "t.npz"


def test_network_links_with_nothing_wrong_drop_nothing_and_equal_the_reference(network_run) -> None:
    summary, _log, traj = network_run
    assert summary["links"] == "network"
    assert summary["network_drops"] == {} and summary["messages_dropped"] == 0, summary
    assert_same_trajectory(
        Trajectory.load(traj), simulate("paper-example-1", overrides=OVERRIDES).trajectory
    )


def test_the_network_links_log_verifies_and_reports_no_network_drops(
    network_run, tmp_path: Path
) -> None:
    _summary, log, _traj = network_run
    res = verify(str(log))
    assert res.ok, res.first_failure
    assert res.checked == res.expected == 5 * 300 and res.checks["reports"] > 0
    proc = subprocess.run(
        [*FORMATION, "report", str(log), "--out", str(tmp_path / "rep"), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1])["network_drops"] == {}


def test_a_bad_links_value_is_one_clear_line() -> None:
    proc = subprocess.run(
        [*FORMATION, "run", "paper-example-1", "--set", "run.links=wifi", "--no-record"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "run.links" in proc.stderr, proc.stderr
    proc = subprocess.run(
        [*FORMATION, "run", "paper-example-1", "--set", "run.link_timeout_ms=0", "--no-record"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 2 and "run.link_timeout_ms" in proc.stderr, proc.stderr
