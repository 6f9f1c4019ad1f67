"""A process's lifetime: it dies with its parent (``die_with_parent``, and ``PDEATHSIG_EXEC`` for
a remote child's ssh client), and SIGTERM / SIGINT ask its loop to stop (``install_stop_signals``,
``StopRequested``). docs/architecture.md, "Start-up and shutdown"."""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable
from types import FrameType
from typing import Any, Protocol, TypeVar

T = TypeVar("T")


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
        _requested.append(128 + signum)
        events.push("stop", "", str(128 + signum).encode())

    # a new loop starts unstopped: a stop of an earlier loop of this process (a test's, in
    # process) must not end this one's start-up
    _requested.clear()
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


# the exit codes of the stop signals this process's loop was sent (install_stop_signals): a
# signal that came while nothing read the loop's queue (at start-up) still ends ``interruptible``
_requested: list[int] = []


def interruptible(call: Callable[[], T], abandon: Callable[[T], None] | None = None) -> T:
    """``call()``, a blocking call into Rust that runs no Python signal handler until it returns
    (``zenoh.open`` while it retries an endpoint: up to the connect deadline), made to end at
    once on SIGTERM / SIGINT: it runs on a helper thread while the main thread waits, and the
    signal's handler (the one installed before, then :class:`StopRequested`) ends the wait. A
    result that comes after the wait was given up goes to ``abandon`` (a session: closed).
    Outside the main thread (no signal reaches it) it is just ``call()``.

    The main thread waits in ``os.read`` on a pipe that is also the signal wake-up fd
    (``signal.set_wakeup_fd``): the kernel may deliver the signal to any of Zenoh's threads,
    and only that byte wakes the main thread then (a lock's wait would not notice)."""
    if threading.current_thread() is not threading.main_thread():
        return call()
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    lock = threading.Lock()
    box: list[tuple[bool, Any]] = []
    gave_up = closed = False

    def run() -> None:
        try:
            outcome: tuple[bool, Any] = (True, call())
        except BaseException as exc:  # noqa: BLE001  handed to the waiting thread as it is
            outcome = (False, exc)
        with lock:
            late = gave_up
            box.append(outcome)
            if not closed:
                os.write(write_fd, b"\0")
        if late and outcome[0] and abandon is not None:
            abandon(outcome[1])

    previous: dict[int, Any] = {
        sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)
    }

    def handler(signum: int, frame: FrameType | None) -> None:
        before = previous[signum]
        if callable(before):
            before(signum, frame)  # it may raise itself (the orchestrator's, KeyboardInterrupt)
        if before is not signal.SIG_IGN:
            raise StopRequested(128 + signum)

    for sig in previous:
        signal.signal(sig, handler)
    previous_fd = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    try:
        if _requested:  # stopped before this wait began: its item waits in an unread queue
            raise StopRequested(_requested[0])
        threading.Thread(target=run, name="interruptible", daemon=True).start()
        while not box:
            os.read(read_fd, 64)  # the call's byte, or a signal's: its handler runs after it
    except BaseException:
        with lock:
            gave_up = True
            late_result = box[0] if box else None
        if late_result is not None and late_result[0] and abandon is not None:
            abandon(late_result[1])  # it came just as the wait was given up
        raise
    finally:
        signal.set_wakeup_fd(previous_fd)
        for sig, before in previous.items():
            signal.signal(sig, before)
        with lock:
            closed = True
            os.close(write_fd)
        os.close(read_fd)
    ok, value = box[0]
    if not ok:
        raise value
    return value  # call()'s result, through the box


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
