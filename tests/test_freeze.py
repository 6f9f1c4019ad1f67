"""A frozen process of a run is noticed within ``run.loss_deadline_s`` + 1 s, whichever it is
(issue 15, items 1 and 2; docs/faults.md, "Dead and frozen processes").

Each test starts a real ``formation run`` at real time (``--realtime``: the run lasts its T in
wall time), SIGSTOPs one process of one role a second after tick 0, and watches from outside:
when the frozen process leaves the stopped state (the orchestrator, having noticed, continues
and stops it) or, for a recorder the run goes on without, when the run says so on stderr. The
run must end with its exit code and a line naming the frozen process. The runs whose
orchestrator is SIGKILLed with a process stopped are one run, every role stopped at once
(``killed_with_stopped``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.helpers import FORMATION, ProcWatch, Watched, no_orphans, project_processes, wait_for  # noqa: F401 (fixture)
from tests.shared_runs import own_tag

pytestmark = pytest.mark.processes

DEADLINE_S = 2.0  # run.loss_deadline_s, the default
T = 6.0
FREEZE_AFTER_S = 1.0  # after tick 0

# role -> (extra flags, exit code, what the run's error line says)
CASES = {
    "world": (["--no-record"], 1, "the world (pid"),
    "agent": (["--no-record"], 4, "follower 1 lost at tick"),
    "leader": (["--no-record"], 1, "the leader left at tick"),
    "recorder": ([], 5, "the recorder (pid"),
    "recorder-continue": (["--set", "record.on_stall=continue"], 5, "the recorder (pid"),
}


class StderrLines(threading.Thread):
    """Every line of a process's stderr with the time it was read."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        super().__init__(daemon=True)
        self.proc, self.lines = proc, []  # type: ignore[var-annotated]
        self.start()

    def run(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append((time.monotonic(), line.rstrip("\n")))

    def first(self, text: str) -> tuple[float, str] | None:
        return next(((t, line) for t, line in list(self.lines) if text in line), None)


@pytest.mark.parametrize("case", list(CASES))
def test_a_frozen_process_is_noticed_within_the_deadline_plus_1_s(
    case: str, tmp_path: Path
) -> None:
    role = case.split("-")[0]
    flags, code, names = CASES[case]
    out = [] if "--no-record" in flags else ["--out", str(tmp_path / "rec")]
    orch = subprocess.Popen(
        [*FORMATION, "run", "--set", f"run.T={T:g}", "--realtime", *flags, *out],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    try:
        with ProcWatch(orch.pid) as watch:
            err = StderrLines(orch)
            started = wait_for(lambda: err.first(": running (startup"), 60, "the run's tick 0")[0]
            wait_for(lambda: time.monotonic() >= started + FREEZE_AFTER_S, 5, "a second of the run")
            frozen: Watched = watch.find(role, 1 if role == "agent" else None)[0]
            os.kill(frozen.pid, signal.SIGSTOP)
            stopped_at = time.monotonic()
            orch.wait(timeout=T + 60)
            err.join(timeout=10)
    finally:
        if orch.poll() is None:
            orch.kill()
            orch.wait()
    text = "\n".join(line for _, line in err.lines)
    assert orch.returncode == code, text
    said = err.first(names)
    assert said is not None, f"no line naming the frozen {role}: {text}"
    assert "Traceback" not in text, text
    stretches = frozen.intervals("T")
    assert stretches, f"the {role} was never seen stopped"
    thawed = stretches[0][
        3
    ]  # the first sample after the stop: the orchestrator had noticed by then
    noticed = min(thawed, said[0]) - stopped_at
    assert noticed <= DEADLINE_S + 1.0, (
        f"the frozen {role} was noticed after {noticed:.2f} s: {said[1]}"
    )
    if role == "recorder":
        log = tmp_path / "rec" / "run.mcap"
        assert f"formation log recover {log}" in said[1], said[1]
        assert ('record.on_stall = "continue"' in said[1]) == case.endswith("continue"), said[1]
        recovered = subprocess.run(
            [*FORMATION, "log", "recover", str(log), str(tmp_path / "saved.mcap"), "--json"],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        assert recovered.returncode == 0, recovered.stderr
        assert json.loads(recovered.stdout.splitlines()[-1])["messages"] > 0, recovered.stdout
        if case.endswith("continue"):  # the run went on to its end, unrecorded
            assert "RECORDING INCOMPLETE" in text and orch.stdout is not None
            assert "ticks                600" in orch.stdout.read(), text


STOPPED_ROLES = ("world", "leader", "agent", "recorder")


@dataclass(frozen=True)
class KilledWithStopped:
    """The run of ``killed_with_stopped``: what was seen of it from outside."""

    children: frozenset[int]  # the run's processes at tick 0
    stopped: dict[str, Watched]  # role -> its process, seen stopped before the kill
    left: tuple[str, ...]  # processes of the run alive 3 s after the orchestrator's SIGKILL


@pytest.fixture(scope="module")
def killed_with_stopped(tmp_path_factory: pytest.TempPathFactory) -> KilledWithStopped:
    """Issue 15, item 3, for every role in one run: once the run ticks, its world, its leader,
    follower 1 and its recorder are stopped (SIGSTOP: none of them can handle a signal), then
    the orchestrator is SIGKILLed; what is left of the run 3 s later. A stopped process cannot
    help another one die, so each must go by itself (as it does when it is the only one
    stopped)."""
    tmp = tmp_path_factory.mktemp("stopped")
    with own_tag() as tag:
        orch = subprocess.Popen(
            [*FORMATION, "run", "--set", f"run.T={T:g}", "--realtime", "--out", str(tmp / "rec")],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            cwd=tmp,
        )
        try:
            with ProcWatch(orch.pid) as watch:
                err = StderrLines(orch)
                wait_for(lambda: err.first(": running (startup"), 60, "the run's tick 0")
                children = frozenset(w.pid for w in watch.seen.values())
                stopped = {
                    role: watch.find(role, 1 if role == "agent" else None)[0]
                    for role in STOPPED_ROLES
                }
                for w in stopped.values():
                    os.kill(w.pid, signal.SIGSTOP)
                for role, w in stopped.items():
                    wait_for(lambda w=w: w.changes[-1][2] == "T", 30, f"the {role} to be stopped")
                orch.kill()
                orch.wait(timeout=10)
                killed_at = time.monotonic()
        finally:
            if orch.poll() is None:
                orch.kill()
                orch.wait()
        left = project_processes(tag=tag)
        while left and time.monotonic() < killed_at + 3.0:
            time.sleep(0.05)
            left = project_processes(tag=tag)
        for p in left:  # (own_tag would reap them too, and fail)
            os.kill(p.pid, signal.SIGKILL)
    return KilledWithStopped(children, stopped, tuple(map(str, left)))


@pytest.mark.parametrize("role", ["world", "leader", "agent", "recorder"])
def test_nothing_outlives_a_killed_orchestrator_not_even_a_stopped_process(
    role: str, killed_with_stopped: KilledWithStopped
) -> None:
    """Issue 15, item 3: one process of the run is stopped (SIGSTOP: it can handle no signal),
    then the orchestrator is SIGKILLed; 3 s later no process of the run is left, stopped or not.
    (One run for the four roles, each stopped: ``killed_with_stopped``.)"""
    seen = killed_with_stopped
    assert len(seen.children) >= 8, seen.children  # world, leader, 5 followers, recorder
    frozen = seen.stopped[role]
    assert frozen.intervals("T"), f"the {role} was never seen stopped"
    assert not seen.left, (
        f"3 s after the orchestrator's SIGKILL (the {role} stopped): " + "; ".join(seen.left)
    )
