"""``formation bench --soak TICKS``: one long recorded run of the bench's grid formation, and every
process's resident set (VmRSS of /proc/<pid>/status) over time: the orchestrator (this process)
and each of its children (the world, the leader, every follower, the recorder), sampled every
``--every`` seconds while the run goes and once after it returned (docs/benchmarks.md, "Memory
over a long run").

RSS, not tracemalloc: tracemalloc sees Python's allocations only, not an array's pages as they
are touched (a preallocated trajectory grows the resident set row by row) nor a library's own
heap (the MCAP writer's chunk indexes are Rust's).
"""

from __future__ import annotations

import os
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from formation.orchestrator.bench.measure import grid_scenario_dict

SOAK_N = 5
SOAK_EVERY_S = 5.0
WARM_UP_SHARE = 0.1  # growth is measured from the first sample past this share of the ticks


def rss_kib(pid: int, field: str = "VmRSS") -> int | None:
    """VmRSS (or another ``field`` of /proc/<pid>/status: VmHWM, the peak) of ``pid`` (KiB), or
    None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return None


def role_of(argv: list[str]) -> str | None:
    """'world', 'leader', 'recorder', 'agent 3' for a child ``python -m formation.<role> ...``."""
    for a, b in zip(argv, argv[1:], strict=False):
        if a == "-m" and b.startswith("formation."):
            role = b.removeprefix("formation.")
            if role == "agent" and "--id" in argv[:-1]:
                return f"agent {argv[argv.index('--id') + 1]}"
            return role
    return None


FORK_SERVER = "orchestrator.zygote"  # the role of a run's fork server (orchestrator/zygote.py)


def children_of(parent: int) -> dict[int, str]:
    """The live processes of a run that ``parent`` started, by pid: their role. A run's local
    children are forked by its fork server, a child of ``parent``: the server's children count
    (and the server itself, a process of the run too)."""
    procs: list[tuple[int, int, str]] = []  # pid, parent, role
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_bytes()
            ppid = int(stat[stat.rfind(b")") + 2 :].split()[1])
            argv = Path(f"/proc/{entry}/cmdline").read_bytes().decode().split("\0")
        except (OSError, ValueError, IndexError):
            continue
        role = role_of(argv)
        if role is not None:
            procs.append((int(entry), ppid, role))
    servers = {pid for pid, ppid, role in procs if ppid == parent and role == FORK_SERVER}
    return {
        pid: "fork server" if role == FORK_SERVER else role
        for pid, ppid, role in procs
        if ppid == parent or (ppid in servers and role != FORK_SERVER)
    }


@dataclass
class Sample:
    """One reading: seconds since the run started, the run's tick then, RSS (MiB) by process."""

    t_s: float
    tick: int
    rss_mib: dict[str, float]


@dataclass
class SoakSampler:
    """Samples every process of the run every ``every_s`` seconds from a thread; ``tick`` is the
    run's progress as ``api.run`` reports it."""

    every_s: float
    log: TextIO | None = None
    samples: list[Sample] = field(default_factory=list)
    tick: int = 0
    roles: dict[int, str] = field(default_factory=dict)
    _halt: threading.Event = field(default_factory=threading.Event)
    _started: float = field(default_factory=time.monotonic)

    def sample(self) -> Sample:
        me = os.getpid()
        self.roles.update(children_of(me))
        rss: dict[str, float] = {}
        own = rss_kib(me)
        if own is not None:
            rss["orchestrator"] = round(own / 1024, 1)
        for pid, role in sorted(self.roles.items(), key=lambda kv: _order(kv[1])):
            kib = rss_kib(pid)
            if kib is not None:
                rss[role] = round(kib / 1024, 1)
        got = Sample(round(time.monotonic() - self._started, 1), self.tick, rss)
        self.samples.append(got)
        if self.log is not None:
            cells = "  ".join(f"{name} {mib:.1f}" for name, mib in rss.items())
            print(
                f"  {got.t_s:7.1f} s  tick {got.tick:>7}  RSS MiB: {cells}",
                file=self.log,
                flush=True,
            )
        return got

    def _loop(self) -> None:
        while not self._halt.wait(self.every_s):
            self.sample()

    def start(self) -> threading.Thread:
        thread = threading.Thread(target=self._loop, name="soak-sampler", daemon=True)
        thread.start()
        return thread

    def stop(self, thread: threading.Thread) -> None:
        self._halt.set()
        thread.join(timeout=self.every_s + 2.0)


def _order(role: str) -> tuple[int, int]:
    head, _, i = role.partition(" ")
    rank = {"orchestrator": 0, "world": 1, "leader": 2, "agent": 3, "recorder": 4}.get(head, 5)
    return rank, int(i) if i.isdigit() else 0


def growth(samples: list[Sample], ticks: int) -> dict[str, dict[str, float | None]]:
    """Per process: RSS at the first sample past the warm-up (``WARM_UP_SHARE`` of the ticks)
    and at its last sample while the run went (before its last tick: not the orchestrator
    reading the result), the growth between, and that growth per 1,000 ticks."""
    during = [s for s in samples if 0 < s.tick < ticks]
    warm = [s for s in during if s.tick >= WARM_UP_SHARE * ticks]
    out: dict[str, dict[str, float | None]] = {}
    if not warm:
        return out
    first = warm[0]
    for name in first.rss_mib:
        seen = [s for s in warm if name in s.rss_mib]
        last = seen[-1]
        dk = last.tick - first.tick
        grew = round(last.rss_mib[name] - first.rss_mib[name], 1)
        out[name] = {
            "from_tick": first.tick,
            "to_tick": last.tick,
            "from_mib": first.rss_mib[name],
            "to_mib": last.rss_mib[name],
            "growth_mib": grew,
            "growth_mib_per_1000_ticks": round(grew / dk * 1000, 3) if dk > 0 else None,
        }
    return out


def log_figures(path: Path) -> dict[str, Any]:
    """The log's size and its chunks (from each file's summary: the recorder's writer keeps one
    chunk index per chunk until the file is finished), over its segments when it reached the
    recorder's chunk bound (docs/logs.md, "Logs in segments"); ``log_files``: how many."""
    from mcap.reader import make_reader

    from formation.contract.segments import segment_files

    files = [path] if path.exists() else segment_files(path.parent, path.stem)
    size = chunks = messages = 0
    counted = True
    for f in files:
        size += f.stat().st_size
        with open(f, "rb") as fh:
            summary = make_reader(fh).get_summary()
        stats = None if summary is None else summary.statistics
        if stats is None:
            counted = False
            continue
        chunks += stats.chunk_count
        messages += stats.message_count
    return {
        "log_mib": round(size / 2**20, 1),
        "log_chunks": chunks if counted and files else None,
        "log_messages": messages if counted and files else None,
        "log_files": len(files),
    }


def soak(n: int, ticks: int, every_s: float, log: TextIO) -> dict[str, Any]:
    """The recorded run (the default recorder, into a temporary directory, removed after) and
    its samples; the orchestrator's RSS once more after ``run`` returned (the result read)."""
    from formation.contract.scenario import scenario_from_dict
    from formation.orchestrator.api import run
    from formation.orchestrator.recording import RecordOptions

    scenario = scenario_from_dict(grid_scenario_dict(n, ticks), source="<formation bench>")
    sampler = SoakSampler(every_s, log)
    load_before = os.getloadavg()
    out = Path(tempfile.mkdtemp(prefix="formation-soak-"))

    def progress(k: int, of: int) -> None:
        sampler.tick = k

    thread = sampler.start()
    try:
        result = run(scenario, record=RecordOptions(path=out / "run.mcap"), progress=progress)
        after, peak = rss_kib(os.getpid()), rss_kib(os.getpid(), "VmHWM")
        figures = log_figures(out / "run.mcap")
    finally:
        sampler.stop(thread)
        shutil.rmtree(out, ignore_errors=True)
    info = result.info
    return {
        "n": n,
        "ticks": ticks,
        "every_s": every_s,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "cpus": os.cpu_count(),
        "load_before": [round(x, 2) for x in load_before],
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "ticks_per_s": info.get("ticks_per_s"),
        "wall_s": round(result.wall_s, 1),
        "messages_recorded": info.get("messages_recorded"),
        "messages_lost": info.get("messages_lost"),
        "exit_code": result.exit_code,
        "orchestrator_after_result_mib": None if after is None else round(after / 1024, 1),
        "orchestrator_peak_mib": None if peak is None else round(peak / 1024, 1),
        **figures,
        "samples": [{"t_s": s.t_s, "tick": s.tick, "rss_mib": s.rss_mib} for s in sampler.samples],
        "growth": growth(sampler.samples, ticks),
    }


def print_soak_table(report: dict[str, Any]) -> None:
    """Every process: RSS past the warm-up and at the end, growth, per 1,000 ticks and per hour
    at the run's ticks/s."""
    rate = report.get("ticks_per_s") or 0.0
    print(
        f"formation bench --soak, {report['date']}: N = {report['n']}, {report['ticks']} ticks "
        f"recorded, {rate:g} ticks/s, {report['wall_s']} s; {report['cpus']} CPUs, load average "
        f"{' '.join(map(str, report['load_before']))} before, "
        f"{' '.join(map(str, report['load_after']))} after"
    )
    print(
        f"{'process':<14} {'RSS MiB':>8} {'at tick':>8} {'RSS MiB':>8} {'at tick':>8} "
        f"{'growth':>7} {'MiB/1000 ticks':>15} {'MiB/hour':>9}"
    )
    for name, g in report["growth"].items():
        per_k = g["growth_mib_per_1000_ticks"]
        hour = "-" if per_k is None or not rate else f"{per_k * rate * 3.6:.1f}"
        print(
            f"{name:<14} {g['from_mib']:>8.1f} {g['from_tick']:>8} {g['to_mib']:>8.1f} "
            f"{g['to_tick']:>8} {g['growth_mib']:>7.1f} "
            f"{'-' if per_k is None else format(per_k, '.3f'):>15} {hour:>9}"
        )
    after = report.get("orchestrator_after_result_mib")
    if after is not None:
        print(
            f"orchestrator once the result was read and its metrics computed: {after:.1f} MiB "
            f"(its peak over the whole command, VmHWM: {report['orchestrator_peak_mib']} MiB)"
        )
    print(
        f"messages recorded {report['messages_recorded']}, lost {report['messages_lost']}, "
        f"exit code {report['exit_code']}; the log: {report['log_mib']} MiB, "
        f"{report['log_chunks']} chunks, {report['log_messages']} messages, in "
        f"{report.get('log_files', 1)} file(s)"
    )
