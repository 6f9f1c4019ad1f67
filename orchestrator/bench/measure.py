"""``formation bench``'s measurements: the bare lockstep floor and a real run of the grid
formation at one N, the bench over several N (best of ``--repeat``), its targets and table, and
the cost of recording."""

from __future__ import annotations

import json
import os
import queue
import shutil
import statistics
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from formation.contract.keys import Keys
from formation.contract.scenario import Scenario
from formation.contract.scenario.generate import grid_edges, grid_lattice, grid_side
from formation.orchestrator.bench.procfs import CpuWindow, RssSampler, TotalSampler, alive

TARGET_RATIO = 0.75  # ticks/s >= 0.75 of the floor, at N = 5 and N = 50
TARGET_STARTUP_S = 3.0  # at N = 5
TARGET_RSS_MB = 80.0
TARGET_RECORDING_PCT = 10.0  # recording costs at most this much of ticks/s, at N = 5
# the N whose recorded run the bench measures right after the plain one, in every repeat: the
# cost is the median of those interleaved pairs (a single pair swings by tens of percent here)
RECORDING_AT = (5, 50)


def default_ticks(n: int) -> int:
    return max(300, 10000 // n)


# --------------------------------------------------------------------------------------------
# The generated formation
# --------------------------------------------------------------------------------------------


def grid_scenario_dict(
    n: int, ticks: int, dt: float = 0.01, spacing: float = 8.0, seed: int = 0
) -> dict[str, Any]:
    """N followers on a grid ``spacing`` apart behind the leader (follower 1 at the leader), the
    law of the paper's Example 1, the leader heard by follower 1.

    The points are ``contract.scenario.generate.grid_lattice``'s (ceil(sqrt(N)) columns) and the
    neighbour graph its edges (``grid_edges``: connected). What is this bench's own: the offsets
    tau = -spacing (col, row), rows running towards -y and follower 1 at the leader (``formation
    new --shape grid`` runs them towards +y and centres the grid), each follower starting within
    1 of its slot (seeded, uniform in +-1 per coordinate), and a long join timeout and loss
    deadline."""
    cols = grid_side(n, 2)
    rng = np.random.default_rng(seed)
    followers = []
    for c, r in grid_lattice(n, 2).tolist():
        tau = [-spacing * c, -spacing * r]
        jitter = rng.uniform(-1.0, 1.0, 2)
        followers.append(
            {
                "p": [tau[0] + float(jitter[0]), tau[1] + float(jitter[1])],
                "v": [0.0, 0.0],
                "tau": tau,
            }
        )
    edges = [list(e) for e in grid_edges(n, 2)]
    return {
        "name": f"bench-grid-{n}",
        "description": f"formation bench: {n} followers on a {cols}-column grid",
        "dim": 2,
        "run": {
            "dt": dt,
            "T": round(ticks * dt, 10),
            "seed": seed,
            "join_timeout_s": 120.0,
            "loss_deadline_s": 10.0,
        },
        "control": {
            "k1": -1.0,
            "k2": -0.3,
            "k3": 0.0,
            "eps1": 2.0,
            "eps2": 2.0,
            "ca": True,
            "cp": True,
            "chattering_free": True,
        },
        "field": {
            "r": 1.0,
            "r_out": 5.0,
            "r_bar": 6.0,
            "R_t": 32.0,
            "R_in": 35.0,
            "R_out": 39.0,
            "delta_ca": 200.0,
            "delta_conn": 200.0,
            "mu": 0.1,
        },
        "topology": {"edges": edges, "leader_links": [1]},
        "leader": {"p": [0.0, 0.0], "v": [1.0, 0.5], "input": {"kind": "zero"}},
        "followers": followers,
    }


# --------------------------------------------------------------------------------------------
# Measuring
# --------------------------------------------------------------------------------------------


def measure_recorded_run(n: int, ticks: int, extra: tuple[tuple[str, str], ...] = ()) -> float:
    """The ticks/s of the same grid run as :func:`measure_run`, recorded (the default recorder,
    into a temporary directory, removed after); it must record every message."""
    from formation.contract.scenario import scenario_from_dict
    from formation.orchestrator.api import run
    from formation.orchestrator.recording import RecordOptions
    from formation.transport.options import ZenohOptions

    scenario = scenario_from_dict(grid_scenario_dict(n, ticks), source="<formation bench>")
    out = Path(tempfile.mkdtemp(prefix="formation-bench-rec-"))
    try:
        result = run(
            scenario, record=RecordOptions(path=out / "run.mcap"), zenoh=ZenohOptions(extra=extra)
        )
    finally:
        shutil.rmtree(out, ignore_errors=True)
    if not result.info.get("recording_complete") or result.info.get("messages_lost"):
        raise RuntimeError(
            f"the bench's recorded run at N = {n} lost messages: {result.info.get('lost_by_key')}"
        )
    return float(result.info["ticks_per_s"])


def measure_run(
    n: int, ticks: int, extra: tuple[tuple[str, str], ...] = (), totals: bool = False
) -> dict[str, Any]:
    """One distributed run of the grid formation: ticks/s, start-up, agent peak RSS (MiB).
    With ``totals``, also the sum of every process's peak RSS, the followers' CPU time over the
    whole run per follower-tick, and whether every process had exited once the run returned."""
    from formation.contract.scenario import scenario_from_dict
    from formation.orchestrator.api import run
    from formation.transport.options import ZenohOptions

    scenario = scenario_from_dict(grid_scenario_dict(n, ticks), source="<formation bench>")
    samplers: list[RssSampler] = []
    windows: list[CpuWindow] = []
    total: list[TotalSampler] = []
    started: list[list[int]] = []

    def on_started(pids: list[int], keys: Keys) -> None:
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
        elif total:  # every progress report (10 a second): a short run is read near its end
            total[0].sample_cpu()

    try:
        result = run(
            scenario, on_started=on_started, progress=progress, zenoh=ZenohOptions(extra=extra)
        )
    finally:
        rss = samplers[0].stop() if samplers else None
        if total:
            total[0].stop()
    if result.info["messages_dropped"]:
        raise RuntimeError(
            f"the bench run at N = {n} dropped messages: {result.info['messages_dropped_by_cause']}"
        )
    more: dict[str, Any] = {}
    if totals and total and started:
        t, pids = total[0], started[0]
        agents = pids[2:]
        cpu = sum(t.cpu_s.get(pid, 0.0) for pid in agents)
        deadline = time.monotonic() + 5.0
        while (left := [pid for pid in pids if alive(pid)]) and time.monotonic() < deadline:
            time.sleep(0.1)
        more = {
            "total_rss_mb": round(sum(t.peak_kb.values()) / 1024.0, 1) if t.peak_kb else None,
            "total_rss_processes": len(t.peak_kb),
            "cpu_per_follower_tick_us": round(cpu / n / scenario.run.ticks * 1e6, 1)
            if cpu
            else None,
            "left_alive": left,
            "clean": not left,
        }
    return {
        **more,
        "ticks": scenario.run.ticks,
        "ticks_per_s": result.info["ticks_per_s"],
        "startup_s": result.info["startup_s"],
        "agent_rss_mb": None if rss is None else round(rss, 1),
        "cpu_ms_per_tick": windows[0].per_tick() if windows else None,
        "switches_per_tick": windows[0].switches_per_tick() if windows else None,
    }


def measure_floor(
    n: int,
    ticks: int,
    fanout: str = "one",
    work: str = "none",
    extra: tuple[tuple[str, str], ...] = (),
    timeout_s: float = 300.0,
    neighbours: bool = False,
) -> dict[str, Any]:
    """The bare lockstep with N answering processes: ticks/s of the floor world's loop.
    ``fanout``/``work`` add back parts of a real tick (``orchestrator/bench/floor.py``). With
    ``neighbours``, the neighbour floor: each agent also hears its neighbours of the bench's grid
    formation over the links a run would make (``orchestrator.network.neighbour_links``) and
    answers tick k once their messages of tick k - 1 are in (keys ``neighbour_floor_...``)."""
    import msgpack

    from formation.orchestrator.distributed import make_run_id
    from formation.orchestrator.launch import Launcher
    from formation.transport.options import ZenohOptions
    from formation.transport.ports import free_tcp_port, listen_endpoint
    from formation.transport.session import declare_subscriber, open_session

    run_id = make_run_id(f"floor-{n}")
    # The run's star (orchestrator/network.py): gossip off; the floor world listens on its own
    # endpoint; every agent connects to the world and to the bench's (the orchestrator's) endpoint.
    endpoint = listen_endpoint(free_tcp_port())
    while (world_ep := listen_endpoint(free_tcp_port())) == endpoint:
        pass
    tmp = Path(tempfile.mkdtemp(prefix=f"formation-{run_id}-"))
    events: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
    launcher = Launcher(tmp / "logs", on_exit=lambda c, code: events.put(("exit", (c.name, code))))
    ok = False
    try:
        launcher.prepare()  # the fork server imports while the bench opens its session
        # The bench's own session plays the orchestrator's part.
        with open_session(ZenohOptions(listen=(endpoint,), extra=extra, gossip=False)) as session:
            sub = declare_subscriber(
                session,
                f"floor/{run_id}/progress",
                lambda smp: events.put(("progress", smp.payload.to_bytes())),
            )
            common = [
                "--run",
                run_id,
                "--join-timeout",
                "120",
                "--n",
                str(n),
                "--fanout",
                fanout,
                "--work",
                work,
                *ZenohOptions(extra=extra, gossip=False).as_args(),
            ]
            world = launcher.spawn(
                "orchestrator.bench.floor",
                [
                    "world",
                    "--ticks",
                    str(ticks),
                    "--connect",
                    endpoint,
                    "--listen",
                    world_ep,
                    *common,
                ],
            )
            links = _neighbour_args(n, endpoint) if neighbours else {}
            for i in range(1, n + 1):
                launcher.spawn(
                    "orchestrator.bench.floor",
                    [
                        "agent",
                        "--id",
                        str(i),
                        "--connect",
                        endpoint,
                        "--connect",
                        world_ep,
                        *links.get(i, []),
                        *common,
                    ],
                    fid=i,
                )
            pids = launcher.pids()
            roles = {pids[0]: "world", os.getpid(): "orchestrator"}
            roles.update({pid: "agents" for pid in pids[1:]})
            window = CpuWindow(roles, ticks)
            end = time.monotonic() + timeout_s
            while True:
                try:
                    kind, value = events.get(timeout=max(end - time.monotonic(), 0.001))
                except queue.Empty:
                    raise RuntimeError(
                        f"the floor at N = {n} did not finish within {timeout_s:g} s"
                    ) from None
                if kind == "progress":
                    window.mark(msgpack.unpackb(value)["k"])
                    continue
                name, code = value
                if name == "orchestrator.bench.floor":
                    break
                if code != 0:
                    child = next(c for c in launcher.children if c.name == name)
                    raise RuntimeError(
                        f"floor {name} exited with {code}: {' | '.join(child.last_lines(3))}"
                    )
            if code != 0:
                raise RuntimeError(
                    f"the floor world exited with {code}: {' | '.join(world.last_lines(3))}"
                )
            lines = [ln for ln in world.last_lines(20) if ln.startswith("{")]
            result = json.loads(lines[-1])
            del sub
        ok = True
        name = "neighbour_floor" if neighbours else "floor"
        return {
            "ticks": ticks,
            f"{name}_ticks_per_s": round(result["ticks_per_s"], 2),
            f"{name}_cpu_ms_per_tick": window.per_tick(),
            f"{name}_switches_per_tick": window.switches_per_tick(),
        }
    finally:
        launcher.stop_all()
        if ok:
            shutil.rmtree(tmp, ignore_errors=True)


def _neighbour_args(n: int, hub: str) -> dict[int, list[str]]:
    """Per floor agent: --neighbours (its graph neighbours in the bench's grid) and the endpoints
    a run would hand it for them (the lower id listens, the other connects to it)."""
    from formation.orchestrator.network import neighbour_links
    from formation.orchestrator.placement import Placement

    edges = grid_edges(n, 2)
    listens, connects = neighbour_links(edges, Placement(), hub, False, set())
    out: dict[int, list[str]] = {}
    for i in range(1, n + 1):
        nbrs = sorted({b for a, b in edges if a == i} | {a for a, b in edges if b == i})
        args = ["--neighbours", ",".join(map(str, nbrs))] if nbrs else []
        if i in listens:
            args += ["--listen", listens[i]]
        for ep in connects.get(i, ()):
            args += ["--connect", ep]
        out[i] = args
    return out


LADDER = (("fanout_each", "each", "none"), ("fanout_each_law", "each", "law"))


def bench(
    ns: list[int],
    ticks: int | None,
    repeat: int,
    log: TextIO,
    ladder: bool = False,
    extra: tuple[tuple[str, str], ...] = (),
) -> dict[str, Any]:
    """Measure every N (floor, then the real run), ``repeat`` times; the best of each. With
    ``ladder``, also the floor with one message per agent, and with the followers' real work."""
    load_before = os.getloadavg()
    rows: dict[int, dict[str, Any]] = {}
    for n in ns:
        k = ticks or default_ticks(n)
        best: dict[str, Any] = {}
        costs: list[float] = []  # the recording's cost in each repeat (interleaved pairs), %
        for _ in range(repeat):
            print(f"  N = {n}: floor ({k} ticks) ...", file=log, flush=True)
            floor = measure_floor(n, k, extra=extra)
            print(f"  N = {n}: neighbour floor ({k} ticks) ...", file=log, flush=True)
            floor.update(measure_floor(n, k, extra=extra, neighbours=True))
            print(f"  N = {n}: run ({k} ticks) ...", file=log, flush=True)
            real = measure_run(n, k, extra)
            if n in RECORDING_AT:  # the same run recorded, right after the plain one
                print(f"  N = {n}: run, recorded ({k} ticks) ...", file=log, flush=True)
                real["recorded_ticks_per_s"] = measure_recorded_run(n, k, extra)
                costs.append(100.0 * (1.0 - real["recorded_ticks_per_s"] / real["ticks_per_s"]))
            print(
                f"         floor {floor['floor_ticks_per_s']:.0f} ticks/s, neighbour floor "
                f"{floor['neighbour_floor_ticks_per_s']:.0f}, run {real['ticks_per_s']:.0f} "
                f"ticks/s, start-up {real['startup_s']:.2f} s, load {os.getloadavg()[0]:.2f}",
                file=log,
                flush=True,
            )
            steps = {}
            if ladder:
                for name, fanout, work in LADDER:
                    print(
                        f"  N = {n}: floor with --fanout {fanout} --work {work} ...",
                        file=log,
                        flush=True,
                    )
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
            for name in ("floor", "neighbour_floor"):
                if floor[f"{name}_ticks_per_s"] > best[f"{name}_ticks_per_s"]:
                    best[f"{name}_ticks_per_s"] = floor[f"{name}_ticks_per_s"]
                    best[f"{name}_cpu_ms_per_tick"] = floor[f"{name}_cpu_ms_per_tick"]
                    best[f"{name}_switches_per_tick"] = floor[f"{name}_switches_per_tick"]
            if real.get("recorded_ticks_per_s", 0.0) > best.get("recorded_ticks_per_s", 0.0):
                best["recorded_ticks_per_s"] = real["recorded_ticks_per_s"]
            if real["ticks_per_s"] > best["ticks_per_s"]:
                best["ticks_per_s"] = real["ticks_per_s"]
                best["cpu_ms_per_tick"] = real["cpu_ms_per_tick"]
                best["switches_per_tick"] = real["switches_per_tick"]
            best["startup_s"] = min(best["startup_s"], real["startup_s"])
            if real["agent_rss_mb"] is not None:
                best["agent_rss_mb"] = max(best["agent_rss_mb"] or 0.0, real["agent_rss_mb"])
        best["ratio"] = round(best["ticks_per_s"] / best["floor_ticks_per_s"], 3)
        best["neighbour_ratio"] = round(
            best["ticks_per_s"] / best["neighbour_floor_ticks_per_s"], 3
        )
        if costs:  # the median of the interleaved pairs' costs
            best["recording_cost_pct"] = round(statistics.median(costs), 1)
            best["recording_cost_pct_each"] = [round(c, 1) for c in costs]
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
        out.append(
            (
                f"ticks/s >= {TARGET_RATIO} x neighbour floor at N = {n}",
                None if row is None else row["neighbour_ratio"] >= TARGET_RATIO,
                "-" if row is None else f"{row['neighbour_ratio']:.2f}",
            )
        )
    row = rows.get(5)
    out.append(
        (
            f"startup <= {TARGET_STARTUP_S:g} s at N = 5",
            None if row is None else row["startup_s"] <= TARGET_STARTUP_S,
            "-" if row is None else f"{row['startup_s']:.2f} s",
        )
    )
    for n in RECORDING_AT:
        row = rows.get(n) or {}
        cost = row.get("recording_cost_pct")
        out.append(
            (
                f"recording costs <= {TARGET_RECORDING_PCT:g} % of ticks/s at N = {n} "
                "(median of the repeats)",
                None if cost is None else cost <= TARGET_RECORDING_PCT,
                "-"
                if cost is None
                else f"{cost:.1f} % (each repeat: {row['recording_cost_pct_each']})",
            )
        )
    rss = [r["agent_rss_mb"] for r in rows.values() if r.get("agent_rss_mb") is not None]
    out.append(
        (
            f"agent RSS <= {TARGET_RSS_MB:g} MB",
            None if not rss else max(rss) <= TARGET_RSS_MB,
            "-" if not rss else f"{max(rss):.1f} MB",
        )
    )
    return out


def print_table(report: dict[str, Any]) -> None:
    rows = report["rows"]
    print(
        f"formation bench: {report['cpus']} CPUs, load average "
        f"{' '.join(map(str, report['load_before']))} before, "
        f"{' '.join(map(str, report['load_after']))} after"
        + (f"; zenoh: {', '.join(report['zenoh_set'])}" if report.get("zenoh_set") else "")
    )
    print(
        f"{'N':>4} {'ticks':>6} {'floor ticks/s':>14} {'nbr floor':>10} {'run ticks/s':>12} "
        f"{'ratio':>6} {'nbr ratio':>10} {'startup s':>10} {'agent RSS MB':>13}"
    )
    for n, r in rows.items():
        rss = "-" if r["agent_rss_mb"] is None else f"{r['agent_rss_mb']:.1f}"
        print(
            f"{n:>4} {r['ticks']:>6} {r['floor_ticks_per_s']:>14.1f} "
            f"{r['neighbour_floor_ticks_per_s']:>10.1f} {r['ticks_per_s']:>12.1f} "
            f"{r['ratio']:>6.2f} {r['neighbour_ratio']:>10.2f} {r['startup_s']:>10.2f} {rss:>13}"
        )
    for name, met, figure in targets(rows):
        status = "not measured" if met is None else ("met" if met else "MISSED")
        print(f"  target {name}: {figure} ({status})")
    if any(r.get("ladder") for r in rows.values()):
        print("ladder, ticks/s (one part of a real tick added back at a time):")
        print(f"{'N':>4} {'floor':>8} {'+fanout each':>13} {'+agents law':>12} {'real run':>9}")
        for n, r in rows.items():
            lad = r.get("ladder") or {}
            print(
                f"{n:>4} {r['floor_ticks_per_s']:>8.1f} "
                f"{lad.get('fanout_each', float('nan')):>13.1f} "
                f"{lad.get('fanout_each_law', float('nan')):>12.1f} {r['ticks_per_s']:>9.1f}"
            )
    print(
        "CPU ms per tick between ticks K/10 and 9K/10 "
        "(all threads of each process; wall = the tick period):"
    )
    print(
        f"{'N':>4} {'':>6} {'wall':>7} {'world':>7} {'leader':>7} {'agents':>7} {'orch.':>7} "
        f"{'total':>7}  total/wall"
    )
    for n, r in rows.items():
        lad = r.get("ladder") or {}
        for label, cpu in (
            ("floor", r.get("floor_cpu_ms_per_tick")),
            ("nbr", r.get("neighbour_floor_cpu_ms_per_tick")),
            ("each", lad.get("fanout_each_cpu")),
            ("law", lad.get("fanout_each_law_cpu")),
            ("run", r.get("cpu_ms_per_tick")),
        ):
            if not cpu:
                continue
            cells = " ".join(
                f"{cpu.get(k, 0.0):>7.3f}" if k in cpu else f"{'-':>7}"
                for k in ("wall", "world", "leader", "agents", "orchestrator", "total")
            )
            print(f"{n:>4} {label:>6} {cells}  {cpu['total'] / cpu['wall']:.2f}")
    print("Context switches per tick, voluntary / involuntary (all threads of each role):")
    print(f"{'N':>4} {'':>6} {'world':>13} {'leader':>13} {'agents':>13} {'orch.':>13}")
    for n, r in rows.items():
        for label, sw in (
            ("floor", r.get("floor_switches_per_tick")),
            ("nbr", r.get("neighbour_floor_switches_per_tick")),
            ("run", r.get("switches_per_tick")),
        ):
            if not sw:
                continue
            cells = " ".join(
                f"{sw[k]['voluntary']:>6.1f}/{sw[k]['involuntary']:<6.1f}"
                if k in sw
                else f"{'-':>13}"
                for k in ("world", "leader", "agents", "orchestrator")
            )
            print(f"{n:>4} {label:>6} {cells}")


# --------------------------------------------------------------------------------------------
# The cost of recording
# --------------------------------------------------------------------------------------------


def measure_recording_cost(
    scenarios: Sequence[str | Path | Scenario] = ("paper-example-1",),
    ticks: int = 1000,
    repeats: int = 3,
    modes: Sequence[str] = ("relay",),
    work_dir: Path | None = None,
) -> list[dict[str, Any]]:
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

    from formation.contract.scenario import load_scenario
    from formation.orchestrator.api import run
    from formation.orchestrator.recording import RecordOptions

    out = []
    base = Path(tempfile.mkdtemp(prefix="formation-reccost-")) if work_dir is None else work_dir
    for item in scenarios:
        sc = load_scenario(item)
        sc = load_scenario(sc, [f"run.T={ticks * sc.run.dt!r}"])
        tps: dict[str, list[float]] = {"plain": [], **{m: [] for m in modes}}
        cpu: dict[str, list[float | None]] = {m: [] for m in modes}  # None: not reported
        recorded: dict[str, Any] = {}
        for r in range(repeats):
            tps["plain"].append(run(sc).info["ticks_per_s"])
            for mode in modes:
                path = base / f"{sc.name}-{mode}-{r}" / "run.mcap"
                info = run(sc, record=RecordOptions(path=path, direct=mode == "direct")).info
                tps[mode].append(info["ticks_per_s"])
                cpu[mode].append(info.get("recorder_cpu_s"))
                recorded[mode] = {
                    "messages_recorded": info.get("messages_recorded"),
                    "messages_lost": info.get("messages_lost"),
                }
        median = {m: statistics.median(v) for m, v in tps.items()}
        out.append(
            {
                "scenario": sc.name,
                "n": sc.n,
                "ticks": sc.run.ticks,
                "ticks_per_s": tps,
                "median": median,
                "best": {m: max(v) for m, v in tps.items()},
                "overhead_pct": {
                    m: round(100.0 * (median["plain"] - median[m]) / median["plain"], 1)
                    for m in modes
                },
                "recorder_cpu_s": cpu,
                "recorded": recorded,
            }
        )
    return out
