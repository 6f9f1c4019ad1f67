"""Helpers for tests that start real processes: find them, wait on them with deadlines, and make
sure none is left behind.

Every test that imports :func:`no_orphans` into its module gets it as an autouse fixture: it
tags the test's environment with a unique ``FORMATION_TEST_TAG`` (every process the test starts,
and every process those start, inherit it), and after the test it waits (with a deadline) until
no process of the project carrying that tag is alive. One that survives is SIGKILLed and the test
fails naming it. The tag, not the command line alone, tells our processes from those of other
test sessions running on the same machine at the same time.

Waits here poll /proc with a deadline: that is how a test watches other processes. They never
stand in for synchronisation inside the project (which blocks on messages).
"""

from __future__ import annotations

import dataclasses
import math
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self, TypeVar

import numpy as np
import pytest

T = TypeVar("T")

TAG_VAR = "FORMATION_TEST_TAG"
ROLE_MODULES = (
    "world",
    "agent",
    "leader",
    "recorder",
)  # and every ``-m orchestrator.<x>`` (the floor)

_SCRIPT = Path(sys.executable).with_name("formation")
FORMATION = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "formation.cli"]


# --------------------------------------------------------------------------------------------
# Processes
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Proc:
    pid: int
    ppid: int
    state: str
    argv: tuple[str, ...]

    @property
    def role(self) -> str | None:
        """'world', 'agent', 'leader', 'recorder', 'orchestrator.bench.floor', ... for
        ``python -m formation.<role>`` (a child of a run or of the bench), and for the bare
        ``python -m <role>`` of a tree from before the one import name (tests/test_versions.py
        starts one: it must not outlive its test either); else None."""
        for a, b in zip(self.argv, self.argv[1:], strict=False):
            role = b.removeprefix("formation.")
            if a == "-m" and (
                role in ROLE_MODULES or (role != b and role.startswith("orchestrator."))
            ):
                return role
        return None

    @property
    def is_pool_worker(self) -> bool:
        """A worker of a multiprocessing pool (``formation sweep --jobs N``): its argv names no
        role, only ``--multiprocessing-fork`` (the tag in its environment says whose it is)."""
        return "--multiprocessing-fork" in self.argv

    @property
    def is_formation_cli(self) -> bool:
        return any(Path(a).name == "formation" for a in self.argv[:2]) or (
            "-m" in self.argv and "formation.cli" in self.argv
        )

    def __str__(self) -> str:
        return f"pid {self.pid} ({self.state}): {' '.join(self.argv)[:160]}"


def _read(path: str) -> bytes | None:
    try:
        with open(path, "rb") as fh:
            return fh.read()
    except OSError:
        return None


def proc_info(pid: int) -> Proc | None:
    """The process ``pid`` as /proc shows it now, or None if it is gone."""
    stat = _read(f"/proc/{pid}/stat")
    cmdline = _read(f"/proc/{pid}/cmdline")
    if stat is None or cmdline is None:
        return None
    # The command name (field 2) is in parentheses and may hold spaces: split after the last ')'.
    rest = stat[stat.rfind(b")") + 2 :].split()
    argv = tuple(a.decode(errors="replace") for a in cmdline.split(b"\0") if a)
    return Proc(pid=pid, ppid=int(rest[1]), state=rest[0].decode(), argv=argv)


def all_processes() -> list[Proc]:
    out = []
    for name in os.listdir("/proc"):
        if name.isdigit():
            p = proc_info(int(name))
            if p is not None:
                out.append(p)
    return out


def alive(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    p = proc_info(pid)
    return p is not None and p.state != "Z"


def has_tag(pid: int, tag: str) -> bool:
    env = _read(f"/proc/{pid}/environ")
    return env is not None and f"{TAG_VAR}={tag}".encode() in env.split(b"\0")


def project_processes(tag: str | None = None, run_id: str | None = None) -> list[Proc]:
    """Live processes of the project: ``-m formation.world|agent|leader|recorder|orchestrator.<x>``
    children, ``formation`` command lines, and (with ``tag``) the sweep's pool workers; only those
    carrying ``tag`` in their environment and/or ``run_id`` on their command line when given. Never
    this process itself."""
    me = os.getpid()
    out = []
    for p in _candidates():
        if (
            p.pid == me
            or p.state == "Z"
            or not (p.role or p.is_formation_cli or (tag and p.is_pool_worker))
        ):
            continue
        if run_id is not None and not any(run_id in a for a in p.argv):
            continue
        if tag is not None and not has_tag(p.pid, tag):
            continue
        out.append(p)
    return out


_MAY_BE_OURS = (
    b"formation",
    b"--multiprocessing-fork",
    *(f"-m\0{r}".encode() for r in ROLE_MODULES),
)


def _candidates() -> list[Proc]:
    """The processes whose command line may be one of the project's (the filter of
    ``project_processes``, done on the raw command line first: after every test the orphan check
    looks at every process of the machine, and most are not ours, so their stat is not read)."""
    out = []
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        cmdline = _read(f"/proc/{name}/cmdline")
        if cmdline is None or not any(m in cmdline for m in _MAY_BE_OURS):
            continue
        p = proc_info(int(name))
        if p is not None:
            out.append(p)
    return out


# the run's fork server (orchestrator/zygote.py): the parent of a run's local children
FORK_SERVER = "orchestrator.zygote"


def children_of(pid: int) -> list[Proc]:
    """The live processes ``pid`` started: its children, and the children of its fork server
    (which forks a run's local children: their parent is the server); not the server itself,
    nor a child it forked that does not show its own command line yet (it shows the server's
    for the first microseconds)."""
    procs = [p for p in all_processes() if p.state != "Z"]
    servers = {p.pid for p in procs if p.ppid == pid and p.role == FORK_SERVER}
    return [
        p
        for p in procs
        if (p.ppid == pid or p.ppid in servers) and p.pid not in servers and p.role != FORK_SERVER
    ]


def fork_server_of(pid: int) -> Proc | None:
    """The fork server of orchestrator ``pid`` (None: it started none, or not yet)."""
    return next(
        (p for p in all_processes() if p.ppid == pid and p.role == FORK_SERVER and p.state != "Z"),
        None,
    )


class ReportingThread(threading.Thread):
    """A daemon thread whose ``_run`` raises into ``error`` (for the test to report), not into
    the void of a thread's end."""

    def __init__(self, name: str) -> None:
        super().__init__(name=name, daemon=True)
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # noqa: BLE001 (reported by the test)
            self.error = exc

    def _run(self) -> None:
        raise NotImplementedError


def wait_for(
    predicate: Callable[[], T], timeout_s: float, what: str, interval_s: float = 0.02
) -> T:
    """Poll ``predicate`` until it returns something truthy (returned), or fail at the deadline."""
    end = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= end:
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(interval_s)


def reap_leftovers(procs: Sequence[Proc]) -> None:
    for p in procs:
        try:
            os.kill(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def assert_no_project_processes(
    tag: str | None = None, run_id: str | None = None, timeout_s: float = 5.0
) -> None:
    """Wait up to ``timeout_s`` until no matching process is alive; else kill them and fail."""
    end = time.monotonic() + timeout_s
    left = project_processes(tag, run_id)
    while left and time.monotonic() < end:
        time.sleep(0.05)
        left = project_processes(tag, run_id)
    if left:
        reap_leftovers(left)
        pytest.fail("processes left behind:\n  " + "\n  ".join(map(str, left)))


@pytest.fixture(autouse=True)
def no_orphans(monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """Tag everything this test starts; after it, fail if any of it is still alive."""
    tag = uuid.uuid4().hex
    monkeypatch.setenv(TAG_VAR, tag)
    yield tag
    assert_no_project_processes(tag=tag)


# --------------------------------------------------------------------------------------------
# Running things
# --------------------------------------------------------------------------------------------


def formation(
    *args: str, timeout_s: float = 120.0, **kwargs: Any
) -> subprocess.CompletedProcess[str]:
    """Run the ``formation`` CLI to its end (with a deadline); never raises on an exit code."""
    return subprocess.run(
        [*FORMATION, *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
        **kwargs,
    )


def module_cmd(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", f"formation.{module}", *map(str, args)]


def hand_command(proc: subprocess.Popen[str], said: list[str] | None = None) -> list[str]:
    """The arguments (after ``formation agent``) of the first hand-start command a ``formation
    run`` prints on stderr, split as a shell would; the lines read on the way go to ``said``.
    Reading ends at the run's exit at the latest (its stderr closes), and then fails."""
    assert proc.stderr is not None
    for line in proc.stderr:
        if said is not None:
            said.append(line.rstrip("\n"))
        if line.strip().startswith("formation agent"):
            return shlex.split(line)[2:]
    pytest.fail(f"the run did not print a hand-start command (exit {proc.wait()}): {said or ''}")


def config_value(opts: Any, key: str) -> Any:
    """The value at ``key`` ("a/b/c") of the Zenoh config these ``ZenohOptions`` build."""
    import json

    from formation.transport.options import build_config

    conf = json.loads(str(build_config(opts)))
    for part in key.split("/"):
        conf = conf[part]
    return conf


def free_port() -> int:
    from formation.transport.ports import free_tcp_port

    return free_tcp_port()


def star_port() -> int:
    """A free port P with P + 1 and P + 2 free too: a run whose orchestrator listens at P puts its
    world at P + 1 and its recorder at P + 2 (orchestrator/network.py), and stops with "port ...
    is in use" if either is taken, so a test that gives ``--listen`` a fixed port needs all
    three."""
    import socket

    def free(port: int) -> bool:
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                return False
        return True

    while True:
        port = free_port()
        if port + 2 <= 65535 and free(port + 1) and free(port + 2):
            return port


def zenoh_session(endpoint: str) -> Any:
    """A peer session of this test process connected to ``endpoint`` (multicast off), like the
    project's own processes (transport/options.py). Use it in a ``with`` block."""
    from formation.transport.options import ZenohOptions
    from formation.transport.session import open_session

    return open_session(ZenohOptions(connect=(endpoint,)))


# --------------------------------------------------------------------------------------------
# Watching a run's processes from outside
# --------------------------------------------------------------------------------------------


def star_session(endpoint: str, *more: str, zid: str | None = None) -> Any:
    """A session of this test linked to a run's orchestrator at ``endpoint`` (port P) and its
    world (P + 1), and to ``more`` endpoints; no gossip, as the run's own processes (the run is a
    star: only the world publishes the inboxes, so a test that wants them links to the world).
    Without ``zid`` it may only watch the run (its listeners drop a stranger's puts); a test that
    injects into a run it started in-process takes the guest's
    (``orchestrator.access.guest_session_id``)."""
    import json

    from formation.transport.options import ZenohOptions
    from formation.transport.session import open_session

    port = int(endpoint.rsplit(":", 1)[1])
    world = f"tcp/127.0.0.1:{port + 1}"
    extra = (("id", json.dumps(zid)),) if zid else ()
    return open_session(
        ZenohOptions(
            connect=(endpoint, world, *more), gossip=False, connect_timeout_s=20.0, extra=extra
        )
    )


@dataclass
class Watched:
    """One process as :class:`ProcWatch` saw it. Times are ``time.monotonic()``.

    ``changes`` holds (time of the sample before, time of the sample, state) for the first sample
    and every change of state, so a state's true start lies between the two times; ``gone_after``
    and ``gone_at`` bracket its death the same way (the last sample alive, the first not)."""

    pid: int
    argv: tuple[str, ...]
    first_seen: float
    last_alive: float
    changes: list[tuple[float, float, str]] = field(default_factory=list)
    gone_at: float | None = None

    @property
    def role(self) -> str | None:
        return Proc(self.pid, 0, "", self.argv).role

    @property
    def fid(self) -> int | None:
        argv = list(self.argv)
        return int(argv[argv.index("--id") + 1]) if "--id" in argv else None

    def intervals(self, state: str) -> list[tuple[float, float, float, float]]:
        """Each stretch spent in ``state``: (last sample before, first sample in, last sample in,
        first sample after; the last is inf if it never left). The true stretch contains
        [first in, last in] and lies inside (last before, first after)."""
        out = []
        marks = self.changes + [
            (self.last_alive, self.gone_at if self.gone_at is not None else math.inf, "gone")
        ]
        for n, (before, at, st) in enumerate(marks):
            if st == state:
                last_in, after = marks[n + 1][0], marks[n + 1][1]
                out.append((before, at, last_in, after))
        return out


class ProcWatch(threading.Thread):
    """Polls /proc (every ``period_s``) for the project processes under ``root`` (its children
    with a project role, ``python -m formation.world|agent|leader|...``) and keeps, per pid, what
    it saw: when first and last seen alive, every change of state ('S', 'R', 'T' stopped, ...), and
    when it was first seen gone (or a zombie). The children already known are sampled every
    period; new ones are looked for every ``scan_every`` periods. Use it in a ``with`` block."""

    def __init__(self, root: int, period_s: float = 0.002, scan_every: int = 5) -> None:
        super().__init__(name="procwatch", daemon=True)
        self.root, self.period_s, self.scan_every = root, period_s, scan_every
        self.seen: dict[int, Watched] = {}
        self.samples = 0
        self.max_gap_s = 0.0  # the longest time between two samples (how sharp the brackets are)
        self._halt = threading.Event()
        self._lock = threading.Lock()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._halt.set()
        self.join(timeout=5)

    def _sample(self, pid: int, now: float, before: float) -> None:
        w = self.seen[pid]
        if w.gone_at is not None:
            return
        p = proc_info(pid)
        if p is None or p.state == "Z":
            w.gone_at = now
            return
        w.last_alive = now
        if w.changes[-1][2] != p.state:
            w.changes.append((before, now, p.state))

    def run(self) -> None:
        before = time.monotonic()
        n = 0
        while not self._halt.is_set():
            now = time.monotonic()
            with self._lock:
                if n % self.scan_every == 0:
                    for p in children_of(self.root):
                        if p.pid not in self.seen and p.role is not None:
                            self.seen[p.pid] = Watched(
                                p.pid, p.argv, now, now, [(before, now, p.state)]
                            )
                for pid in list(self.seen):
                    self._sample(pid, now, before)
                self.samples += 1
                if n:
                    self.max_gap_s = max(self.max_gap_s, now - before)
            before = now
            n += 1
            self._halt.wait(self.period_s)

    def find(self, role: str, fid: int | None = None) -> list[Watched]:
        """The processes of that role (and follower id), in the order they were first seen."""
        with self._lock:
            return sorted(
                (w for w in self.seen.values() if w.role == role and w.fid == fid),
                key=lambda w: w.first_seen,
            )


# --------------------------------------------------------------------------------------------
# Comparing runs
# --------------------------------------------------------------------------------------------


def trajectory_fields(a: Any, b: Any) -> list[str]:
    """Every field of either trajectory (``contract.trajectory.Trajectory``, a dataclass): a's in
    order, then any only b has. Nothing is listed by hand, so a new array is never skipped."""
    for x in (a, b):
        if not dataclasses.is_dataclass(x):
            raise TypeError(f"not a trajectory (a dataclass of arrays): {type(x).__name__}")
    names = [f.name for f in dataclasses.fields(a)]
    return names + [f.name for f in dataclasses.fields(b) if f.name not in names]


def trajectory_diff(a: Any, b: Any) -> dict[str, float]:
    """Max |a - b| per field of the two trajectories, every field of either (inf where one lacks
    it, or shapes differ; nan where a value is nan)."""
    out = {}
    for name in trajectory_fields(a, b):
        if not (hasattr(a, name) and hasattr(b, name)):
            out[name] = float("inf")
            continue
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        if x.shape != y.shape:
            out[name] = float("inf")
        elif x.size == 0:
            out[name] = 0.0
        else:
            out[name] = float(np.max(np.abs(x.astype(np.float64) - y.astype(np.float64))))
    return out


def _bits_equal(x: np.ndarray, y: np.ndarray) -> bool:
    return x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()


def assert_same_trajectory(a: Any, b: Any, atol: float = 0.0) -> None:
    """Every array of two trajectories equal at every tick: with ``atol = 0`` (the default) bit
    for bit (same dtype, same bytes: -0.0 is not 0.0), else to ``atol``. Every field of either
    trajectory is compared (``trajectory_fields``): ``u0``, ``edges`` and the link arrays too."""
    diff = trajectory_diff(a, b)
    where = []
    for name, worst in diff.items():
        if not (hasattr(a, name) and hasattr(b, name)):
            where.append(f"{name}: only in {'the first' if hasattr(a, name) else 'the second'}")
            continue
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        if x.shape != y.shape:
            where.append(f"{name}: shapes {x.shape} vs {y.shape}")
            continue
        if (atol == 0 and _bits_equal(x, y)) or (atol > 0 and worst <= atol):
            continue
        if atol == 0 and x.dtype != y.dtype:
            where.append(f"{name}: dtypes {x.dtype} vs {y.dtype}")
            continue
        if x.ndim == 0:
            where.append(f"{name}: {x!r} vs {y!r}")
            continue
        if atol == 0:
            rows_x, rows_y = x.reshape(x.shape[0], -1), y.reshape(y.shape[0], -1)
            off = np.array(
                [rx.tobytes() != ry.tobytes() for rx, ry in zip(rows_x, rows_y, strict=False)]
            )
        else:
            off = (
                (np.abs(x.astype(float) - y.astype(float)) > atol)
                .reshape(x.shape[0], -1)
                .any(axis=1)
            )
        where.append(f"{name}: max diff {worst:.3g}, first at row {int(np.argmax(off))}")
    if where:
        pytest.fail("trajectories differ: " + "; ".join(where))
