"""A progress display for long runs: tick, simulated time, ticks/s and ETA, on a TTY only.

It uses ``rich`` when it is installed (the ``progress`` extra) and a one-line fallback otherwise;
both draw on stderr (stdout carries the result). It is silent when stderr is not a terminal or
when asked to be (``--json``).
"""

from __future__ import annotations

import sys
import time
from types import TracebackType
from typing import TYPE_CHECKING, Self

if TYPE_CHECKING:  # rich is optional (the ``progress`` extra)
    from rich.progress import Progress, TaskID


class ProgressDisplay:
    """Call with (tick, ticks) as the run advances; use as a context manager."""

    def __init__(self, label: str, dt: float, enabled: bool | None = None) -> None:
        self.label = label
        self.dt = dt
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self._start = time.perf_counter()
        self._last = 0.0
        self._origin: tuple[float, int] | None = None
        self._rich: Progress | None = None
        self._task: TaskID | None = None  # the bar's one task (with rich)

    def __enter__(self) -> Self:
        self._start = time.perf_counter()
        if not self.enabled:
            return self
        try:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                Progress,
                TextColumn,
                TimeRemainingColumn,
            )
        except ImportError:
            return self
        self._rich = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TextColumn("tick {task.completed:.0f}/{task.total:.0f}"),
            TextColumn("t = {task.fields[sim_t]:.2f} s"),
            TextColumn("{task.fields[rate]:.0f} ticks/s"),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            transient=True,
            console=Console(file=sys.stderr),  # stderr, as the fallback: stdout is the result's
        )
        self._rich.__enter__()
        self._task = self._rich.add_task(self.label, total=1, sim_t=0.0, rate=0.0)
        return self

    def __call__(self, tick: int, ticks: int) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if self._origin is None:  # the rate counts from the first tick seen, not the start-up
            self._origin = (now, tick)
        if now - self._last < 0.1 and tick < ticks:
            return
        self._last = now
        rate = (tick - self._origin[1]) / max(now - self._origin[0], 1e-9)
        if self._rich is not None:
            assert self._task is not None  # (added with the bar)
            self._rich.update(
                self._task, completed=tick, total=ticks, sim_t=tick * self.dt, rate=rate
            )
            return
        eta = (ticks - tick) / rate if rate > 0 else 0.0
        sys.stderr.write(
            f"\r{self.label}: tick {tick}/{ticks}  t = {tick * self.dt:.2f} s  "
            f"{rate:.0f} ticks/s  ETA {eta:.0f} s "
        )
        sys.stderr.flush()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if not self.enabled:
            return
        if self._rich is not None:
            self._rich.__exit__(exc_type, exc, tb)
        else:
            sys.stderr.write("\r\033[K")
            sys.stderr.flush()
