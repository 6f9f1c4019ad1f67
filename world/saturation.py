"""Telling a late neighbour from a starved machine (docs/results.md, "CPU saturation").

With network links a follower's law goes without a neighbour's datum that is not in within
``run.link_timeout_ms`` of its inbox: a ``network`` drop. A datum is late because the network
delayed it, or because a process on the way (the sender, the receiver, the world) waited for a
CPU. The world tells the two apart for its own host: each tick it notes the tick's wall time and
how long, within it, some runnable task of the host waited for a CPU (Linux's CPU pressure,
``/proc/pressure/cpu``, the "some" line's ``total``, in microseconds). A tick whose share of
such waiting, over the last :data:`SPAN_S` of ticks ending with it, reaches
:data:`SATURATED_SHARE` is **CPU-saturated**; network drops at such a tick
may be late data from starved processes, not the network.

The classifier (:class:`Saturation`) is pure: it takes each tick's wall time, stall time and
network drops, so recorded timings test it without a machine to starve. Reading the pressure
(:class:`CpuPressure`) costs one ``pread`` a tick on a file kept open: :class:`TickWindows`
reads it once a tick, at the tick's end, and each tick's window runs from the previous reading
to this one (the first from the run's first tick's start), so the windows are back to back and
every stall of the run falls in exactly one tick.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

PRESSURE_FILE = "/proc/pressure/cpu"
# A tick's share is taken over the last SPAN_S of ticks: the kernel's pressure totals advance
# in steps of a few ms (beside four CPU hogs on 2 cores a 4 ms tick read 0 % or 100 %, nothing
# between, and a drop at a tick of 0 % went unflagged), so a shorter window is noise. Measured
# 2026-12-24 on 2 cores, ring-20 with network links: over 100 ms, 0 % on a quiet machine once
# past tick 0, 26-100 % beside four or eight hogs (the host-wide "some" share does not reach
# 100 % there: the run's processes keep waking and taking the CPUs); the network drops of those
# runs came at 53-100 %. Hence a quarter, where half (the first choice) flipped by the noise.
SATURATED_SHARE = 0.25  # of the span's wall time, some task of the host waited for a CPU
SPAN_S = 0.1


def stall_us(text: bytes) -> int | None:
    """The ``total`` (microseconds) of the "some" line of a CPU pressure file, or None."""
    for line in text.split(b"\n"):
        if line.startswith(b"some "):
            for item in line.split():
                if item.startswith(b"total="):
                    try:
                        return int(item[6:])
                    except ValueError:
                        return None
    return None


class CpuPressure:
    """The host's CPU stall time so far, in seconds (None where the kernel has no PSI)."""

    def __init__(self, path: str = PRESSURE_FILE) -> None:
        try:
            self._fd: int | None = os.open(path, os.O_RDONLY)
        except OSError:
            self._fd = None

    @property
    def available(self) -> bool:
        return self._fd is not None

    def stall_s(self) -> float | None:
        if self._fd is None:
            return None
        try:
            us = stall_us(os.pread(self._fd, 256, 0))
        except OSError:
            return None
        return None if us is None else us / 1e6

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


class TickWindows:
    """Each tick's wall time and the host's CPU stall within it, from one reading a tick.

    ``start()`` before the first tick takes the first reading (later calls do nothing);
    ``end()`` at each tick's end takes the next and returns (wall s, stall s or None) since the
    one before. ``read`` is :meth:`CpuPressure.stall_s` (a fake in the tests)."""

    def __init__(
        self, read: Callable[[], float | None], clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.read = read
        self.clock = clock
        self.last: tuple[float, float | None] | None = None  # (clock, stall so far)

    def start(self) -> None:
        if self.last is None:
            self.last = (self.clock(), self.read())

    def end(self) -> tuple[float, float | None]:
        self.start()
        assert self.last is not None
        t0, stall0 = self.last
        now, stall1 = self.clock(), self.read()
        self.last = (now, stall1)
        return now - t0, None if stall0 is None or stall1 is None else stall1 - stall0


@dataclass
class Saturation:
    """Per tick: was the host's CPU saturated, and how many network drops came then.

    ``tick(wall_s, stall_s, network_drops)`` adds one tick; ``stall_s`` None (no PSI) leaves it
    unmeasured. The figures (:meth:`as_dict`) go into the result row.
    """

    threshold: float = SATURATED_SHARE
    measured_ticks: int = 0
    saturated_ticks: int = 0
    network_drops: int = 0
    drops_while_saturated: int = 0
    max_share: float = 0.0
    span_s: float = SPAN_S
    _recent: deque[tuple[float, float]] = field(default_factory=deque, repr=False)
    _sums: tuple[float, float] = (0.0, 0.0)  # wall and stall of _recent

    def tick(self, wall_s: float, stall_s: float | None, network_drops: int) -> bool:
        """Add one tick; whether it was CPU-saturated: its share of stall over the last
        :data:`SPAN_S` of ticks ending with it (the tick alone when it is that long)."""
        self.network_drops += network_drops
        if stall_s is None or wall_s <= 0.0:
            return False
        self._recent.append((wall_s, stall_s))
        wall, stall = self._span()
        share = min(max(stall / wall, 0.0), 1.0)
        self.measured_ticks += 1
        self.max_share = max(self.max_share, share)
        if share < self.threshold:
            return False
        self.saturated_ticks += 1
        self.drops_while_saturated += network_drops
        return True

    def _span(self) -> tuple[float, float]:
        """Wall and stall of the latest ticks that together last SPAN_S (or all there are): the
        running sums of ``_recent``, whose older ticks are dropped once the rest still last it
        (amortised O(1) a tick)."""
        w, st = self._recent[-1]
        self._sums = (self._sums[0] + w, self._sums[1] + st)
        while len(self._recent) > 1 and self._sums[0] - self._recent[0][0] >= self.span_s - 1e-9:
            w0, st0 = self._recent.popleft()
            self._sums = (self._sums[0] - w0, self._sums[1] - st0)
        return self._sums

    def as_dict(self) -> dict[str, float | int | None]:
        measured = self.measured_ticks > 0
        return {
            "cpu_saturated_ticks": self.saturated_ticks if measured else None,
            "cpu_measured_ticks": self.measured_ticks,
            "cpu_max_stall_share": round(self.max_share, 3) if measured else None,
            "network_drops_while_saturated": self.drops_while_saturated if measured else None,
        }

    def warning(self) -> str | None:
        """One line when network drops coincide with a saturated CPU, else None."""
        if not self.drops_while_saturated:
            return None
        return (
            f"{self.drops_while_saturated} of {self.network_drops} network drops came at ticks "
            f"when this host's CPU was saturated ({self.saturated_ticks} of "
            f"{self.measured_ticks} ticks with some task waiting for a CPU >= "
            f"{self.threshold:.0%} of the tick's last {self.span_s * 1e3:g} ms): they may be "
            "late data of starved processes, "
            "not the network (docs/results.md, CPU saturation)"
        )
