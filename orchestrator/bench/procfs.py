"""Sampling /proc for ``formation bench``: peak RSS (``VmHWM``), CPU time (utime + stime), and
whether a process is still alive."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

from formation.orchestrator.proc import running


class RssSampler(threading.Thread):
    """Samples VmHWM (peak resident set) of some processes until stopped; keeps the largest."""

    def __init__(self, pids: list[int], period_s: float = 0.2) -> None:
        super().__init__(name="rss-sampler", daemon=True)
        self.pids = pids
        self.period_s = period_s
        self.peak_kb: dict[int, int] = {}
        self._halt = threading.Event()

    def sample(self) -> None:
        for pid in self.pids:
            try:
                text = Path(f"/proc/{pid}/status").read_text()
            except OSError:
                continue
            for line in text.splitlines():
                if line.startswith("VmHWM:"):
                    kb = int(line.split()[1])
                    self.peak_kb[pid] = max(self.peak_kb.get(pid, 0), kb)

    def run(self) -> None:
        # a first sample at once: a short run (forked followers join in a tenth of a second) can
        # be over before the first period ends
        self.sample()
        while not self._halt.wait(self.period_s):
            self.sample()

    def stop(self) -> float | None:
        self._halt.set()
        self.join(timeout=2.0)
        self.sample()  # the processes still there: their peak so far (VmHWM only grows)
        return max(self.peak_kb.values()) / 1024.0 if self.peak_kb else None


_CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float | None:
    """utime + stime of every thread of ``pid`` so far (/proc/<pid>/stat), or None if gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_bytes()
    except OSError:
        return None
    fields = stat[stat.rfind(b")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK


def context_switches(pid: int) -> tuple[int, int] | None:
    """Voluntary and involuntary context switches of every thread of ``pid`` so far
    (/proc/<pid>/task/*/status), or None if it is gone. Voluntary: a thread waited (for a
    message, a lock); involuntary: the scheduler took the core away (the machine is full)."""
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return None
    vol = invol = 0
    for tid in tasks:
        try:
            text = Path(f"/proc/{pid}/task/{tid}/status").read_text()
        except OSError:
            continue  # a thread that ended meanwhile
        for line in text.splitlines():
            if line.startswith("voluntary_ctxt_switches:"):
                vol += int(line.split()[1])
            elif line.startswith("nonvoluntary_ctxt_switches:"):
                invol += int(line.split()[1])
    return vol, invol


class CpuWindow:
    """CPU time each process spends per tick between two ticks of a run (K/10 and 9K/10).

    ``mark(k)`` is called as the run reports its tick; the first call at or past each mark
    snapshots the CPU times and context switches of every process (and the wall clock).
    ``per_tick()`` gives ms of CPU per tick by role, and the wall ms per tick, over that window;
    ``switches_per_tick()`` the context switches per tick by role.
    """

    def __init__(self, roles: dict[int, str], ticks: int) -> None:
        self.roles = roles  # pid -> 'world' / 'leader' / 'agent' / 'orchestrator'
        self.marks = [ticks // 10, (9 * ticks) // 10]
        self.snaps: list[tuple[int, float, dict[int, float]]] = []
        self.switches: list[dict[int, tuple[int, int]]] = []

    def mark(self, k: int) -> None:
        if len(self.snaps) < len(self.marks) and k >= self.marks[len(self.snaps)]:
            now = time.monotonic()
            cpu = {pid: c for pid in self.roles if (c := cpu_seconds(pid)) is not None}
            self.snaps.append((k, now, cpu))
            self.switches.append(
                {pid: s for pid in self.roles if (s := context_switches(pid)) is not None}
            )

    def switches_per_tick(self) -> dict[str, dict[str, float]] | None:
        """Per role (all its processes together): voluntary and involuntary context switches per
        tick over the window, as ``{"world": {"voluntary": v, "involuntary": i}, ...}``."""
        if len(self.switches) < 2 or self.snaps[1][0] <= self.snaps[0][0]:
            return None
        dk = self.snaps[1][0] - self.snaps[0][0]
        s0, s1 = self.switches
        out: dict[str, dict[str, float]] = {}
        for pid, role in self.roles.items():
            if pid in s0 and pid in s1:
                cell = out.setdefault(role, {"voluntary": 0.0, "involuntary": 0.0})
                cell["voluntary"] += (s1[pid][0] - s0[pid][0]) / dk
                cell["involuntary"] += (s1[pid][1] - s0[pid][1]) / dk
        return {r: {k: round(v, 2) for k, v in c.items()} for r, c in out.items()}

    def per_tick(self) -> dict[str, float] | None:
        if len(self.snaps) < 2 or self.snaps[1][0] <= self.snaps[0][0]:
            return None
        (k0, t0, c0), (k1, t1, c1) = self.snaps
        dk = k1 - k0
        out: dict[str, float] = {"wall": (t1 - t0) / dk * 1e3}
        for pid, role in self.roles.items():
            if pid in c0 and pid in c1:
                out[role] = out.get(role, 0.0) + (c1[pid] - c0[pid]) / dk * 1e3
        out["total"] = sum(v for k, v in out.items() if k != "wall")
        return {k: round(v, 3) for k, v in out.items()}


class TotalSampler(RssSampler):
    """Samples VmHWM and utime + stime of every process of a run until stopped: keeps each
    one's peak RSS and its last CPU reading (the last before it exits)."""

    def __init__(self, pids: list[int], period_s: float = 0.5) -> None:
        super().__init__(pids, period_s)
        self.cpu_s: dict[int, float] = {}

    def sample(self) -> None:
        super().sample()
        self.sample_cpu()

    def sample_cpu(self) -> None:
        """The CPU readings alone (one read of /proc/<pid>/stat each): cheap enough for every
        progress report of a run, so that a run shorter than the period is read near its end."""
        for pid in self.pids:
            c = cpu_seconds(pid)
            if c is not None:
                self.cpu_s[pid] = max(self.cpu_s.get(pid, 0.0), c)


def alive(pid: int) -> bool:
    """Whether ``pid`` still exists and is not a zombie."""
    return running(pid)
