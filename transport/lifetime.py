"""A process's lifetime: it dies with its parent (``die_with_parent``, and ``PDEATHSIG_EXEC`` for
a remote child's ssh client), and SIGTERM / SIGINT ask its loop to stop (``install_stop_signals``,
``StopRequested``). docs/architecture.md, "Start-up and shutdown"."""

from __future__ import annotations

import signal
from types import FrameType
from typing import Protocol


class StopRequested(Exception):
    """SIGTERM or SIGINT reached a process; ``code`` is 143 or 130."""

    def __init__(self, code: int) -> None:
        self.code = code
        super().__init__(f"stopped by signal (exit {code})")


class Pushes(Protocol):
    """A process's queue, as a signal handler sees it (``EventQueue``, ``BatchedQueue``)."""

    def push(self, tag: str, key: str, payload: bytes) -> None: ...


def install_stop_signals(events: Pushes) -> None:
    """SIGTERM / SIGINT put a 'stop' item in the queue: the loop ends and the session closes."""

    def handler(signum: int, frame: FrameType | None) -> None:
        events.push("stop", "", str(128 + signum).encode())

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


PARENT_PID_VAR = "FORMATION_PARENT_PID"  # set by the orchestrator for its children


def die_with_parent() -> None:
    """Ask Linux to SIGKILL this process when its parent dies (prctl PR_SET_PDEATHSIG).

    A child of ``formation run`` so never outlives the orchestrator, even a SIGKILLed one, and
    even while it is stopped (SIGSTOP): a stopped process runs no handler, so a SIGTERM would wait
    for a SIGCONT that never comes; SIGKILL needs none. (The orchestrator's own stop, on Ctrl-C,
    SIGTERM or the run's end, is graceful: it continues and SIGTERMs its children first.) A parent
    that died before this call (``FORMATION_PARENT_PID`` is not the parent any more) ends this
    process at once. Elsewhere (not Linux, or started by hand) this does nothing; the liveliness
    watch still works.
    """
    import ctypes
    import os
    import signal
    import sys

    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except OSError:
        return
    expected = os.environ.get(PARENT_PID_VAR, "")
    if expected.isdigit() and os.getppid() != int(expected):
        os._exit(1)  # the orchestrator died while this process started


# Runs the OpenSSH client of a remote child (a C program that cannot ask for a death signal
# itself): asks for SIGKILL on the parent's death, checks the parent is still there, and execs.
PDEATHSIG_EXEC = (
    "import ctypes,os,sys;ctypes.CDLL('libc.so.6').prctl(1,9,0,0,0);"
    "os.getppid()==int(sys.argv[1]) or os._exit(1);os.execvp(sys.argv[2],sys.argv[2:])"
)
