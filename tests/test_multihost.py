"""Followers on several hosts: three network namespaces joined by veth pairs, the world and the
orchestrator on the first, followers 1-2 launched over SSH (a real sshd) on the second,
followers 3-5 started by hand on the third. The result must equal the single-host reference to
1e-9, also with netem delay and loss on a link, and with TLS on.

Needs root and ``ip netns``: skipped with the reason where either is missing (CI runs as root).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from orchestrator import simulate
from tests import netns

REASON = netns.unavailable()
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"multi-host test: {REASON}")

PY = sys.executable
PORT = 7447
OVERRIDES = ["run.T=3"]


@pytest.fixture(scope="module")
def hosts(tmp_path_factory):
    sshd = netns.find_or_install_sshd()
    if sshd is None:
        pytest.skip("multi-host test: no sshd and it cannot be installed here")
    work = tmp_path_factory.mktemp("hosts")
    h = netns.create(work)
    try:
        netns.start_sshd(h, 1, sshd)
        yield h
    finally:
        netns.destroy(h)


def inventory(h, path: Path) -> Path:
    opts = json.dumps(netns.ssh_options(h))
    path.write_text(
        f"""[hosts]
world = "h0"
leader = "h0"
port = {PORT}
followers = {{ h1 = [1, 2], manual = [3, 4, 5] }}

[hosts.machines.h0]
address = "{h.addresses[0]}"
local = true

[hosts.machines.h1]
address = "{h.addresses[1]}"
user = "root"
python = "{PY}"
ssh_options = {opts}
"""
    )
    return path


def star_connect(h, proto: str) -> list[str]:
    """What a hand-started follower connects to (the run's star): the orchestrator at PORT, the
    world beside it at PORT + 1, gossip off (orchestrator/placement.py)."""
    return ["--connect", f"{proto}/{h.addresses[0]}:{PORT}", "--connect", f"{proto}/{h.addresses[0]}:{PORT + 1}",
            "--no-gossip"]


def processes_of(run_id: str) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if run_id.encode() in (entry / "cmdline").read_bytes():
                    stat = (entry / "stat").read_text()
                    if stat.rsplit(")", 1)[-1].split()[0] != "Z":
                        out.append(int(entry.name))
            except OSError:
                pass
    return out


def run_across(h, tmp: Path, extra: list[str] = (), manual_extra: list[str] = ()) -> tuple[dict, np.lib.npyio.NpzFile]:
    run_id = f"mh-{uuid.uuid4().hex[:8]}"
    traj = tmp / f"{run_id}.npz"
    cmd = h.exec(0, PY, "-m", "cli", "run", "paper-example-1", *sum((["--set", o] for o in OVERRIDES), []),
                 "--hosts", str(inventory(h, tmp / "hosts.toml")), "--run-id", run_id, "--json", "--no-record",
                 "--trajectory", str(traj), "--join-timeout", "30", *extra)
    start = time.monotonic()
    orch = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    manual = []
    try:
        for fid in (3, 4, 5):  # by hand, on the third host: they connect (with retries) until joined
            manual.append(subprocess.Popen(
                h.exec(2, PY, "-m", "agent", "--id", str(fid), "--run", run_id, "--join-timeout", "30",
                       *star_connect(h, "tls" if "--tls" in extra else "tcp"), *manual_extra),
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
        out, err = orch.communicate(timeout=240)
        assert orch.returncode == 0, f"the run failed: {err[-3000:]}"
        for p in manual:
            p.wait(timeout=30)
    finally:
        for p in [orch, *manual]:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
    wall = time.monotonic() - start
    assert orch.returncode == 0, f"the run failed: {err[-2000:]}"
    for p in manual:
        assert p.returncode == 0, p.stderr.read()
    end = time.monotonic() + 10
    while processes_of(run_id) and time.monotonic() < end:
        time.sleep(0.05)
    assert not processes_of(run_id), f"processes of {run_id} survived the run"
    summary = json.loads(out.strip().splitlines()[-1])
    summary["test_wall_s"] = wall
    return summary, np.load(traj)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    path = tmp_path_factory.mktemp("ref") / "ref.npz"
    simulate("paper-example-1", OVERRIDES, trajectory=path)
    return np.load(path)


def assert_equal_to_reference(traj, ref) -> None:
    for name in ("p", "v", "p0hat", "v0hat", "u", "p0", "v0"):
        diff = float(np.max(np.abs(traj[name] - ref[name])))
        assert diff <= 1e-9, f"{name} differs from the single-host reference by {diff:.3g}"


def test_across_three_hosts_equals_the_reference(hosts, reference, tmp_path):
    summary, traj = run_across(hosts, tmp_path)
    assert_equal_to_reference(traj, reference)
    print(f"\n3 hosts, plain TCP: {summary['ticks_per_s']} ticks/s, startup {summary['startup_s']} s")


def test_with_netem_delay_and_loss_equals_the_reference(hosts, reference, tmp_path):
    applied = netns.impair(hosts, 1, delay_ms=2.0, loss=0.01)
    try:
        summary, traj = run_across(hosts, tmp_path)
    finally:
        netns.clear_impairment(hosts, 1)
    assert_equal_to_reference(traj, reference)
    print(f"\n3 hosts, {applied} on the SSH host's link: {summary['ticks_per_s']} ticks/s")


def test_with_tls_equals_the_reference(hosts, reference, tmp_path):
    certs = tmp_path / "certs"
    proc = subprocess.run([PY, "-m", "cli", "certs", str(certs),
                           *sum((["--host", f"h{i}={a}"] for i, a in enumerate(hosts.addresses)), [])],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    summary, traj = run_across(hosts, tmp_path, extra=["--tls", str(certs)],
                               manual_extra=["--tls", str(certs), "--tls-host", "h2"])
    assert_equal_to_reference(traj, reference)
    print(f"\n3 hosts, TLS: {summary['ticks_per_s']} ticks/s")
