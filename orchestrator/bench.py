"""``formation bench``: ticks/s of real runs against the bare lockstep floor, measured in one go.

For each N (``--n 5,20,50``) it measures, one after the other on this machine:

* the floor: ``orchestrator/floor.py``, a world-like process publishing tick k and N processes
  each answering it with one small msgpack message, with the run's Zenoh settings and join
  handshake; no law, no recording;
* the real thing: ``orchestrator.api.run`` (what ``formation run`` does) on a generated grid
  formation of N followers (spacing 8, grid edges, the leader heard by follower 1): its ticks/s
  (the world's loop), its start-up time to tick 0 (``startup_s``), and the peak RSS of its agent
  processes (``VmHWM`` of /proc/<pid>/status, sampled while the run goes: the largest of up to
  three agents).

It also reads the CPU time of every process between ticks K/10 and 9K/10 (utime + stime of
/proc/<pid>/stat at two progress reports), so each figure comes with where the CPU went.
``--ladder`` adds two floors in between (one message per agent; and the followers' real
decode + law + encode), ``--repeat R`` keeps the best of R, ``--zenoh-set`` tries a Zenoh
setting on floor and run alike.

It prints a table and, with ``--json``, one JSON line last. ``docs/benchmarks.md`` has the
figures measured here. This is a benchmark, not a test: it never fails on a missed target, it
says so. Figures move by tens of percent with the machine's load: compare only figures taken
in one run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from contract.errors import UserError

TARGET_RATIO = 0.75  # ticks/s >= 0.75 of the floor, at N = 5 and N = 50
TARGET_STARTUP_S = 3.0  # at N = 5
TARGET_RSS_MB = 80.0


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "bench",
        help="measure ticks/s against the bare lockstep floor",
        description="Measure a run's ticks/s, start-up time and agent memory against the bare "
        "two-hop lockstep floor, for several N, in one go (see docs/benchmarks.md).",
    )
    p.add_argument("--n", default=None, metavar="N,N,...",
                   help="numbers of followers to measure (default 5,20,50; with --scale 5,10,20,50,100)")
    p.add_argument("--ticks", type=int, default=None, metavar="K",
                   help="ticks per run, floor and real alike (default: max(300, 10000 // N))")
    p.add_argument("--repeat", type=int, default=1, metavar="R",
                   help="measure each N this many times (floor and run in turn) and keep the best of each (default 1)")
    p.add_argument("--ladder", action="store_true",
                   help="also measure the floor with one message per agent, and with the followers' "
                        "real work (decode, law, encode): where a real tick's time goes")
    p.add_argument("--zenoh-set", action="append", default=[], metavar="KEY=JSON5",
                   help="set a Zenoh config key in every session, floor and run alike (experiments), "
                        "e.g. transport/shared_memory/enabled=false")
    p.add_argument("--scale", action="store_true",
                   help="the scaling bench: N = 5,10,20,50,100 (1,000 ticks at N >= 100), total RSS and "
                        "CPU per follower-tick of every run, the scale targets, and a PNG of ticks/s "
                        "against N beside the floor (needs matplotlib)")
    p.add_argument("--png", default=None, metavar="PATH",
                   help="with --scale: where to write the plot (default bench-scale.png)")
    p.add_argument("--json", action="store_true", help="print one JSON line last")
    p.set_defaults(func=cmd_bench)


def parse_ns(text: str) -> list[int]:
    try:
        ns = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"--n {text!r}: expected a comma-separated list of integers, e.g. 5,20,50") from None
    if not ns or any(n < 1 for n in ns):
        raise UserError(f"--n {text!r}: every N must be >= 1")
    return ns


def default_ticks(n: int) -> int:
    return max(300, 10000 // n)


# --------------------------------------------------------------------------------------------
# The generated formation
# --------------------------------------------------------------------------------------------


def grid_scenario_dict(n: int, ticks: int, dt: float = 0.01, spacing: float = 8.0, seed: int = 0) -> dict[str, Any]:
    """N followers on a grid ``spacing`` apart behind the leader (follower 1 at the leader),
    grid edges as the neighbour graph (connected), the leader heard by follower 1, the law of
    the paper's Example 1; each starts within 1 of its slot (seeded)."""
    cols = math.ceil(math.sqrt(n))
    rng = np.random.default_rng(seed)
    followers = []
    edges = []
    for i in range(n):
        r, c = divmod(i, cols)
        tau = [-spacing * c, -spacing * r]
        jitter = rng.uniform(-1.0, 1.0, 2)
        followers.append({"p": [tau[0] + float(jitter[0]), tau[1] + float(jitter[1])], "v": [0.0, 0.0], "tau": tau})
        if c > 0:
            edges.append([i, i + 1])  # left neighbour (ids are 1-based)
        if r > 0:
            edges.append([i + 1 - cols, i + 1])  # the one above
    return {
        "name": f"bench-grid-{n}",
        "description": f"formation bench: {n} followers on a {cols}-column grid",
        "dim": 2,
        "run": {"dt": dt, "T": round(ticks * dt, 10), "seed": seed, "join_timeout_s": 120.0,
                "loss_deadline_s": 10.0},
        "control": {"k1": -1.0, "k2": -0.3, "k3": 0.0, "eps1": 2.0, "eps2": 2.0, "ca": True, "cp": True,
                    "chattering_free": True},
        "field": {"r": 1.0, "r_out": 5.0, "r_bar": 6.0, "R_t": 32.0, "R_in": 35.0, "R_out": 39.0,
                  "delta_ca": 200.0, "delta_conn": 200.0, "mu": 0.1},
        "topology": {"edges": edges, "leader_links": [1]},
        "leader": {"p": [0.0, 0.0], "v": [1.0, 0.5], "input": {"kind": "zero"}},
        "followers": followers,
    }


# --------------------------------------------------------------------------------------------
# Measuring
# --------------------------------------------------------------------------------------------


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
        while not self._halt.wait(self.period_s):
            self.sample()

    def stop(self) -> float | None:
        self._halt.set()
        self.join(timeout=2.0)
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


class CpuWindow:
    """CPU time each process spends per tick between two ticks of a run (K/10 and 9K/10).

    ``mark(k)`` is called as the run reports its tick; the first call at or past each mark
    snapshots the CPU times of every process (and the wall clock). ``per_tick()`` gives ms of
    CPU per tick by role, and the wall ms per tick, over that window.
    """

    def __init__(self, roles: dict[int, str], ticks: int) -> None:
        self.roles = roles  # pid -> 'world' / 'leader' / 'agent' / 'orchestrator'
        self.marks = [ticks // 10, (9 * ticks) // 10]
        self.snaps: list[tuple[int, float, dict[int, float]]] = []

    def mark(self, k: int) -> None:
        if len(self.snaps) < len(self.marks) and k >= self.marks[len(self.snaps)]:
            now = time.monotonic()
            cpu = {pid: c for pid in self.roles if (c := cpu_seconds(pid)) is not None}
            self.snaps.append((k, now, cpu))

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
        for pid in self.pids:
            c = cpu_seconds(pid)
            if c is not None:
                self.cpu_s[pid] = max(self.cpu_s.get(pid, 0.0), c)


def _alive(pid: int) -> bool:
    """Whether ``pid`` still exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_bytes()
    except OSError:
        return False
    return stat[stat.rfind(b")") + 2 :].split()[0] != b"Z"


def measure_run(n: int, ticks: int, extra: tuple[tuple[str, str], ...] = (), totals: bool = False) -> dict[str, Any]:
    """One distributed run of the grid formation: ticks/s, start-up, agent peak RSS (MiB).
    With ``totals``, also the sum of every process's peak RSS, the followers' CPU time over the
    whole run per follower-tick, and whether every process had exited once the run returned."""
    from contract.scenario import scenario_from_dict
    from orchestrator.api import run
    from transport.net import ZenohOptions

    scenario = scenario_from_dict(grid_scenario_dict(n, ticks), source="<formation bench>")
    samplers: list[RssSampler] = []
    windows: list[CpuWindow] = []
    total: list[TotalSampler] = []
    started: list[list[int]] = []

    def on_started(pids: list[int], keys: Any) -> None:
        agents = pids[2:]  # the launcher starts the world, the leader, then agents 1..N
        started.append(list(pids))
        s = RssSampler(sorted({agents[0], agents[len(agents) // 2], agents[-1]}))
        s.start()
        samplers.append(s)
        if totals:
            t = TotalSampler(list(pids))
            t.start()
            total.append(t)
        roles = {pids[0]: "world", pids[1]: "leader", os.getpid(): "orchestrator"}
        roles.update({pid: "agents" for pid in agents})
        windows.append(CpuWindow(roles, scenario.run.ticks))

    def progress(k: int, of: int) -> None:
        if windows:
            windows[0].mark(k)
        if total and k >= of:  # the last tick: the CPU times just before the processes exit
            total[0].sample()

    try:
        result = run(scenario, on_started=on_started, progress=progress, zenoh=ZenohOptions(extra=extra))
    finally:
        rss = samplers[0].stop() if samplers else None
        if total:
            total[0].stop()
    if result.info["messages_dropped"]:
        raise RuntimeError(f"the bench run at N = {n} dropped messages: {result.info['messages_dropped_by_cause']}")
    more: dict[str, Any] = {}
    if totals and total and started:
        t, pids = total[0], started[0]
        agents = pids[2:]
        cpu = sum(t.cpu_s.get(pid, 0.0) for pid in agents)
        deadline = time.monotonic() + 5.0
        while (left := [pid for pid in pids if _alive(pid)]) and time.monotonic() < deadline:
            time.sleep(0.1)
        more = {
            "total_rss_mb": round(sum(t.peak_kb.values()) / 1024.0, 1) if t.peak_kb else None,
            "total_rss_processes": len(t.peak_kb),
            "cpu_per_follower_tick_us": round(cpu / n / scenario.run.ticks * 1e6, 1) if cpu else None,
            "left_alive": left,
            "clean": not left,
        }
    return {**more,
        "ticks": scenario.run.ticks,
        "ticks_per_s": result.info["ticks_per_s"],
        "startup_s": result.info["startup_s"],
        "agent_rss_mb": None if rss is None else round(rss, 1),
        "cpu_ms_per_tick": windows[0].per_tick() if windows else None,
    }


def measure_floor(n: int, ticks: int, fanout: str = "one", work: str = "none",
                  extra: tuple[tuple[str, str], ...] = (), timeout_s: float = 300.0) -> dict[str, Any]:
    """The bare lockstep with N answering processes: ticks/s of the floor world's loop.
    ``fanout``/``work`` add back parts of a real tick (``orchestrator/floor.py``)."""
    import msgpack

    from orchestrator.distributed import make_run_id
    from orchestrator.launch import Launcher
    from transport.net import ZenohOptions, free_tcp_port, listen_endpoint, open_session

    run_id = make_run_id(f"floor-{n}")
    # The run's star (orchestrator/placement.py): gossip off; the floor world listens on its own
    # endpoint; every agent connects to the world and to the bench's (the orchestrator's) endpoint.
    endpoint = listen_endpoint(free_tcp_port())
    while (world_ep := listen_endpoint(free_tcp_port())) == endpoint:
        pass
    tmp = Path(tempfile.mkdtemp(prefix=f"formation-{run_id}-"))
    events: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
    launcher = Launcher(tmp / "logs", on_exit=lambda c, code: events.put(("exit", (c.name, code))))
    ok = False
    try:
        # The bench's own session plays the orchestrator's part.
        with open_session(ZenohOptions(listen=(endpoint,), extra=extra, gossip=False)) as session:
            sub = session.declare_subscriber(
                f"floor/{run_id}/progress", lambda smp: events.put(("progress", smp.payload.to_bytes()))
            )
            common = ["--run", run_id, "--join-timeout", "120", "--n", str(n),
                      "--fanout", fanout, "--work", work, *ZenohOptions(extra=extra, gossip=False).as_args()]
            world = launcher.spawn("orchestrator.floor", ["world", "--ticks", str(ticks), "--connect", endpoint,
                                                          "--listen", world_ep, *common])
            for i in range(1, n + 1):
                launcher.spawn("orchestrator.floor", ["agent", "--id", str(i), "--connect", endpoint,
                                                      "--connect", world_ep, *common], fid=i)
            pids = launcher.pids()
            roles = {pids[0]: "world", os.getpid(): "orchestrator"}
            roles.update({pid: "agents" for pid in pids[1:]})
            window = CpuWindow(roles, ticks)
            end = time.monotonic() + timeout_s
            while True:
                try:
                    kind, value = events.get(timeout=max(end - time.monotonic(), 0.001))
                except queue.Empty:
                    raise RuntimeError(f"the floor at N = {n} did not finish within {timeout_s:g} s") from None
                if kind == "progress":
                    window.mark(msgpack.unpackb(value)["k"])
                    continue
                name, code = value
                if name == "orchestrator.floor":
                    break
                if code != 0:
                    child = next(c for c in launcher.children if c.name == name)
                    raise RuntimeError(f"floor {name} exited with {code}: {' | '.join(child.last_lines(3))}")
            if code != 0:
                raise RuntimeError(f"the floor world exited with {code}: {' | '.join(world.last_lines(3))}")
            lines = [ln for ln in world.last_lines(20) if ln.startswith("{")]
            result = json.loads(lines[-1])
            del sub
        ok = True
        return {"ticks": ticks, "floor_ticks_per_s": round(result["ticks_per_s"], 2),
                "floor_cpu_ms_per_tick": window.per_tick()}
    finally:
        launcher.stop_all()
        if ok:
            shutil.rmtree(tmp, ignore_errors=True)


LADDER = (("fanout_each", "each", "none"), ("fanout_each_law", "each", "law"))


def scale_ticks(n: int) -> int:
    """Ticks per run of ``--scale``: 1,000 from N = 100 on, else ``default_ticks`` (2000 at 5,
    1000 at 10, 500 at 20, 300 at 50)."""
    return 1000 if n >= 100 else default_ticks(n)


SCALE_NS = "5,10,20,50,100"
SCALE_TARGET_N = 100
SCALE_TARGET_TICKS = 1000
SCALE_TARGET_STARTUP_S = 10.0


def bench_scale(ns: list[int], ticks: int | None, log: Any, extra: tuple[tuple[str, str], ...] = (),
                repeat: int = 1) -> dict[str, Any]:
    """For every N: the floor, then the real run with totals, ``repeat`` times in turn (floor,
    run, floor, run, ...: a drift of the machine's speed hits both), keeping the best of each
    (a run is clean only if every repetition was). A failure at one N is recorded (its error
    line) and the bench goes on."""
    load_before = os.getloadavg()
    rows: dict[int, dict[str, Any]] = {}
    best_key = {"floor": "floor_ticks_per_s", "run": "ticks_per_s"}
    for n in ns:
        k = ticks or scale_ticks(n)
        row: dict[str, Any] = {"ticks": k, "repeat": repeat}
        errors = []
        clean = True
        for r in range(repeat):
            for part in ("floor", "run"):
                print(f"  N = {n}: {part} ({k} ticks){f' #{r + 1}' if repeat > 1 else ''} ...", file=log, flush=True)
                try:  # a failed floor does not stop the run from being measured, nor the reverse
                    got = (measure_floor(n, k, extra=extra) if part == "floor"
                           else measure_run(n, k, extra, totals=True))
                except Exception as exc:  # noqa: BLE001 - a benchmark reports a failure and goes on
                    code = getattr(exc, "exit_code", None)
                    errors.append(f"{part}: {type(exc).__name__}{'' if code is None else f' (exit {code})'}: {exc}")
                    row[f"{part}_error"] = errors[-1]
                    print(f"  N = {n}: {part} FAILED: {errors[-1]}", file=log, flush=True)
                    continue
                clean = clean and got.get("clean", True)
                if got[best_key[part]] > row.get(best_key[part], -1.0):
                    row.update(got)
        if "clean" in row:
            row["clean"] = clean
        if errors:
            row["error"] = "; ".join(errors)
        if row.get("ticks_per_s") and row.get("floor_ticks_per_s"):
            row["ratio"] = round(row["ticks_per_s"] / row["floor_ticks_per_s"], 3)
        print(f"         floor {row.get('floor_ticks_per_s')} ticks/s, run {row.get('ticks_per_s')} ticks/s, "
              f"start-up {row.get('startup_s')} s, total RSS {row.get('total_rss_mb')} MB, "
              f"load {os.getloadavg()[0]:.2f}", file=log, flush=True)
        rows[n] = row
    return {
        "rows": rows,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "load_before": [round(x, 2) for x in load_before],
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "cpus": os.cpu_count(),
    }


def scale_targets(rows: dict[int, dict[str, Any]]) -> list[tuple[str, bool | None, str]]:
    """(target, met / missed / None if not measured, the figure) for ``--scale``."""
    out: list[tuple[str, bool | None, str]] = []
    big = rows.get(SCALE_TARGET_N)
    name = f"N = {SCALE_TARGET_N} starts, runs {SCALE_TARGET_TICKS:,} ticks and shuts down cleanly"
    if big is None or (big["ticks"] < SCALE_TARGET_TICKS and "run_error" not in big):
        out.append((name, None, "-" if big is None else f"only {big['ticks']} ticks asked"))
    elif "run_error" in big:
        out.append((name, False, big["run_error"]))
    else:
        out.append((name, bool(big.get("clean")),
                    "clean" if big.get("clean") else f"left alive: {big.get('left_alive')}"))
    done = {n: r for n, r in rows.items() if "ratio" in r}
    failed = [n for n, r in rows.items() if "error" in r]
    out.append((f"ticks/s >= {TARGET_RATIO} x floor at every N",
                None if not done and not failed else (not failed and all(r["ratio"] >= TARGET_RATIO for r in done.values())),
                ", ".join([f"{n}: {r['ratio']:.2f}" for n, r in done.items()] + [f"{n}: failed" for n in failed])))
    name = f"startup < {SCALE_TARGET_STARTUP_S:g} s at N = {SCALE_TARGET_N}"
    if big is None:
        out.append((name, None, "-"))
    elif big.get("startup_s") is None:
        out.append((name, False, "did not reach tick 0" if "run_error" in big else "-"))
    else:
        out.append((name, big["startup_s"] < SCALE_TARGET_STARTUP_S, f"{big['startup_s']:.2f} s"))
    return out


def print_scale_table(report: dict[str, Any]) -> None:
    rows = report["rows"]
    print(f"formation bench --scale, {report['date']}: {report['cpus']} CPUs, load average "
          f"{' '.join(map(str, report['load_before']))} before, {' '.join(map(str, report['load_after']))} after")
    print(f"{'N':>4} {'ticks':>6} {'floor ticks/s':>14} {'run ticks/s':>12} {'ratio':>6} {'startup s':>10} "
          f"{'total RSS MB':>13} {'CPU us/fol.-tick':>17} {'clean':>6}")
    for n, r in rows.items():
        def cell(key: str, width: int, fmt: str, r: dict[str, Any] = r) -> str:
            v = r.get(key)
            return f"{'-' if v is None else format(v, fmt):>{width}}"

        clean = "-" if "clean" not in r else ("yes" if r["clean"] else "NO")
        print(f"{n:>4} {r['ticks']:>6} {cell('floor_ticks_per_s', 14, '.1f')} {cell('ticks_per_s', 12, '.1f')} "
              f"{cell('ratio', 6, '.2f')} {cell('startup_s', 10, '.2f')} {cell('total_rss_mb', 13, '.1f')} "
              f"{cell('cpu_per_follower_tick_us', 17, '.0f')} {clean:>6}")
        if "error" in r:
            print(f"      N = {n} FAILED: {r['error']}")
    for name, met, figure in scale_targets(rows):
        status = "not measured" if met is None else ("met" if met else "MISSED")
        print(f"  target {name}: {figure} ({status})")


def plot_scale(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report["rows"]
    fl = [(n, r["floor_ticks_per_s"]) for n, r in rows.items() if r.get("floor_ticks_per_s")]
    rn = [(n, r["ticks_per_s"]) for n, r in rows.items() if r.get("ticks_per_s")]
    fig, ax = plt.subplots(figsize=(7, 5))
    if fl:
        ax.plot(*zip(*fl), "o-", label="floor (bare two-hop lockstep)")
        ax.plot([n for n, _ in fl], [TARGET_RATIO * v for _, v in fl], ":", color="grey",
                label=f"{TARGET_RATIO} x floor (target)")
    if rn:
        ax.plot(*zip(*rn), "s-", label="distributed run (grid formation)")
    for n, r in rows.items():
        if "error" in r:
            what = " and ".join(p for p in ("floor", "run") if f"{p}_error" in r)
            ax.axvline(n, color="red", alpha=0.4, label=f"N = {n}: {what} failed")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("followers N (one process each)")
    ax.set_ylabel("ticks/s")
    ax.set_title(f"formation bench --scale, {report['date']}, {report['cpus']} CPUs, "
                 f"load {report['load_before'][0]:g}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def cmd_scale(args: argparse.Namespace, extra: tuple[tuple[str, str], ...]) -> int:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print("formation bench --scale: matplotlib is needed for the plot: pip install 'formation[report]' "
              "(or matplotlib)", file=sys.stderr)
        return 2
    ns = parse_ns(args.n or SCALE_NS)
    png = Path(args.png or "bench-scale.png")
    report = bench_scale(ns, args.ticks, sys.stderr, extra, repeat=args.repeat)
    plot_scale(report, png)
    print_scale_table(report)
    print(f"plot: {png}")
    if args.json:
        rows = report["rows"]

        def per_n(key: str) -> dict[str, Any]:
            return {str(n): r.get(key) for n, r in rows.items()}

        line = {
            "scale": True,
            "n": ns,
            "repeat": args.repeat,
            "date": report["date"],
            "ticks": per_n("ticks"),
            "ticks_per_s": per_n("ticks_per_s"),
            "floor_ticks_per_s": per_n("floor_ticks_per_s"),
            "ratio": per_n("ratio"),
            "startup_s": per_n("startup_s"),
            "total_rss_mb": per_n("total_rss_mb"),
            "cpu_per_follower_tick_us": per_n("cpu_per_follower_tick_us"),
            "clean": per_n("clean"),
            "errors": {str(n): r["error"] for n, r in rows.items() if "error" in r},
            "total_rss_source": "sum of VmHWM (/proc/<pid>/status) of the world, leader and every follower, "
                                "sampled every 0.5 s and at the last tick",
            "cpu_source": "utime+stime (/proc/<pid>/stat) of every follower at its last reading (the last tick), "
                          "over its whole life (start-up included), / N / ticks",
            "load_avg_before": report["load_before"],
            "load_avg_after": report["load_after"],
            "cpus": report["cpus"],
            "png": str(png),
            "targets": {name: {"met": met, "figure": figure} for name, met, figure in scale_targets(rows)},
        }
        print(json.dumps(line, sort_keys=True))
    return 0


def bench(ns: list[int], ticks: int | None, repeat: int, log: Any, ladder: bool = False,
          extra: tuple[tuple[str, str], ...] = ()) -> dict[str, Any]:
    """Measure every N (floor, then the real run), ``repeat`` times; the best of each. With
    ``ladder``, also the floor with one message per agent, and with the followers' real work."""
    load_before = os.getloadavg()
    rows: dict[int, dict[str, Any]] = {}
    for n in ns:
        k = ticks or default_ticks(n)
        best: dict[str, Any] = {}
        for r in range(repeat):
            print(f"  N = {n}: floor ({k} ticks) ...", file=log, flush=True)
            floor = measure_floor(n, k, extra=extra)
            print(f"  N = {n}: run ({k} ticks) ...", file=log, flush=True)
            real = measure_run(n, k, extra)
            print(f"         floor {floor['floor_ticks_per_s']:.0f} ticks/s, run {real['ticks_per_s']:.0f} "
                  f"ticks/s, start-up {real['startup_s']:.2f} s, load {os.getloadavg()[0]:.2f}",
                  file=log, flush=True)
            steps = {}
            if ladder:
                for name, fanout, work in LADDER:
                    print(f"  N = {n}: floor with --fanout {fanout} --work {work} ...", file=log, flush=True)
                    step = measure_floor(n, k, fanout, work, extra)
                    steps[name] = step["floor_ticks_per_s"]
                    steps[name + "_cpu"] = step["floor_cpu_ms_per_tick"]
            if not best:
                best = {**floor, **real, "ladder": steps}
                continue
            for name, _, _ in LADDER if ladder else ():
                if steps[name] > best["ladder"][name]:
                    best["ladder"][name] = steps[name]
                    best["ladder"][name + "_cpu"] = steps[name + "_cpu"]
            if floor["floor_ticks_per_s"] > best["floor_ticks_per_s"]:
                best.update(floor)
            if real["ticks_per_s"] > best["ticks_per_s"]:
                best["ticks_per_s"] = real["ticks_per_s"]
                best["cpu_ms_per_tick"] = real["cpu_ms_per_tick"]
            best["startup_s"] = min(best["startup_s"], real["startup_s"])
            if real["agent_rss_mb"] is not None:
                best["agent_rss_mb"] = max(best["agent_rss_mb"] or 0.0, real["agent_rss_mb"])
        best["ratio"] = round(best["ticks_per_s"] / best["floor_ticks_per_s"], 3)
        rows[n] = best
    return {
        "rows": rows,
        "zenoh_set": [],
        "load_before": [round(x, 2) for x in load_before],
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "cpus": os.cpu_count(),
    }


def targets(rows: dict[int, dict[str, Any]]) -> list[tuple[str, bool | None, str]]:
    """(target, met or None if not measured, the figure)."""
    out: list[tuple[str, bool | None, str]] = []
    for n in (5, 50):
        row = rows.get(n)
        out.append((f"ticks/s >= {TARGET_RATIO} x floor at N = {n}",
                    None if row is None else row["ratio"] >= TARGET_RATIO,
                    "-" if row is None else f"{row['ratio']:.2f}"))
    row = rows.get(5)
    out.append((f"startup <= {TARGET_STARTUP_S:g} s at N = 5",
                None if row is None else row["startup_s"] <= TARGET_STARTUP_S,
                "-" if row is None else f"{row['startup_s']:.2f} s"))
    rss = [r["agent_rss_mb"] for r in rows.values() if r.get("agent_rss_mb") is not None]
    out.append((f"agent RSS <= {TARGET_RSS_MB:g} MB", None if not rss else max(rss) <= TARGET_RSS_MB,
                "-" if not rss else f"{max(rss):.1f} MB"))
    return out


def print_table(report: dict[str, Any]) -> None:
    rows = report["rows"]
    print(f"formation bench: {report['cpus']} CPUs, load average {' '.join(map(str, report['load_before']))} "
          f"before, {' '.join(map(str, report['load_after']))} after"
          + (f"; zenoh: {', '.join(report['zenoh_set'])}" if report.get("zenoh_set") else ""))
    print(f"{'N':>4} {'ticks':>6} {'floor ticks/s':>14} {'run ticks/s':>12} {'ratio':>6} "
          f"{'startup s':>10} {'agent RSS MB':>13}")
    for n, r in rows.items():
        rss = "-" if r["agent_rss_mb"] is None else f"{r['agent_rss_mb']:.1f}"
        print(f"{n:>4} {r['ticks']:>6} {r['floor_ticks_per_s']:>14.1f} {r['ticks_per_s']:>12.1f} "
              f"{r['ratio']:>6.2f} {r['startup_s']:>10.2f} {rss:>13}")
    for name, met, figure in targets(rows):
        status = "not measured" if met is None else ("met" if met else "MISSED")
        print(f"  target {name}: {figure} ({status})")
    if any(r.get("ladder") for r in rows.values()):
        print("ladder, ticks/s (one part of a real tick added back at a time):")
        print(f"{'N':>4} {'floor':>8} {'+fanout each':>13} {'+agents law':>12} {'real run':>9}")
        for n, r in rows.items():
            lad = r.get("ladder") or {}
            print(f"{n:>4} {r['floor_ticks_per_s']:>8.1f} {lad.get('fanout_each', float('nan')):>13.1f} "
                  f"{lad.get('fanout_each_law', float('nan')):>12.1f} {r['ticks_per_s']:>9.1f}")
    print("CPU ms per tick between ticks K/10 and 9K/10 "
          "(all threads of each process; wall = the tick period):")
    print(f"{'N':>4} {'':>6} {'wall':>7} {'world':>7} {'leader':>7} {'agents':>7} {'orch.':>7} "
          f"{'total':>7}  total/wall")
    for n, r in rows.items():
        lad = r.get("ladder") or {}
        for label, cpu in (("floor", r.get("floor_cpu_ms_per_tick")), ("each", lad.get("fanout_each_cpu")),
                           ("law", lad.get("fanout_each_law_cpu")), ("run", r.get("cpu_ms_per_tick"))):
            if not cpu:
                continue
            cells = " ".join(f"{cpu.get(k, 0.0):>7.3f}" if k in cpu else f"{'-':>7}"
                             for k in ("wall", "world", "leader", "agents", "orchestrator", "total"))
            print(f"{n:>4} {label:>6} {cells}  {cpu['total'] / cpu['wall']:.2f}")


def cmd_bench(args: argparse.Namespace) -> int:
    ns = parse_ns(args.n or "5,20,50")
    if args.ticks is not None and args.ticks < 1:
        raise UserError(f"--ticks {args.ticks}: must be >= 1")
    if args.repeat < 1:
        raise UserError(f"--repeat {args.repeat}: must be >= 1")
    from transport.net import parse_zenoh_sets

    extra = parse_zenoh_sets(args.zenoh_set)
    if args.scale:
        return cmd_scale(args, tuple(extra))
    if args.png is not None:
        raise UserError("--png goes with --scale")
    report = bench(ns, args.ticks, args.repeat, sys.stderr, ladder=args.ladder, extra=tuple(extra))
    report["zenoh_set"] = args.zenoh_set
    print_table(report)
    if args.json:
        rows = report["rows"]
        line = {
            "n": ns,
            "ticks": {str(n): r["ticks"] for n, r in rows.items()},
            "ticks_per_s": {str(n): r["ticks_per_s"] for n, r in rows.items()},
            "floor_ticks_per_s": {str(n): r["floor_ticks_per_s"] for n, r in rows.items()},
            "ratio": {str(n): r["ratio"] for n, r in rows.items()},
            "startup_s": {str(n): r["startup_s"] for n, r in rows.items()},
            "agent_rss_mb": {str(n): r["agent_rss_mb"] for n, r in rows.items()},
            "agent_rss_source": "VmHWM of /proc/<pid>/status, sampled every 0.2 s, max of up to 3 agents",
            "cpu_ms_per_tick": {str(n): r.get("cpu_ms_per_tick") for n, r in rows.items()},
            "floor_cpu_ms_per_tick": {str(n): r.get("floor_cpu_ms_per_tick") for n, r in rows.items()},
            "ladder": {str(n): r.get("ladder") for n, r in rows.items() if r.get("ladder")},
            "load_avg_before": report["load_before"],
            "load_avg_after": report["load_after"],
            "cpus": report["cpus"],
            "zenoh_set": report["zenoh_set"],
            "targets_met": {name: met for name, met, _ in targets(rows)},
        }
        print(json.dumps(line, sort_keys=True))
    return 0


# --------------------------------------------------------------------------------------------
# The cost of recording
# --------------------------------------------------------------------------------------------




def measure_recording_cost(scenarios: Sequence[Any] = ("paper-example-1",), ticks: int = 1000,
                           repeats: int = 3, modes: Sequence[str] = ("relay",),
                           work_dir: Path | None = None) -> list[dict[str, Any]]:
    """Ticks/s of the same run without and with recording, interleaved (plain, then each mode,
    ``repeats`` times), for ``formation bench`` and docs/logs.md.

    ``scenarios``: names, paths or Scenario objects (e.g. a generated larger N); each is cut to
    ``ticks`` ticks. ``modes``: "relay" (the default recorder: the world relays each tick's
    lockstep messages in one message) and/or "direct" (the recorder subscribes to every key).
    Returns one dict per scenario: n, ticks, and per mode ("plain" too) every ticks/s figure,
    their median and best; the overhead of each mode in percent of the plain median; the
    recorder's CPU seconds; messages recorded and lost. Figures drift between runs by tens of
    percent on a shared 2-core machine: compare only figures of one call.
    """
    import statistics
    import tempfile

    from contract.scenario import load_scenario
    from orchestrator.api import run
    from orchestrator.recording import RecordOptions

    out = []
    base = Path(tempfile.mkdtemp(prefix="formation-reccost-")) if work_dir is None else work_dir
    for item in scenarios:
        sc = load_scenario(item)
        sc = load_scenario(sc, [f"run.T={ticks * sc.run.dt!r}"])
        tps: dict[str, list[float]] = {"plain": [], **{m: [] for m in modes}}
        cpu: dict[str, list[float]] = {m: [] for m in modes}
        recorded: dict[str, Any] = {}
        for r in range(repeats):
            tps["plain"].append(run(sc).info["ticks_per_s"])
            for mode in modes:
                path = base / f"{sc.name}-{mode}-{r}" / "run.mcap"
                info = run(sc, record=RecordOptions(path=path, direct=mode == "direct")).info
                tps[mode].append(info["ticks_per_s"])
                cpu[mode].append(info.get("recorder_cpu_s"))
                recorded[mode] = {"messages_recorded": info.get("messages_recorded"),
                                  "messages_lost": info.get("messages_lost")}
        median = {m: statistics.median(v) for m, v in tps.items()}
        out.append({
            "scenario": sc.name, "n": sc.n, "ticks": sc.run.ticks, "ticks_per_s": tps,
            "median": median, "best": {m: max(v) for m, v in tps.items()},
            "overhead_pct": {m: round(100.0 * (median["plain"] - median[m]) / median["plain"], 1) for m in modes},
            "recorder_cpu_s": cpu, "recorded": recorded,
        })
    return out
