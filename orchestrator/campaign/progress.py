"""The progress of a sweep over its jobs, with an ETA, on stderr.

Live (one line rewritten with a carriage return) on a terminal and in Jupyter (ipykernel's
stderr shows a rewritten line as one line); elsewhere (a log file, CI) a line every tenth of the
jobs (and at least once a minute). A failed job is always one line of its own. ``enabled=False``
silences all but those.
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

LOG_EVERY_S = 60.0  # without a terminal: a line every tenth of the jobs, and at least this often


def in_jupyter() -> bool:
    """True inside a Jupyter kernel (its stderr is not a terminal but shows \\r as one line)."""
    shell = sys.modules.get("IPython")
    if shell is None or "ipykernel" not in sys.modules:
        return False
    ip = shell.get_ipython() if hasattr(shell, "get_ipython") else None
    return ip is not None and type(ip).__name__ == "ZMQInteractiveShell"


class JobProgress:
    """Call ``done(label, row)`` as jobs finish; ``close()`` at the end."""

    def __init__(
        self,
        name: str,
        total: int,
        skipped: int = 0,
        enabled: bool | None = None,
        stream: TextIO | None = None,
    ) -> None:
        self.name = name
        self.total = total
        self.skipped = skipped
        self.stream = stream if stream is not None else sys.stderr
        live = self.stream.isatty() or in_jupyter()
        self.mode = "off" if enabled is False else "live" if live else "log"
        self.done_count = 0
        self.failed = 0
        self.start = time.perf_counter()
        self._last = 0.0
        self._next_log = 0.1
        self._width = 0

    def line(self) -> str:
        ran = self.done_count
        left = self.total - self.skipped - ran
        elapsed = time.perf_counter() - self.start
        eta = elapsed / ran * left if ran else None
        parts = [f"sweep {self.name}: {self.skipped + ran}/{self.total} jobs"]
        if self.skipped:
            parts.append(f"{self.skipped} from before")
        if self.failed:
            parts.append(f"{self.failed} failed")
        parts.append(f"{elapsed:.0f} s")
        parts.append("ETA " + ("?" if eta is None else _duration(eta)))
        return ", ".join(parts)

    def start_line(self) -> None:
        if self.mode != "off":
            self._emit(self.line(), force=True)

    def done(self, label: str, row: dict[str, Any]) -> None:
        self.done_count += 1
        if row.get("exit_code") != 0:
            self.failed += 1
            self._clear()
            print(
                f"formation sweep: job {label} failed (exit {row.get('exit_code')}): "
                f"{row.get('error')}",
                file=self.stream,
                flush=True,
            )
        if self.mode == "off":
            return
        fraction = (self.skipped + self.done_count) / max(self.total, 1)
        if self.mode == "log":
            now = time.perf_counter()
            due = fraction + 1e-12 >= self._next_log or now - self._last >= LOG_EVERY_S
            if due or self.done_count + self.skipped == self.total:
                while self._next_log <= fraction + 1e-12:
                    self._next_log += 0.1
                self._last = now
                print(self.line(), file=self.stream, flush=True)
            return
        self._emit(self.line(), force=self.done_count + self.skipped == self.total)

    def _emit(self, text: str, force: bool = False) -> None:
        now = time.perf_counter()
        if self.mode == "log":
            print(text, file=self.stream, flush=True)
            return
        if not force and now - self._last < 0.1:
            return
        self._last = now
        pad = max(0, self._width - len(text))
        self.stream.write("\r" + text + " " * pad)
        self.stream.flush()
        self._width = len(text)

    def _clear(self) -> None:
        if self.mode == "live" and self._width:
            self.stream.write("\r" + " " * self._width + "\r")
            self._width = 0

    def close(self) -> None:
        if self.mode == "live" and self._width:
            self.stream.write("\n")
            self.stream.flush()
            self._width = 0


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"
