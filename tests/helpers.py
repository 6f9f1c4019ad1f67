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

import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest

T = TypeVar("T")

TAG_VAR = "FORMATION_TEST_TAG"
ROLE_MODULES = ("world", "agent", "leader", "recorder")  # and every ``-m orchestrator.<x>`` (the floor)

_SCRIPT = Path(sys.executable).with_name("formation")
FORMATION = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "cli"]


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
        """'world', 'agent', 'leader', 'recorder', 'orchestrator.floor', ... for ``python -m <role>``
        (a child of a run or of the bench); else None."""
        for a, b in zip(self.argv, self.argv[1:]):
            if a == "-m" and (b in ROLE_MODULES or b.startswith("orchestrator.")):
                return b
        return None

    @property
    def is_formation_cli(self) -> bool:
        return any(Path(a).name == "formation" for a in self.argv[:2]) or (
            "-m" in self.argv and "cli" in self.argv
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
    """Live processes of the project: ``-m world|agent|leader|recorder|orchestrator.<x>`` children, and
    ``formation`` command lines; only those carrying ``tag`` in their environment and/or
    ``run_id`` on their command line when given. Never this process itself."""
    me = os.getpid()
    out = []
    for p in all_processes():
        if p.pid == me or p.state == "Z" or not (p.role or p.is_formation_cli):
            continue
        if run_id is not None and not any(run_id in a for a in p.argv):
            continue
        if tag is not None and not has_tag(p.pid, tag):
            continue
        out.append(p)
    return out


def children_of(pid: int) -> list[Proc]:
    return [p for p in all_processes() if p.ppid == pid and p.state != "Z"]


def wait_for(predicate: Callable[[], T], timeout_s: float, what: str, interval_s: float = 0.02) -> T:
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


def assert_no_project_processes(tag: str | None = None, run_id: str | None = None,
                                timeout_s: float = 5.0) -> None:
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


def formation(*args: str, timeout_s: float = 120.0, **kwargs: Any) -> subprocess.CompletedProcess[str]:
    """Run the ``formation`` CLI to its end (with a deadline); never raises on an exit code."""
    return subprocess.run([*FORMATION, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout_s, check=False, **kwargs)


def module_cmd(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *map(str, args)]


def free_port() -> int:
    from transport.net import free_tcp_port

    return free_tcp_port()


def star_port() -> int:
    """A free port P with P + 1 and P + 2 free too: a run whose orchestrator listens at P puts its
    world at P + 1 and its recorder at P + 2 (orchestrator/placement.py), and stops with "port ...
    is in use" if either is taken, so a test that gives ``--listen`` a fixed port needs all three."""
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
    project's own processes (transport/net.py). Use it in a ``with`` block."""
    from transport.net import ZenohOptions, open_session

    return open_session(ZenohOptions(connect=(endpoint,)))


# --------------------------------------------------------------------------------------------
# Comparing runs
# --------------------------------------------------------------------------------------------

ARRAYS = ("t", "p", "v", "p0hat", "v0hat", "u", "p0", "v0", "u0", "edges", "link_up")


def trajectory_diff(a: Any, b: Any) -> dict[str, float]:
    """Max |a - b| per trajectory array (inf where shapes differ): the arrays above and any
    other array field both trajectories have."""
    names = list(ARRAYS) + sorted(
        (set(getattr(a, "__dataclass_fields__", ())) & set(getattr(b, "__dataclass_fields__", ())))
        - set(ARRAYS)
    )
    out = {}
    for name in names:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        if x.shape != y.shape:
            out[name] = float("inf")
        elif x.size == 0:
            out[name] = 0.0
        else:
            out[name] = float(np.max(np.abs(x.astype(np.float64) - y.astype(np.float64))))
    return out


def assert_same_trajectory(a: Any, b: Any, atol: float = 0.0) -> None:
    """Every array of two trajectories equal (to ``atol``; 0 means bit for bit) at every tick."""
    diff = trajectory_diff(a, b)
    bad = {k: v for k, v in diff.items() if not v <= atol}
    if bad:
        where = []
        for name, worst in bad.items():
            x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
            if x.shape == y.shape and x.ndim:
                off = np.abs(x.astype(float) - y.astype(float)) > atol
                first = int(np.argmax(off.reshape(x.shape[0], -1).any(axis=1)))
                where.append(f"{name}: max diff {worst:.3g}, first at tick {first}")
            else:
                where.append(f"{name}: shapes {x.shape} vs {y.shape}")
        pytest.fail("trajectories differ: " + "; ".join(where))
