"""Followers on several hosts: three network namespaces joined by veth pairs, the world and the
orchestrator on the first, followers 1-2 launched over SSH (a real sshd) on the second,
followers 3-5 started by hand on the third (with the commands the run prints: a machine of the
inventory with ``manual = true``). The result must equal the single-host reference to the bit
(every array of the trajectory file), also with netem delay and loss on a link (whose drop
counters must show the loss), and with TLS on.

Followers talk to their graph neighbours directly (docs/architecture.md), so a fault between two
follower hosts cuts exactly the formation links across it: with followers spread over all three
namespaces (1 beside the world, 2-3 on the second, 4-5 on the third) and network links, an
nftables rule that drops all traffic between the second and the third for a while shows
``network`` drops on the links 2-4 and 3-5 only, both ways; the links to the world stay up, the
run completes, and its log verifies. With emulated links the same placement equals the reference.

While each run is live, every process of it is found in /proc and its placement checked: its
network namespace (the inode of /proc/PID/ns/net against /run/netns/NAME) is its host's, and a
follower placed on the SSH host runs under that host's sshd (its parent is an sshd session
process, a descendant of the sshd the test started).

Needs root and ``ip netns``: skipped with the reason where either is missing (CI runs as root).
"""

from __future__ import annotations

import contextlib
import json
import os
import shlex
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation.orchestrator import simulate
from tests import netns
from tests.helpers import all_processes, proc_info

REASON = netns.unavailable()
pytestmark = [
    pytest.mark.multihost,
    pytest.mark.skipif(REASON is not None, reason=f"multi-host test: {REASON}"),
    # a run over SSH across three namespaces waits up to 240 s for its end (and the first test
    # sets up the hosts: sshd, keys, namespaces)
    pytest.mark.timeout(360),
]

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


DEFAULT_PLACEMENT = {"h1": (1, 2), "h2": (3, 4, 5)}  # h1: over SSH; h2: by hand (manual = true)


def remote_python(directory: Path, sources: str | None = None, slow_start_s: float = 0) -> str:
    """The interpreter a host of the inventory runs: PY importing ``sources``, or else the
    sources this test imports (its PYTHONPATH, e.g. a git worktree's: ssh passes no environment,
    and PY's own installation may point at another checkout, whose build the run would refuse).
    ``slow_start_s``: every Python it starts (but one with ``-S``, no site) first sleeps that
    long in a ``sitecustomize``, as imports take on a loaded host."""
    path = sources or os.environ.get("PYTHONPATH") or ""
    if slow_start_s:
        slow = directory / f"slow-{uuid.uuid4().hex[:6]}"
        slow.mkdir()
        (slow / "sitecustomize.py").write_text(f"import time\ntime.sleep({slow_start_s!r})\n")
        path = f"{slow}:{path}" if path else str(slow)
    if not path:
        return PY
    script = directory / f"python-{uuid.uuid4().hex[:6]}"
    script.write_text(f'#!/bin/sh\nPYTHONPATH={shlex.quote(path)} exec {shlex.quote(PY)} "$@"\n')
    script.chmod(0o755)
    return str(script)


def inventory(
    h,
    path: Path,
    placement: dict[str, tuple[int, ...]] = DEFAULT_PLACEMENT,
    h2: str = "manual",
    machines: str = "",
    h1_python: str | None = None,
) -> Path:
    """The inventory: h0 this host, h1 over SSH, h2 a machine whose followers are started by hand
    (``h2="manual"``: ``manual = true``) or one reached over SSH (``h2="ssh"``; it runs no sshd);
    ``machines``: more ``[hosts.machines.NAME]`` tables (``{opts}``: h1's ssh options);
    ``h1_python``: h1's interpreter (else :func:`remote_python`'s)."""
    py = h1_python or remote_python(path.parent)
    h2_how = (
        "manual = true"
        if h2 == "manual"
        else f'user = "root"\npython = "{py}"\nssh_options = {{opts}}'
    )
    opts = json.dumps(netns.ssh_options(h))
    followers = ", ".join(f"{host} = {list(ids)}" for host, ids in placement.items())
    path.write_text(
        f"""[hosts]
world = "h0"
leader = "h0"
port = {PORT}
followers = {{ {followers} }}

[hosts.machines.h0]
address = "{h.addresses[0]}"
local = true

[hosts.machines.h1]
address = "{h.addresses[1]}"
user = "root"
python = "{py}"
ssh_options = {opts}

[hosts.machines.h2]
address = "{h.addresses[2]}"
{h2_how.replace("{opts}", opts)}
{machines.replace("{opts}", opts)}
"""
    )
    return path


class StderrLines(threading.Thread):
    """Reads a process's stderr line by line (kept, with the time each came) for the test to
    wait on, with a deadline."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        super().__init__(name="stderr-lines", daemon=True)
        self.proc = proc
        self.lines: list[tuple[float, str]] = []
        self.done = False
        self.cond = threading.Condition()

    def run(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            with self.cond:
                self.lines.append((time.monotonic(), line.rstrip("\n")))
                self.cond.notify_all()
        with self.cond:
            self.done = True
            self.cond.notify_all()

    def wait_for(self, predicate, timeout_s: float, what: str):
        """The first value ``predicate(lines)`` gives that is not None, within the deadline."""
        end = time.monotonic() + timeout_s
        with self.cond:
            while (got := predicate(self.lines)) is None:
                left = end - time.monotonic()
                if self.done or left <= 0:
                    pytest.fail(
                        f"waited {timeout_s:g} s for {what}; the run said: "
                        f"{[ln for _, ln in self.lines][-5:]}"
                    )
                self.cond.wait(timeout=left)
            return got

    @property
    def text(self) -> str:
        return "\n".join(ln for _, ln in self.lines)


def manual_commands(
    lines: list[tuple[float, str]], ids: tuple[int, ...]
) -> dict[int, list[str]] | None:
    """The commands the run printed for its hand-started followers (``formation agent --id I ...``,
    the line after "started by hand with:"), once all of ``ids`` are there."""
    found: dict[int, list[str]] = {}
    for _t, line in lines:
        words = shlex.split(line)
        if words[:2] == ["formation", "agent"] and "--id" in words:
            found[int(words[words.index("--id") + 1])] = words[2:]
    return found if set(ids) <= set(found) else None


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


@dataclass(frozen=True)
class Seen:
    """One process of the run as /proc showed it while the run was live."""

    pid: int
    host: str  # the namespace it runs in: "h0".."h2", or "elsewhere"
    parent: str  # the command name (comm) of its parent
    ancestors: tuple[int, ...]  # parent, grandparent, ... up to pid 1
    orchestrator_alive: bool  # the run was not over when this was seen


def netns_inode(pid: int) -> int | None:
    try:
        return os.stat(f"/proc/{pid}/ns/net").st_ino
    except OSError:
        return None


def comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return "?"


class PlacementWatch(threading.Thread):
    """Polls /proc (with a deadline) for the run's world, leader and followers 1-5 until each
    has been seen once, noting where it runs and under whom."""

    ROLES = ("world", "leader", *(f"agent {i}" for i in range(1, 6)))

    def __init__(
        self, h, run_id: str, orch: subprocess.Popen[str], timeout_s: float = 60.0
    ) -> None:
        super().__init__(name="placement-watch", daemon=True)
        self.run_id, self.orch, self.timeout_s = run_id, orch, timeout_s
        self.hosts = {
            os.stat(f"/run/netns/{name}").st_ino: f"h{i}" for i, name in enumerate(h.names)
        }
        self.seen: dict[str, Seen] = {}

    def role_of(self, argv: tuple[str, ...]) -> str | None:
        """'world', 'leader' or 'agent I' for a Python process of this run (not its ssh client)."""
        if len(argv) < 3 or not Path(argv[0]).name.startswith("python") or argv[1] != "-m":
            return None
        role = argv[2].removeprefix("formation.")
        if self.run_id not in argv or role not in ("world", "leader", "agent"):
            return None
        return f"agent {argv[argv.index('--id') + 1]}" if role == "agent" else role

    def run(self) -> None:
        end = time.monotonic() + self.timeout_s
        while (
            len(self.seen) < len(self.ROLES) and time.monotonic() < end and self.orch.poll() is None
        ):
            for p in all_processes():
                role = self.role_of(p.argv)
                if role is None or role in self.seen or p.state == "Z":
                    continue
                inode = netns_inode(p.pid)
                chain, up = [], p.ppid
                while up > 1 and (info := proc_info(up)) is not None:
                    chain.append(up)
                    up = info.ppid
                alive = self.orch.poll() is None and proc_info(p.pid) is not None
                self.seen[role] = Seen(
                    p.pid, self.hosts.get(inode, "elsewhere"), comm(p.ppid), tuple(chain), alive
                )
            time.sleep(0.02)  # a poll of other processes' /proc entries, not a synchronisation


def assert_placed(
    h,
    watch: PlacementWatch,
    orch_pid: int,
    placement: dict[str, tuple[int, ...]] = DEFAULT_PLACEMENT,
) -> None:
    """World and leader on h0 under the orchestrator (through its fork server), followers on h1
    under its sshd, followers on h2 started by this test (and those of neither, on h0 under the
    orchestrator), each seen while the run was live."""
    missing = [r for r in watch.ROLES if r not in watch.seen]
    assert not missing, f"not seen while the run was live: {missing} (seen: {watch.seen})"
    for role, seen in watch.seen.items():
        assert seen.orchestrator_alive, f"{role} was seen only after the run had ended: {seen}"
    host_of = {i: host for host, ids in placement.items() for i in ids}
    want = {
        "world": "h0",
        "leader": "h0",
        **{f"agent {i}": host_of.get(i, "h0") for i in range(1, 6)},
    }
    wrong = [
        f"{role} runs in {watch.seen[role].host}'s network namespace, not {host}'s"
        for role, host in want.items()
        if watch.seen[role].host != host
    ]
    assert not wrong, "; ".join(wrong)
    assert h.sshd is not None
    for fid in placement.get("h1", ()):
        seen = watch.seen[f"agent {fid}"]
        assert seen.parent.startswith("sshd") and h.sshd.pid in seen.ancestors, (
            f"follower {fid} does not run under h1's sshd (pid {h.sshd.pid}): {seen}"
        )
        assert orch_pid not in seen.ancestors, f"follower {fid} is a local child of the run: {seen}"
    on_h1 = placement.get("h1", ())
    if len(on_h1) >= 2:
        # One SSH connection to h1 for all (ControlMaster): the same sshd connection process
        # forked every session (one connection each would give each its own).
        first = {watch.seen[f"agent {fid}"].ancestors[0] for fid in on_h1}
        assert len(first) == 1, (
            f"followers {on_h1} came over several SSH connections (sshd pids {first})"
        )
    for role in ("world", "leader", *(f"agent {i}" for i in range(1, 6) if i not in host_of)):
        # forked by the run's fork server, the orchestrator's child (FORMATION_SPAWN=exec: the
        # orchestrator's own child)
        assert orch_pid in watch.seen[role].ancestors[:2], (role, watch.seen[role])
    for fid in placement.get("h2", ()):
        assert watch.seen[f"agent {fid}"].ancestors[0] == os.getpid(), watch.seen[f"agent {fid}"]


def run_across(
    h,
    tmp: Path,
    extra: tuple[str, ...] = (),
    manual_extra: tuple[str, ...] = (),
    placement: dict[str, tuple[int, ...]] = DEFAULT_PLACEMENT,
    overrides: tuple[str, ...] = (),
    record: Path | None = None,
    while_running=None,
) -> tuple[dict, Any]:
    """One run across the three hosts; its --json summary and its trajectory file (np.load).
    Run from ``tmp`` (relative paths in ``extra`` are relative to it). The followers on h2 are
    started here, by hand, with the commands the run prints for them (plus ``manual_extra``), as
    a person would; with ``record`` (a directory) the run is recorded there (those commands then
    name the recorder too).
    ``while_running(tick0_at)`` is called once the run has started tick 0. Fails unless every
    process was placed where the inventory says (assert_placed)."""
    run_id = f"mh-{uuid.uuid4().hex[:8]}"
    traj = tmp / f"{run_id}.npz"
    sets = [a for o in (*OVERRIDES, *overrides) for a in ("--set", o)]
    recording = ["--out", str(record)] if record is not None else ["--no-record"]
    cmd = h.exec(
        0,
        PY,
        "-m",
        "formation.cli",
        "run",
        "paper-example-1",
        *sets,
        "--hosts",
        str(inventory(h, tmp / "hosts.toml", placement)),
        "--run-id",
        run_id,
        "--json",
        *recording,
        "--trajectory",
        str(traj),
        "--join-timeout",
        "30",
        *extra,
    )
    start = time.monotonic()
    orch = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp)
    err_lines = StderrLines(orch)  # the one reader of its stderr (communicate() would be a second)
    err_lines.start()
    stdout: list[str] = []
    out_reader = threading.Thread(
        target=lambda: stdout.append(orch.stdout.read()), name="stdout", daemon=True
    )
    out_reader.start()
    watch = PlacementWatch(h, run_id, orch)
    watch.start()
    manual = []
    hand = placement.get("h2", ())
    try:
        commands = err_lines.wait_for(
            lambda lines: manual_commands(lines, hand), 60, f"the commands for followers {hand}"
        )
        for fid in hand:  # by hand, on the third host: they connect (with retries) until joined
            args = commands[fid]
            assert "--join-timeout" in args and ("--wait-recorder" in args) == (
                record is not None
            ), args
            # complete: with --tls, the certificate this machine presents (issue 25)
            assert ("--tls" in args) == ("--tls-host" in args), args
            manual.append(
                subprocess.Popen(
                    h.exec(2, PY, "-m", "formation.agent", *args, *manual_extra),
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.PIPE,
                    text=True,
                    cwd=tmp,
                )
            )
        if while_running is not None:
            tick0 = err_lines.wait_for(
                lambda lines: next((t for t, ln in lines if ": running" in ln), None),
                90,
                "the run to start tick 0",
            )
            while_running(tick0)
        orch.wait(timeout=240)
        out_reader.join(timeout=10)
        err_lines.join(timeout=10)
        out = "".join(stdout)
        err = err_lines.text
        if orch.returncode != 0:  # what the hand-started followers said too
            for p in manual:
                if p.poll() is None:
                    p.kill()
            said_by_hand = [
                f"follower {fid}: " + p.communicate(timeout=30)[1][-800:]
                for fid, p in zip(hand, manual, strict=False)
            ]
            pytest.fail(f"the run failed: {err[-3000:]}\n" + "\n".join(said_by_hand))
        for p in manual:
            p.wait(timeout=30)
    finally:
        for p in [orch, *manual]:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
        watch.join(timeout=10)
    wall = time.monotonic() - start
    for p in manual:
        assert p.returncode == 0, p.stderr.read()
    end = time.monotonic() + 10
    while processes_of(run_id) and time.monotonic() < end:
        time.sleep(0.05)
    assert not processes_of(run_id), f"processes of {run_id} survived the run"
    assert_placed(h, watch, orch.pid, placement)
    summary = json.loads(out.strip().splitlines()[-1])
    summary["test_wall_s"] = wall
    return summary, np.load(traj)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    path = tmp_path_factory.mktemp("ref") / "ref.npz"
    simulate("paper-example-1", overrides=OVERRIDES, trajectory=path)
    return np.load(path)


def assert_equal_to_reference(traj, ref) -> None:
    """Every array of the trajectory file equal to the reference's, bit for bit (atol = 0)."""
    assert sorted(traj.files) == sorted(ref.files), (traj.files, ref.files)
    for name in ref.files:
        if name == "meta":  # the file's scenario and mode ("run" against "simulate"), not an array
            continue
        a, b = traj[name], ref[name]
        assert a.shape == b.shape and a.dtype == b.dtype, (
            f"{name}: {a.shape} {a.dtype} vs {b.shape} {b.dtype}"
        )
        if not np.array_equal(a, b):
            first = np.argwhere(a != b)[0]
            diff = np.max(np.abs(a.astype(float) - b.astype(float)))
            pytest.fail(
                f"{name} differs from the single-host reference (max {diff:.3g}, first at {first})"
            )


def test_across_three_hosts_equals_the_reference(hosts, reference, tmp_path):
    summary, traj = run_across(hosts, tmp_path)
    assert_equal_to_reference(traj, reference)
    print(
        f"\n3 hosts, plain TCP: {summary['ticks_per_s']} ticks/s, startup {summary['startup_s']} s"
    )


def test_with_netem_delay_and_loss_equals_the_reference(hosts, reference, tmp_path):
    applied = netns.impair(hosts, 1, delay_ms=2.0, loss=0.01)
    try:
        summary, traj = run_across(hosts, tmp_path)
        dropped = netns.impairment_drops(hosts, 1)
    finally:
        netns.clear_impairment(hosts, 1)
    # The loss was there: the link's own counters show packets of the run dropped.
    assert dropped > 0, f"{applied}: no packet dropped on the SSH host's link during the run"
    assert_equal_to_reference(traj, reference)
    print(
        f"\n3 hosts, {applied} on the SSH host's link: {dropped} packets dropped, "
        f"{summary['ticks_per_s']} ticks/s"
    )


def test_with_tls_and_auth_from_relative_paths_recorded_equals_the_reference(
    hosts, reference, tmp_path
):
    """docs/multi-host.md as written: ``--tls certs/`` and ``--auth auth.txt`` relative to where
    ``formation run`` is typed (they reach the SSH host as absolute paths, where the same files
    are: the namespaces share one file system), recorded, the hand-started followers started with
    the printed commands pasted as printed (recorder endpoint, --wait-recorder and, issue 25,
    --tls-host h2 included)."""
    names = [a for i, addr in enumerate(hosts.addresses) for a in ("--host", f"h{i}={addr}")]
    proc = subprocess.run(
        [PY, "-m", "formation.cli", "certs", "certs/", *names],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    (tmp_path / "auth.txt").write_text("alice:correct-horse\n")
    summary, traj = run_across(
        hosts,
        tmp_path,
        extra=("--tls", "certs/", "--auth", "auth.txt"),
        record=tmp_path / "rec",
    )
    assert_equal_to_reference(traj, reference)
    assert summary["recording_complete"] and summary["messages_lost"] == 0, summary
    print(f"\n3 hosts, TLS and a password, recorded: {summary['ticks_per_s']} ticks/s")


def test_an_unreachable_ssh_host_is_named_with_its_address_exit_3(hosts, tmp_path):
    """Item 6: follower 1 placed on h2, which runs no sshd: the run exits 3 (a process did not
    join) with one line naming the follower, the host and its address, and ssh's own words."""
    inv = inventory(hosts, tmp_path / "hosts.toml", {"h2": (1,)}, h2="ssh")
    proc = subprocess.run(
        hosts.exec(
            0,
            PY,
            "-m",
            "formation.cli",
            "run",
            "paper-example-1",
            "--set",
            "run.T=1",
            "--hosts",
            str(inv),
            "--no-record",
            "--join-timeout",
            "30",
        ),
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 3, proc.stderr
    # the error line; (issue 16) a failed run also says where the processes' logs are
    lines = [
        ln
        for ln in proc.stderr.strip().splitlines()
        if ln.startswith("formation run:") and "the processes' logs" not in ln
    ]
    assert len(lines) == 1, proc.stderr
    line = lines[0]
    assert f"agent 1 on h2 ({hosts.addresses[2]}) exited with code 255 before joining" in line, line
    assert "ssh" in line and "Connection refused" in line, line


def test_a_stopped_remote_follower_dies_with_a_killed_orchestrator(hosts, tmp_path):
    """Item 3 over SSH: follower 1 on h1 stopped (SIGSTOP), then the orchestrator SIGKILLed: 3 s
    later nothing of the run is left on any host: not the stopped follower under h1's sshd, not
    the other one, not the local children, not the SSH connection."""
    import signal

    run_id = f"mh-{uuid.uuid4().hex[:8]}"
    inv = inventory(hosts, tmp_path / "hosts.toml", {"h1": (1, 2)})
    orch = subprocess.Popen(
        hosts.exec(
            0,
            PY,
            "-m",
            "formation.cli",
            "run",
            "paper-example-1",
            "--set",
            "run.T=30",
            "--realtime",
            "--hosts",
            str(inv),
            "--run-id",
            run_id,
            "--no-record",
        ),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert orch.stderr is not None
        for line in orch.stderr:
            if ": running (startup" in line:
                break
        else:
            pytest.fail(f"the run did not start (exit {orch.wait()})")
        remote = [
            p
            for p in all_processes()
            if run_id in p.argv
            and p.argv[1:3] == ("-m", "formation.agent")
            and p.argv[p.argv.index("--id") + 1] == "1"
            and comm(p.ppid).startswith("sshd")
        ]
        assert len(remote) == 1, remote
        os.kill(remote[0].pid, signal.SIGSTOP)
        orch.kill()
        orch.wait(timeout=10)
        killed = time.monotonic()
        left = processes_of(run_id)
        while left and time.monotonic() < killed + 3.0:
            time.sleep(
                0.05
            )  # polls /proc with a deadline: watching other processes, no synchronisation
            left = processes_of(run_id)
    finally:
        if orch.poll() is None:
            orch.kill()
            orch.wait(timeout=10)
    survivors = [str(proc_info(pid)) for pid in left]
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, "3 s after the orchestrator's SIGKILL: " + "; ".join(survivors)


# --------------------------------------------------------------------------------------------
# A cut between two follower hosts: network links
# --------------------------------------------------------------------------------------------

SPREAD = {"h1": (2, 3), "h2": (4, 5)}  # follower 1 beside the world on h0
CUT_PATHS = {"2->4", "4->2", "3->5", "5->3"}  # paper-example-1's edges 2-4 and 3-5 cross h1-h2
LEASE_MS = 5000  # longer than the cut: the links between h1 and h2 outlive it (TCP retransmits)


def test_spread_over_three_hosts_with_emulated_links_equals_the_reference(
    hosts, reference, tmp_path
):
    summary, traj = run_across(hosts, tmp_path, placement=SPREAD)
    assert_equal_to_reference(traj, reference)
    assert summary["network_drops"] == {} and summary["messages_dropped"] == 0, summary


def test_a_cut_between_two_follower_hosts_drops_only_the_links_across_it(hosts, tmp_path):
    """network links; from 1 s after tick 0, for 1 s, all traffic between h1 and h2 dropped
    (nftables on the bridge): only 2-4 and 3-5 show network drops, both ways; no follower is lost,
    the links to the world stay up, the drops stop once the cut is gone, and the log verifies."""
    from formation.analysis.logfile import open_log
    from formation.analysis.verify import verify
    from formation.contract.messages.lockstep import OUT, decode_out

    window: dict[str, float] = {}

    def cut_for_a_while(tick0: float) -> None:
        # the fault's schedule (wall time, as a freeze's duration), not a synchronisation
        time.sleep(max(tick0 + 1.0 - time.monotonic(), 0.0))
        netns.cut(hosts, 1, 2)
        window["on"] = time.monotonic()
        try:
            time.sleep(1.0)
        finally:
            window["dropped"] = netns.cut_drops(hosts)
            netns.uncut(hosts)
            window["off"] = time.monotonic()

    log = tmp_path / "cut"
    try:
        summary, _traj = run_across(
            hosts,
            tmp_path,
            placement=SPREAD,
            record=log,
            while_running=cut_for_a_while,
            extra=("--links", "network", "--lease-ms", str(LEASE_MS), "--speed", "1"),
            overrides=(
                "run.T=6",
                "run.link_timeout_ms=50",
                f"run.loss_deadline_s={LEASE_MS / 1000:g}",
            ),
        )
    finally:
        netns.uncut(hosts)
    assert window.get("dropped", 0) > 0, f"the cut dropped no packet: {window}"
    drops = summary["network_drops"]
    assert set(drops) == CUT_PATHS, (
        f"network drops on {drops}, expected exactly the paths {sorted(CUT_PATHS)}"
    )
    assert summary["followers_lost"] == [] and summary["link_down_edge_ticks"] == {
        "range": 0,
        "fault": 0,
        "endpoint_lost": 0,
    }
    assert set(summary["messages_dropped_by_cause"]) <= {"late"}, summary[
        "messages_dropped_by_cause"
    ]
    # when: from the log, the ticks each path went without its neighbour's data
    run = open_log(log / "run.mcap")
    ticks = []
    for _topic, _ns, payload in run.messages(
        {c.topic for c in run.run_channels if c.topic.endswith("/out")}
    ):
        out = decode_out(payload, 2)
        if out.type == OUT and out.unheard:
            ticks.append(out.k)
    assert ticks and max(ticks) < 600 - 100, (
        f"network drops at ticks {min(ticks)}..{max(ticks)} of 600"
    )
    res = verify(str(log / "run.mcap"))
    assert res.ok, res.first_failure
    assert res.checked == res.expected == 5 * 600
    print(
        f"\ncut h1-h2 for {window['off'] - window['on']:.2f} s: "
        f"{window['dropped']} packets dropped; network "
        f"drops {drops} at ticks {min(ticks)}-{max(ticks)}; {summary['ticks_per_s']} ticks/s"
    )


# --------------------------------------------------------------------------------------------
# Failed runs leave nothing behind, on any host (issue 25)
# --------------------------------------------------------------------------------------------


def other_build(root: Path) -> str:
    """A copy of this test's sources with one comment more: another build (its sources hash
    differs), as a host on another commit runs; the directory to import it from."""
    from formation.contract.version import ROOT

    package = root / "formation"
    package.mkdir(parents=True)
    for entry in (ROOT / "formation").iterdir():
        if entry.is_symlink():
            target = (ROOT / "formation" / os.readlink(entry)).resolve()
            copy = root / target.name
            if not copy.exists():
                subprocess.run(
                    ["cp", "-r", str(target), str(copy)], check=True, capture_output=True
                )
            (package / entry.name).symlink_to(f"../{target.name}")
        elif entry.is_file():
            (package / entry.name).write_bytes(entry.read_bytes())
    with open(root / "agent" / "__init__.py", "a") as f:
        f.write("\n# another build\n")
    return str(root)


def test_no_remote_process_outlives_a_failed_run(hosts, tmp_path):
    """Follower 3 on a machine "h1b" (h1's address, its own settings) fails at start, three ways:
    another build (refused by the version check), a venv that is not there, no TLS bundle for
    h1b. Each run exits 3 naming follower 3 and h1b, and within 1 s of the run's exit nothing of
    it is left in any namespace: not followers 1-2 under h1's sshd (which may still have been
    importing when the run failed: here their Python sleeps 4 s at start-up, before it could
    ask for a death signal itself), not the local children, not the SSH connections."""
    names = [
        a for i, addr in enumerate(hosts.addresses) for a in ("--host", f"h{i}={addr}")
    ]  # no bundle for h1b
    made = subprocess.run(
        [PY, "-m", "formation.cli", "certs", "certs/", *names],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        cwd=tmp_path,
    )
    assert made.returncode == 0, made.stderr
    h1b = f'[hosts.machines.h1b]\naddress = "{hosts.addresses[1]}"\nuser = "root"\n'
    h1b += "ssh_options = {opts}\n"
    cases = {
        "another build": (
            f'python = "{remote_python(tmp_path, other_build(tmp_path / "other"))}"',
            (),
            "sources",
        ),
        "a venv that is not there": ('venv = "/nonexistent/formation/.venv"', (), "127"),
        "no TLS bundle": (
            f'python = "{remote_python(tmp_path)}"',
            ("--tls", "certs/"),
            "h1b's bundle is not there",
        ),
    }
    slow = remote_python(tmp_path, slow_start_s=4.0)
    report = []
    for what, (how, extra, said) in cases.items():
        run_id = f"mh-{uuid.uuid4().hex[:8]}"
        inv = inventory(
            hosts,
            tmp_path / "hosts.toml",
            {"h1": (1, 2), "h1b": (3,)},
            machines=h1b + how,
            h1_python=slow,
        )
        proc = subprocess.run(
            hosts.exec(
                0,
                PY,
                "-m",
                "formation.cli",
                "run",
                "paper-example-1",
                "--set",
                "run.T=1",
                "--hosts",
                str(inv),
                "--run-id",
                run_id,
                "--no-record",
                "--join-timeout",
                "60",
                *extra,
            ),
            capture_output=True,
            text=True,
            timeout=180,
            check=False,
            cwd=tmp_path,
        )
        exited = time.monotonic()
        left = processes_of(run_id)
        while left and time.monotonic() < exited + 1.0:
            time.sleep(0.02)  # polls /proc with a deadline: watching other processes
            left = processes_of(run_id)
        survivors = [str(proc_info(pid)) for pid in left]
        for pid in left:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, 9)
        assert proc.returncode == 3, f"{what}: exit {proc.returncode}: {proc.stderr}"
        assert "agent 3" in proc.stderr and "h1b" in proc.stderr and said in proc.stderr, (
            f"{what}: {proc.stderr}"
        )
        assert not left, f"{what}: 1 s after the run's exit: " + "; ".join(survivors)
        report.append(f"{what}: {proc.stderr.strip().splitlines()[0][:160]}")
    print("\n" + "\n".join(report))


def test_a_silent_host_loses_its_followers_not_the_world(hosts, tmp_path):
    """Issue 25, the right culprit: followers 1-2 on h1 over SSH; a second into the run h1's
    link is set down, then its followers are SIGKILLed (a crash that sends no FIN: nobody hears
    it). The world loses them within the lease and applies ``on_agent_loss = "abort"``: exit 4,
    naming a follower of h1, and the orchestrator never blames the world, which stayed alive and
    reporting (a put blocked on the silent host waits at most the lease). Nothing of the run is
    left afterwards, and the link is set up again."""
    import signal

    run_id = f"mh-{uuid.uuid4().hex[:8]}"
    inv = inventory(hosts, tmp_path / "hosts.toml", {"h1": (1, 2)})
    orch = subprocess.Popen(
        hosts.exec(
            0,
            PY,
            "-m",
            "formation.cli",
            "run",
            "paper-example-1",
            "--set",
            "run.T=60",
            "--speed",
            "1",
            "--hosts",
            str(inv),
            "--run-id",
            run_id,
            "--no-record",
            "--join-timeout",
            "60",
        ),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    err = StderrLines(orch)
    err.start()
    dev = hosts.veth(1)
    try:
        tick0 = err.wait_for(
            lambda lines: next((t for t, ln in lines if ": running" in ln), None),
            120,
            "the run to start tick 0",
        )
        time.sleep(max(tick0 + 1.0 - time.monotonic(), 0.0))  # the fault's schedule
        remote = [
            p.pid
            for p in all_processes()
            if run_id in p.argv
            and p.argv[1:3] == ("-m", "formation.agent")
            and comm(p.ppid).startswith("sshd")
        ]
        assert len(remote) == 2, remote
        netns.sh(*hosts.exec(0, "ip", "link", "set", dev, "down"))
        down = time.monotonic()
        for pid in remote:
            os.kill(pid, signal.SIGKILL)
        orch.wait(timeout=60)
        took = time.monotonic() - down
        err.join(timeout=10)
    finally:
        netns.sh(*hosts.exec(0, "ip", "link", "set", dev, "up"), check=False)
        if orch.poll() is None:
            orch.kill()
            orch.wait(timeout=10)
    said = err.text
    assert orch.returncode == 4, f"exit {orch.returncode}: {said[-2000:]}"
    assert "sent no heartbeat" not in said, said[-2000:]
    line = next(ln for ln in said.splitlines() if "exited with code 4" in ln)
    assert "follower 1 lost" in line or "follower 2 lost" in line, line
    end = time.monotonic() + 10
    while processes_of(run_id) and time.monotonic() < end:
        time.sleep(0.05)  # polls /proc with a deadline: watching other processes
    assert not processes_of(run_id), f"processes of {run_id} survived the run"
    print(f"\nh1 silent: the run exited 4 {took:.2f} s after its link went down: {line[:200]}")


def wrong_password_python(directory: Path, bad: Path) -> str:
    """An interpreter for machine h1b whose ``--auth`` file holds another password: the same
    path as on h0 (the run passes it on absolute), another file there, as on a host whose copy
    differs (the namespaces share one file system, so the test swaps the path instead)."""
    path = os.environ.get("PYTHONPATH")
    script = directory / f"python-bad-{uuid.uuid4().hex[:6]}"
    script.write_text(
        f"#!{PY} -S\n"
        "import os, sys\n"
        "args = sys.argv[1:]\n"
        f"if '--auth' in args: args[args.index('--auth') + 1] = {str(bad)!r}\n"
        + (f"os.environ['PYTHONPATH'] = {path!r}\n" if path else "")
        + f"os.execv({PY!r}, [{PY!r}, *args])\n"
    )
    script.chmod(0o755)
    return str(script)


def test_refusals_and_wrong_run_ids_reach_the_user(hosts, tmp_path):
    """Issue 25, in one run with a password (``--auth``): follower 5 on machine h1b (h1's
    address) has another password (5 only connects: to the hubs and to its neighbours 3 and 4,
    who refuse it too, and nobody depends on it to open a session); once its log says it was
    refused, follower 4 is started by hand on h2 with a wrong run id. Follower 4 exits 3 within
    seconds naming the run id it saw, and the run ends at once with its words (not at its join
    deadline), and with who else never joined: follower 5 only (not the world nor the leader),
    with its own words (refused there, its password), and the refusals from h1's address."""
    (tmp_path / "auth.txt").write_text("alice:correct-horse\n")
    (tmp_path / "bad.txt").write_text("alice:wrong\n")
    h1b = f'[hosts.machines.h1b]\naddress = "{hosts.addresses[1]}"\nuser = "root"\n'
    bad = wrong_password_python(tmp_path, tmp_path / "bad.txt")
    h1b += f'ssh_options = {{opts}}\npython = "{bad}"\n'
    run_id = f"mh-{uuid.uuid4().hex[:8]}"
    inv = inventory(
        hosts, tmp_path / "hosts.toml", {"h1": (1, 2, 3), "h1b": (5,), "h2": (4,)}, machines=h1b
    )
    orch = subprocess.Popen(
        hosts.exec(
            0,
            PY,
            "-m",
            "formation.cli",
            "run",
            "paper-example-1",
            "--set",
            "run.T=1",
            "--hosts",
            str(inv),
            "--run-id",
            run_id,
            "--no-record",
            "--auth",
            "auth.txt",
            "--join-timeout",
            "25",
        ),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    err = StderrLines(orch)
    err.start()
    by_hand = []
    try:
        commands = err.wait_for(
            lambda lines: manual_commands(lines, (4,)), 60, "the command for follower 4"
        )
        end = time.monotonic() + 60
        while not any(
            "gave no Zenoh session" in log.read_text(errors="replace")
            for log in Path("/tmp").glob(f"formation-{run_id}-*/logs/agent-5.log")
        ):
            assert time.monotonic() < end and orch.poll() is None, f"follower 5: {err.text}"
            time.sleep(0.1)  # polls a log file with a deadline
        args = list(commands[4])
        args[args.index("--run") + 1] = "mh-wrong"
        by_hand.append(
            subprocess.Popen(
                hosts.exec(2, PY, "-m", "formation.agent", *args),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
                cwd=tmp_path,
            )
        )
        started = time.monotonic()
        _, wrong_err = by_hand[0].communicate(timeout=60)
        wrong_took = time.monotonic() - started
        orch.wait(timeout=120)
        run_took = time.monotonic() - started
        err.join(timeout=10)
    finally:
        for p in [orch, *by_hand]:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
    assert by_hand[0].returncode == 3, wrong_err
    assert f"the orchestrator of run '{run_id}' is in view: a wrong --run?" in wrong_err, wrong_err
    assert wrong_took < 20, f"the wrong run id took {wrong_took:.1f} s to be said: {wrong_err}"
    assert orch.returncode == 3, err.text[-3000:]
    assert run_took < 20, f"the run ended {run_took:.1f} s after follower 4's start: {err.text}"
    line = next(ln for ln in err.text.splitlines() if "agent 4 (started by hand) gave up" in ln)
    assert f"the orchestrator of run '{run_id}' is in view: a wrong --run?" in line, line
    never = line.split("; not joined yet: ", 1)[1].split(" (endpoints tried")[0]
    assert "world" not in never and "leader" not in never and "agent 4" not in never, line
    assert f"agent 5 on h1b ({hosts.addresses[1]}) (it says: " in never, line
    assert "refused there, likely: its password" in never, line
    assert "refused meanwhile (" in line and f"from {hosts.addresses[1]}" in line, line
    assert "a password not in this run's --auth file" in line, line
    print(
        f"\nwrong run id said in {wrong_took:.1f} s, the run ended in {run_took:.1f} s: "
        f"{line[:700]}"
    )
