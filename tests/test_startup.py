"""Every phase has a deadline (issue 23, items 1 and 2; docs/faults.md, "Start-up" and "A
stopped orchestrator").

* A child killed before tick 0 ends the run at once: the orchestrator, its parent, sees it die
  and names it with its exit status; nothing waits out a connect or join deadline.
* A child stopped before tick 0 is named at the join deadline with its state from /proc.
* The orchestrator alone stopped (SIGSTOP, or Ctrl-Z's SIGTSTP to its process group; each child
  is in a session of its own): for longer than the Zenoh lease its children end by their own
  deadlines and say why in their logs, and the orchestrator, continued, says what happened in
  one line; for a shorter pause the run goes on, bit-equal to the reference.

Each test starts a real ``formation run`` and watches its children from outside
(``tests.helpers.ProcWatch``, which samples /proc every 2 ms).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from formation.contract.scenario import load_scenario
from formation.contract.trajectory import Trajectory
from formation.simulation.reference import simulate_reference
from tests.helpers import (  # noqa: F401 (no_orphans: a fixture)
    FORMATION,
    ProcWatch,
    Watched,
    assert_same_trajectory,
    no_orphans,
    wait_for,
)
from tests.shared_runs import own_tag

ROLES = ("world", "leader", "agent", "recorder")
# The claim is 1 s from the death to the run's end (the line is printed once every child is
# reaped); measured 0.02-0.4 s here with the load average at 25 on 2 cores; before, 2.5 s (an
# agent), 10.1 s (a frozen one) and 11.5 s (a world, recorded).
KILL_ENDS_RUN_S = 1.5
JOIN_S = 3.0  # the stop tests' --join-timeout: a stopped process is named at this deadline
LEASE_S = 2.0  # run.loss_deadline_s, the default, which is the children's Zenoh lease


class Stderr(threading.Thread):
    """Every line of a process's stderr with the time it was read."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        super().__init__(daemon=True)
        self.proc = proc
        self.lines: list[tuple[float, str]] = []
        self.start()

    def run(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append((time.monotonic(), line.rstrip("\n")))

    def first(self, text: str) -> tuple[float, str] | None:
        return next(((t, line) for t, line in list(self.lines) if text in line), None)

    @property
    def text(self) -> str:
        return "\n".join(line for _, line in self.lines)


def start_run(
    tmp_path: Path, *flags: str, group: bool = False, spawn: str = "fork"
) -> subprocess.Popen[str]:
    """``formation run flags``; ``spawn="exec"``: its children started as ``python -m`` each,
    not forked by the run's fork server (``FORMATION_SPAWN``, docs/architecture.md)."""
    return subprocess.Popen(
        [*FORMATION, "run", *flags],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
        env={**os.environ, "FORMATION_SPAWN": spawn},
        # its own process group in this session, as a shell's job: SIGTSTP stops it (in a new
        # session the group would be orphaned, and the kernel drops a SIGTSTP sent to it)
        process_group=0 if group else None,
    )


def record_flags(role: str, tmp_path: Path) -> list[str]:
    """The recorder only exists in a recorded run; the other roles' runs are not recorded
    (quicker)."""
    return ["--out", str(tmp_path / "rec")] if role == "recorder" else ["--no-record"]


def first_child(watch: ProcWatch, role: str) -> Watched:
    fid = 1 if role == "agent" else None
    return wait_for(lambda: next(iter(watch.find(role, fid)), None), 60, f"the {role} to start")


def name_of(role: str) -> str:
    return "agent 1" if role == "agent" else role


def finish(orch: subprocess.Popen[str], err: Stderr, timeout_s: float) -> None:
    try:
        orch.wait(timeout=timeout_s)
    finally:
        if orch.poll() is None:
            orch.kill()
            orch.wait()
    err.join(timeout=10)


@pytest.mark.processes
@pytest.mark.parametrize("role", ROLES)
def test_a_child_killed_before_tick_0_ends_the_run_at_once(role: str, tmp_path: Path) -> None:
    """Killed as soon as it exists (the others are starting, connecting, or retrying its
    endpoint); recorded, so the orchestrator is also waiting for its recorder to listen.
    Exec'd children (FORMATION_SPAWN=exec), as ``stopped_before_tick_0``'s: a forked one can
    join before a watcher of /proc kills it (beside two CPU hogs the run once reached tick 0
    first); an exec'd one imports for ~0.4 s of CPU before it can."""
    orch = start_run(tmp_path, "--set", "run.T=2", "--out", str(tmp_path / "rec"), spawn="exec")
    with ProcWatch(orch.pid) as watch:
        err = Stderr(orch)
        child = first_child(watch, role)
        os.kill(child.pid, signal.SIGKILL)
        killed = time.monotonic()
        finish(orch, err, 60)
    assert err.first(": running (startup") is None, f"the run started: {err.text}"
    said = err.first("exited with code -9")
    assert said is not None, err.text
    assert name_of(role) in said[1], said[1]
    assert "Traceback" not in err.text, err.text
    assert orch.returncode in (1, 3), err.text
    took = said[0] - killed
    assert took <= KILL_ENDS_RUN_S, (
        f"the run ended {took:.2f} s after the {role}'s death: {said[1]}"
    )
    # the line comes after every child is gone (stop_all): each was last seen alive before it
    # (its first sample gone may come a sampling gap later)
    for w in watch.seen.values():
        assert w.gone_at is not None and w.last_alive <= said[0], (w, said)


@dataclass(frozen=True)
class StoppedBeforeTick0:
    """One run of ``stopped_before_tick_0``: the child stopped, when, and how the run ended."""

    child: int  # the pid stopped (SIGSTOP) before tick 0
    stopped_at: float
    returncode: int
    lines: tuple[tuple[float, str], ...]  # the orchestrator's stderr, with when each was read

    def first(self, text: str) -> tuple[float, str] | None:
        return next(((t, line) for t, line in self.lines if text in line), None)

    @property
    def text(self) -> str:
        return "\n".join(line for _, line in self.lines)


@pytest.fixture(scope="module")
def stopped_before_tick_0(
    tmp_path_factory: pytest.TempPathFactory,
) -> dict[str, StoppedBeforeTick0]:
    """For each role, a run whose first process of that role is stopped (SIGSTOP) as soon as it
    is seen, before tick 0. The four runs at once: each spends most of its time waiting for its
    join deadline (twice when recorded), which does not need the CPU the others' start-ups use;
    each child is stopped the moment it is seen (a run cannot reach tick 0 without it)."""
    base = tmp_path_factory.mktemp("stopped")
    out: dict[str, StoppedBeforeTick0] = {}
    with own_tag(), contextlib.ExitStack() as stack:
        runs: dict[str, tuple[subprocess.Popen[str], ProcWatch, Stderr]] = {}
        try:
            for role in ROLES:
                tmp = base / role
                tmp.mkdir()
                orch = start_run(
                    tmp,
                    "--set",
                    "run.T=2",
                    "--join-timeout",
                    f"{JOIN_S:g}",
                    *record_flags(role, tmp),
                    spawn="exec",
                )
                watch = stack.enter_context(ProcWatch(orch.pid, period_s=0.005))
                runs[role] = (orch, watch, Stderr(orch))
            stopped: dict[str, tuple[int, float]] = {}

            def stop_each_seen() -> bool:
                for role, (_orch, watch, _err) in runs.items():
                    if role not in stopped and (
                        seen := watch.find(role, 1 if role == "agent" else None)
                    ):
                        os.kill(seen[0].pid, signal.SIGSTOP)
                        stopped[role] = (seen[0].pid, time.monotonic())
                return len(stopped) == len(runs)

            wait_for(
                stop_each_seen, 60, "a process of each role to start, in its run", interval_s=0.005
            )
            for role, (orch, _watch, err) in runs.items():
                finish(orch, err, 60)
                pid, at = stopped[role]
                out[role] = StoppedBeforeTick0(pid, at, orch.returncode, tuple(err.lines))
        finally:
            for orch, _watch, _err in runs.values():
                if orch.poll() is None:
                    orch.kill()
                    orch.wait()
    return out


@pytest.mark.processes
@pytest.mark.parametrize("role", ROLES)
def test_a_child_stopped_before_tick_0_is_named_at_the_join_deadline(
    role: str, stopped_before_tick_0: dict[str, StoppedBeforeTick0]
) -> None:
    """(The four roles' runs at once: ``stopped_before_tick_0``.) Exec'd children
    (FORMATION_SPAWN=exec): a forked child joins within ~0.1 s of its fork, too soon for a
    watcher of /proc to stop it before it joins; an exec'd one first imports for ~0.4 s of CPU.
    The line that names a stopped child is the same for both (its /proc state)."""
    run = stopped_before_tick_0[role]
    said = run.first("stopped by a signal")
    assert said is not None, run.text
    assert f"{name_of(role)} (pid {run.child}" in said[1], said[1]
    assert run.returncode == 3, run.text
    assert "Traceback" not in run.text, run.text
    # the join deadline (twice when recorded: the recorder's, then everyone's) and a margin
    took = said[0] - run.stopped_at
    assert took <= 2 * JOIN_S + 5.0, f"named after {took:.1f} s: {said[1]}"


def _child_logs(tmp_path: Path) -> dict[str, str]:
    logs = tmp_path / "rec" / "logs"
    return {p.stem: p.read_text(errors="replace") for p in sorted(logs.glob("*.log"))}


@pytest.mark.parametrize(
    "how",
    [
        pytest.param("SIGSTOP", id="sigstop-alone", marks=pytest.mark.processes),
        pytest.param("SIGTSTP", id="ctrl-z", marks=pytest.mark.slow),
    ],
)
def test_an_orchestrator_stopped_longer_than_the_lease_is_outlived_by_nothing(
    how: str, tmp_path: Path
) -> None:
    """The orchestrator alone is stopped past the lease (SIGSTOP to it; or Ctrl-Z: SIGTSTP to
    its process group, which holds only it): every child ends by its own deadline while it is
    stopped (the lease, a bounded session close, the recorder's grace), each log says why; once
    continued, the orchestrator ends the run with one line that says what happened."""
    orch = start_run(
        tmp_path, "--set", "run.T=8", "--realtime", "--out", str(tmp_path / "rec"), group=True
    )
    try:
        with ProcWatch(orch.pid) as watch:
            err = Stderr(orch)
            wait_for(lambda: err.first(": running (startup"), 60, "the run's tick 0")
            children = list(watch.seen.values())
            assert len(children) == 8, children  # world, leader, 5 followers, recorder
            if how == "SIGTSTP":
                os.killpg(orch.pid, signal.SIGTSTP)
            else:
                os.kill(orch.pid, signal.SIGSTOP)
            # lease + close bound (the lease) + the recorder's grace (1 s), and a margin
            wait_for(
                lambda: all(w.gone_at is not None for w in children),
                2 * LEASE_S + 1.0 + 10.0,
                "every child to end while the orchestrator is stopped",
            )
            os.kill(orch.pid, signal.SIGCONT)
            finish(orch, err, 60)
    finally:
        if orch.poll() is None:
            orch.kill()
            orch.wait()
    assert orch.returncode == 1, err.text
    said = err.first("this orchestrator was stopped for")
    assert said is not None, err.text
    assert f"the Zenoh lease is {LEASE_S:g} s" in said[1], said[1]
    assert "Traceback" not in err.text, err.text
    # each says why it ended, what it saw first: the orchestrator left, or a peer that ended
    # before it (the world, the leader, a follower lost), or the world's abort of the run
    for name, text in _child_logs(tmp_path).items():
        assert any(why in text for why in (" left", "stopped the run", " lost at tick")), (
            f"{name}.log: {text!r}"
        )


@pytest.mark.processes
def test_ctrl_z_shorter_than_the_lease_changes_nothing(tmp_path: Path) -> None:
    """Ctrl-Z, then fg: the run pauses in the orchestrator only, no freeze is declared, and the
    trajectory is the reference's, bit for bit."""
    T = 4.0
    orch = start_run(
        tmp_path,
        "--set",
        f"run.T={T:g}",
        "--realtime",
        "--no-record",
        "--trajectory",
        str(tmp_path / "run.npz"),
        group=True,
    )
    try:
        with ProcWatch(orch.pid) as watch:
            err = Stderr(orch)
            started = wait_for(lambda: err.first(": running (startup"), 60, "the run's tick 0")[0]
            wait_for(lambda: time.monotonic() >= started + 0.5, 5, "half a second of the run")
            os.killpg(orch.pid, signal.SIGTSTP)
            wait_for(
                lambda: (p := _state(orch.pid)) is not None and p == "T",
                10,
                "the orchestrator to be stopped",
            )
            paused = time.monotonic()
            wait_for(lambda: time.monotonic() >= paused + LEASE_S / 3, 5, "a third of the lease")
            os.killpg(orch.pid, signal.SIGCONT)
            finish(orch, err, T + 60)
            left = [w for w in watch.seen.values() if w.gone_at is None]
    finally:
        if orch.poll() is None:
            orch.kill()
            orch.wait()
    assert orch.returncode == 0, err.text
    assert not left, left
    ref = simulate_reference(load_scenario("paper-example-1", [f"run.T={T:g}"]))
    assert_same_trajectory(Trajectory.load(tmp_path / "run.npz"), ref)


def _state(pid: int) -> str | None:
    from tests.helpers import proc_info

    p = proc_info(pid)
    return None if p is None else p.state
