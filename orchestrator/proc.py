"""A local process's state as /proc gives it (proc(5)): the one reader of ``/proc/<pid>/stat``'s
state letter, for the launcher, the run's monitor, the fork server's launcher side and the
bench."""

from __future__ import annotations

from pathlib import Path

# /proc/<pid>/stat's state letter (proc(5)) as a line names it
PROC_STATES = {
    "R": "running",
    "S": "sleeping",
    "D": "waiting in the kernel (uninterruptible)",
    "T": "stopped by a signal",
    "t": "stopped by a debugger",
    "Z": "exited, not yet reaped",
    "X": "exited",
    "I": "idle",
}


def proc_state(pid: int) -> str | None:
    """The state /proc gives process ``pid`` ('stopped by a signal', 'sleeping', ...), or None
    (gone, or not Linux)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_bytes()
    except OSError:
        return None
    letter = stat[stat.rfind(b")") + 2 :][:1].decode(errors="replace")
    return PROC_STATES.get(letter, f"state {letter}")


def running(pid: int) -> bool:
    """Whether ``pid`` exists and has not exited (a zombie has)."""
    return proc_state(pid) not in (None, PROC_STATES["Z"], PROC_STATES["X"])
