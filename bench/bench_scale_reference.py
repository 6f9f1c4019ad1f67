"""Speed of the in-process reference at scale: the scalar engine vs the batch engine; not a test.

For each N (default 100 and 1,000) a 3-D formation is generated (``formation new --n N --shape
sphere --topology k-nearest:4 --dim 3``: spacing 8, seeded initial noise of radius 1.5, autonomous
leader at [1, 0.5, 0.25]) and run by

* the scalar engine, ``simulation.reference.run_reference`` (WorldCore, LeaderCore, one
  AgentCore per follower: what ``formation simulate --engine scalar`` runs), and
* the batch engine, ``simulation.batch.run_batch`` (what ``formation simulate --engine batch``
  runs; it is bit-equal, tests/test_batch_engine.py).

The JSON keys keep their names: ``per_follower`` is the scalar engine, ``fast`` the batch one
(and ``fast_metrics_s`` the metrics of its run), as in the figures of docs/scaling.md.

The figure is the loop's rate, ticks/s, from the first to the last tick (the set-up, which for
the per-follower path is O(N^2), is reported apart), in wall time and in this process's CPU
time: on a loaded machine the CPU figure is the steadier one; the target (>= 100 ticks/s at
N = 1,000) is on the wall time. Each figure is the best of ``--repeat`` runs.

    .venv/bin/python bench/bench_scale_reference.py
    .venv/bin/python bench/bench_scale_reference.py --json
    .venv/bin/python bench/bench_scale_reference.py --n 100,1000,3000 --batch-ticks 300 --repeat 3
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from formation.analysis.metrics import compute_metrics
from formation.contract.scenario import Scenario, scenario_from_dict
from formation.contract.scenario.generate import generate
from formation.simulation.batch import run_batch
from formation.simulation.reference import ReferenceOutcome, run_reference

TARGET_N = 1000
TARGET_TICKS_PER_S = 100.0


def scenario(n: int, ticks: int) -> Scenario:
    gen = generate(
        n,
        shape="sphere",
        topology="k-nearest:4",
        dim=3,
        seed=0,
        spacing=8.0,
        jitter=1.5,
        T=ticks * 0.01,
        dt=0.01,
    )
    return scenario_from_dict(gen.raw, source=f"<bench sphere {n}>")


class Clock:
    """A progress callback: wall and CPU time at the first and the last tick."""

    def __init__(self) -> None:
        self.first: tuple[float, float] | None = None
        self.last: tuple[float, float] | None = None
        self.ticks = 0

    def __call__(self, k: int, ticks: int) -> None:
        now = (time.perf_counter(), time.process_time())
        if self.first is None:
            self.first = now
            self.first_k = k
        self.last = now
        self.ticks = k - self.first_k

    def rates(self) -> tuple[float, float]:
        assert self.first is not None and self.last is not None and self.ticks > 0
        return self.ticks / (self.last[0] - self.first[0]), self.ticks / (
            self.last[1] - self.first[1]
        )


def measure(run: Callable[..., ReferenceOutcome], sc: Scenario, repeat: int) -> dict[str, Any]:
    best_wall = best_cpu = 0.0
    setup = float("inf")
    for _ in range(repeat):
        clock = Clock()
        start = time.perf_counter()
        out = run(sc, progress=clock)
        wall, cpu = clock.rates()
        assert clock.first is not None
        setup = min(setup, clock.first[0] - start)  # set-up and the first tick
        best_wall, best_cpu = max(best_wall, wall), max(best_cpu, cpu)
    return {
        "ticks": sc.run.ticks,
        "ticks_per_s": round(best_wall, 1),
        "cpu_ticks_per_s": round(best_cpu, 1),
        "setup_s": round(setup, 3),
        "_outcome": out,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="print the figures as one JSON line")
    parser.add_argument("--n", default="100,1000", help="numbers of followers (default 100,1000)")
    parser.add_argument(
        "--batch-ticks",
        "--fast-ticks",
        dest="batch_ticks",
        type=int,
        default=500,
        help="ticks of each batch-engine run (default 500; --fast-ticks is the old name)",
    )
    parser.add_argument(
        "--ref-ticks",
        type=int,
        default=None,
        help="ticks of each per-follower run (default max(3, 3000 // N))",
    )
    parser.add_argument(
        "--repeat", type=int, default=2, help="runs per figure; the best counts (default 2)"
    )
    args = parser.parse_args(argv)
    ns = [int(x) for x in args.n.split(",") if x.strip()]

    load_before = os.getloadavg()
    rows = []
    for n in ns:
        ref_ticks = args.ref_ticks or max(3, 3000 // n)
        ref = measure(run_reference, scenario(n, ref_ticks), args.repeat)
        sc_batch = scenario(n, args.batch_ticks)
        batch = measure(run_batch, sc_batch, args.repeat)
        outcome = batch.pop("_outcome")
        ref.pop("_outcome")
        m0 = time.perf_counter()
        compute_metrics(outcome.trajectory, sc_batch, outcome.events)  # by cells above 64 followers
        metrics_s = time.perf_counter() - m0
        rows.append(
            {
                "n": n,
                "dim": 3,
                "edges": len(sc_batch.topology.edges),
                "per_follower": ref,
                "fast": batch,
                "speedup_cpu": round(batch["cpu_ticks_per_s"] / ref["cpu_ticks_per_s"], 1),
                "fast_metrics_s": round(metrics_s, 3),
            }
        )
    load_after = os.getloadavg()
    target = next((r for r in rows if r["n"] == TARGET_N), None)
    out = {
        "rows": rows,
        "target": {
            "n": TARGET_N,
            "ticks_per_s": TARGET_TICKS_PER_S,
            "ok": None if target is None else target["fast"]["ticks_per_s"] >= TARGET_TICKS_PER_S,
        },
        "repeat": args.repeat,
        "load_average_1min": [round(load_before[0], 2), round(load_after[0], 2)],
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
    }
    if args.json:
        print(json.dumps(out, sort_keys=True))
        return 0
    print(
        f"{'N':>6} {'edges':>6}  {'path':<13} {'ticks':>6} {'ticks/s wall':>13} "
        f"{'ticks/s CPU':>12} {'set-up s':>9}"
    )
    for r in rows:
        for path in ("per_follower", "fast"):
            x = r[path]
            print(
                f"{r['n']:>6} {r['edges']:>6}  {path.replace('_', '-'):<13} {x['ticks']:>6} "
                f"{x['ticks_per_s']:>13.1f} {x['cpu_ticks_per_s']:>12.1f} {x['setup_s']:>9.3f}"
            )
        print(
            f"{'':>6} {'':>6}  fast/per-follower (CPU) x{r['speedup_cpu']}; fast metrics "
            f"{r['fast_metrics_s']:.3f} s"
        )
    if target is not None:
        mark = "ok" if out["target"]["ok"] else "MISSED"
        print(f"target: >= {TARGET_TICKS_PER_S:g} ticks/s at N = {TARGET_N} (wall): {mark}")
    print(
        f"best of {args.repeat}; {out['cpus']} CPUs; load average {load_before[0]:.1f} -> "
        f"{load_after[0]:.1f}; python {out['python']}, numpy {out['numpy']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
