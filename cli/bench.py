"""The ``formation bench`` command: its parser, and the table and ``--json`` line of the bench
(``orchestrator.bench.measure``) or of ``--scale`` (``orchestrator.bench.scale``); the measuring
is ``orchestrator/bench/``'s, loaded only when the command runs (docs/benchmarks.md)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from formation.contract.errors import UserError
from formation.transport.options import ROLE_RUNTIMES, RUNTIME_ENV


def add_parser(sub: argparse._SubParsersAction[Any]) -> None:  # (of cli.main._Parser)
    p = sub.add_parser(
        "bench",
        help="measure ticks/s against the bare lockstep floor",
        description="Measure a run's ticks/s, start-up time and agent memory against the bare "
        "two-hop lockstep floor, for several N, in one go (see docs/benchmarks.md).",
    )
    p.add_argument(
        "--n",
        default=None,
        metavar="N,N,...",
        help="numbers of followers to measure (default 5,20,50; with --scale 5,10,20,50,100)",
    )
    p.add_argument(
        "--ticks",
        type=int,
        default=None,
        metavar="K",
        help="ticks per run, floor and real alike (default: max(300, 10000 // N))",
    )
    p.add_argument(
        "--repeat",
        type=int,
        default=1,
        metavar="R",
        help="measure each N this many times (floor and run in turn) and keep the best of each "
        "(default 1)",
    )
    p.add_argument(
        "--ladder",
        action="store_true",
        help="also measure the floor with one message per agent, and with the followers' "
        "real work (decode, law, encode): where a real tick's time goes",
    )
    p.add_argument(
        "--zenoh-set",
        action="append",
        default=[],
        metavar="KEY=JSON5",
        help="set a Zenoh config key in every session, floor and run alike (experiments), "
        "e.g. transport/shared_memory/enabled=false",
    )
    p.add_argument(
        "--scale",
        action="store_true",
        help="the scaling bench: N = 5,10,20,50,100 (1,000 ticks at N >= 100), total RSS and "
        "CPU per follower-tick of every run, the scale targets, and a PNG of ticks/s "
        "against N beside the floor (needs matplotlib)",
    )
    p.add_argument(
        "--png",
        default=None,
        metavar="PATH",
        help="with --scale: where to write the plot (default bench-scale.png)",
    )
    p.add_argument(
        "--soak",
        type=int,
        default=None,
        metavar="TICKS",
        help="the soak: one recorded run of TICKS ticks (the grid formation, N = --n, default "
        "5) and every process's RSS over time, its growth per 1,000 ticks and per hour",
    )
    p.add_argument(
        "--every",
        type=float,
        default=None,
        metavar="S",
        help="with --soak: sample every S seconds (default 5)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON line last")
    p.set_defaults(func=cmd_bench)


def parse_ns(text: str) -> list[int]:
    try:
        ns = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UserError(
            f"--n {text!r}: expected a comma-separated list of integers, e.g. 5,20,50"
        ) from None
    if not ns or any(n < 1 for n in ns):
        raise UserError(f"--n {text!r}: every N must be >= 1")
    return ns


def cmd_scale(args: argparse.Namespace, extra: tuple[tuple[str, str], ...]) -> int:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print(
            "formation bench --scale: matplotlib is needed for the plot: "
            "pip install 'formation[report]' (or matplotlib)",
            file=sys.stderr,
        )
        return 2
    from formation.orchestrator.bench.scale import (
        SCALE_NS,
        bench_scale,
        plot_scale,
        print_scale_table,
        scale_targets,
    )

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
            "neighbour_floor_ticks_per_s": per_n("neighbour_floor_ticks_per_s"),
            "ratio": per_n("ratio"),
            "neighbour_ratio": per_n("neighbour_ratio"),
            "startup_s": per_n("startup_s"),
            "total_rss_mb": per_n("total_rss_mb"),
            "cpu_per_follower_tick_us": per_n("cpu_per_follower_tick_us"),
            "clean": per_n("clean"),
            "errors": {str(n): r["error"] for n, r in rows.items() if "error" in r},
            "total_rss_source": "sum of VmHWM (/proc/<pid>/status) of the world, leader and every "
            "follower, sampled every 0.5 s and at the last tick",
            "cpu_source": "utime+stime (/proc/<pid>/stat) of every follower at its last reading "
            "(the last tick), over its whole life (start-up included), / N / ticks",
            "load_avg_before": report["load_before"],
            "load_avg_after": report["load_after"],
            "cpus": report["cpus"],
            "png": str(png),
            "targets": {
                name: {"met": met, "figure": figure} for name, met, figure in scale_targets(rows)
            },
        }
        print(json.dumps(line, sort_keys=True))
    return 0


def cmd_soak(args: argparse.Namespace) -> int:
    from formation.orchestrator.bench.soak import SOAK_EVERY_S, SOAK_N, print_soak_table, soak

    ns = parse_ns(args.n) if args.n else [SOAK_N]
    if len(ns) != 1:
        raise UserError(f"--n {args.n}: --soak runs one N")
    if args.soak < 1:
        raise UserError(f"--soak {args.soak}: must be >= 1 tick")
    every = SOAK_EVERY_S if args.every is None else args.every
    if not every > 0:
        raise UserError(f"--every {args.every:g}: must be > 0 seconds")
    for flag, given in (("--scale", args.scale), ("--ladder", args.ladder), ("--png", args.png)):
        if given:
            raise UserError(f"{flag} does not go with --soak")
    print(f"formation bench --soak: N = {ns[0]}, {args.soak} ticks, recorded ...", file=sys.stderr)
    report = soak(ns[0], args.soak, every, sys.stderr)
    print_soak_table(report)
    if args.json:
        print(json.dumps({"soak": True, **report}, sort_keys=True))
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    if args.soak is not None:
        return cmd_soak(args)
    if args.every is not None:
        raise UserError("--every goes with --soak")
    ns = parse_ns(args.n or "5,20,50")
    if args.ticks is not None and args.ticks < 1:
        raise UserError(f"--ticks {args.ticks}: must be >= 1")
    if args.repeat < 1:
        raise UserError(f"--repeat {args.repeat}: must be >= 1")
    from formation.transport.options import parse_zenoh_sets

    extra = parse_zenoh_sets(args.zenoh_set)
    if args.scale:
        return cmd_scale(args, tuple(extra))
    if args.png is not None:
        raise UserError("--png goes with --scale")
    from formation.orchestrator.bench.measure import bench, print_table, targets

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
            "neighbour_floor_ticks_per_s": {
                str(n): r["neighbour_floor_ticks_per_s"] for n, r in rows.items()
            },
            "ratio": {str(n): r["ratio"] for n, r in rows.items()},
            "neighbour_ratio": {str(n): r["neighbour_ratio"] for n, r in rows.items()},
            "startup_s": {str(n): r["startup_s"] for n, r in rows.items()},
            "recorded_ticks_per_s": {
                str(n): r["recorded_ticks_per_s"]
                for n, r in rows.items()
                if "recorded_ticks_per_s" in r
            },
            "recording_cost_pct": {
                str(n): r["recording_cost_pct"]
                for n, r in rows.items()
                if "recording_cost_pct" in r
            },
            "recording_cost_pct_each": {
                str(n): r["recording_cost_pct_each"]
                for n, r in rows.items()
                if "recording_cost_pct_each" in r
            },
            "agent_rss_mb": {str(n): r["agent_rss_mb"] for n, r in rows.items()},
            "agent_rss_source": "VmHWM of /proc/<pid>/status, sampled every 0.2 s, max of up to "
            "3 agents",
            "cpu_ms_per_tick": {str(n): r.get("cpu_ms_per_tick") for n, r in rows.items()},
            "floor_cpu_ms_per_tick": {
                str(n): r.get("floor_cpu_ms_per_tick") for n, r in rows.items()
            },
            "neighbour_floor_cpu_ms_per_tick": {
                str(n): r.get("neighbour_floor_cpu_ms_per_tick") for n, r in rows.items()
            },
            **{
                f"{name}switches_per_tick": {
                    str(n): r.get(f"{name}switches_per_tick") for n, r in rows.items()
                }
                for name in ("", "floor_", "neighbour_floor_")
            },
            "zenoh_runtime": os.environ.get(RUNTIME_ENV, ROLE_RUNTIMES),
            "ladder": {str(n): r.get("ladder") for n, r in rows.items() if r.get("ladder")},
            "load_avg_before": report["load_before"],
            "load_avg_after": report["load_after"],
            "cpus": report["cpus"],
            "zenoh_set": report["zenoh_set"],
            "targets_met": {name: met for name, met, _ in targets(rows)},
        }
        print(json.dumps(line, sort_keys=True))
    return 0
