"""Speed benchmark of the in-process reference run (``formation simulate``); not a test.

Two figures:

* the wall time of the reference run of the shipped ``paper-example-1`` (6,000 ticks, 5
  followers; target under 2 s);
* the ticks per second of a generated 100-follower formation (target at least 100 ticks/s) in
  the scalar engine (and, for information, in the batch engine, ``--engine batch``): a
  10 x 10 grid of offsets spaced 8 apart (so nobody is within r_bar = 6 in formation), an edge
  between grid neighbours (8 < R_t = 32, so CP stays quiet in formation), the leader heard by
  follower 1, initial positions = offsets + seeded uniform noise of +-0.5.

    .venv/bin/python bench/bench_reference.py            # human-readable
    .venv/bin/python bench/bench_reference.py --json     # one JSON line
    .venv/bin/python bench/bench_reference.py --grid-ticks 500 --repeat 3

Each figure is the best of ``--repeat`` runs (the least disturbed by other load on the machine).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from formation.contract.scenario import Scenario, load_scenario, scenario_from_dict
from formation.contract.scenario.generate import grid_edges, grid_lattice
from formation.simulation.batch import run_batch
from formation.simulation.reference import simulate_reference

TARGET_EXAMPLE1_S = 2.0
TARGET_GRID_TICKS_PER_S = 100.0


def grid_scenario(
    side: int = 10, spacing: float = 8.0, ticks: int = 300, seed: int = 0
) -> dict[str, Any]:
    """A side x side grid formation behind an autonomous leader, as the dict a TOML file gives.

    The point lattice and its edges are ``contract.scenario.generate``'s (``grid_lattice``,
    ``grid_edges``), as ``formation bench``'s grid; what differs here is explicit: offsets
    tau = -spacing (col, row), initial noise uniform in +-0.5 per coordinate, the run table
    (no join timeout or loss deadline) and the control switches left at their defaults."""
    n = side * side
    rng = np.random.default_rng(seed)
    followers = []
    for col, row in grid_lattice(n, 2).tolist():
        tau = [-spacing * col, -spacing * row]
        p = [float(x) for x in np.array(tau) + rng.uniform(-0.5, 0.5, size=2)]
        followers.append({"p": p, "v": [0.0, 0.0], "tau": tau})
    edges = [list(e) for e in grid_edges(n, 2)]
    dt = 0.01
    return {
        "name": f"grid-{side}x{side}",
        "description": "benchmark: a generated grid formation",
        "dim": 2,
        "run": {"dt": dt, "T": ticks * dt, "seed": seed},
        "control": {"k1": -1.0, "k2": -0.3, "k3": 0.0, "eps1": 2.0, "eps2": 2.0},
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


def best_time(scenario: Scenario, repeat: int) -> tuple[float, float]:
    """(best wall s, best CPU s of this process) over ``repeat`` runs. On a loaded machine the
    CPU time is the steadier figure; the targets are on the wall time."""
    wall = cpu = float("inf")
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        simulate_reference(scenario)
        wall = min(wall, time.perf_counter() - w0)
        cpu = min(cpu, time.process_time() - c0)
    return wall, cpu


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="print the figures as one JSON line")
    parser.add_argument("--repeat", type=int, default=3, help="runs per figure; the best counts")
    parser.add_argument("--grid-side", type=int, default=10, help="the grid is side x side")
    parser.add_argument("--grid-ticks", type=int, default=300, help="ticks of the grid run")
    args = parser.parse_args(argv)

    ex1 = load_scenario("paper-example-1")
    ex1_s, ex1_cpu = best_time(ex1, args.repeat)
    grid = scenario_from_dict(grid_scenario(args.grid_side, ticks=args.grid_ticks), source="<grid>")
    grid_s, grid_cpu = best_time(grid, args.repeat)
    grid_rate = grid.run.ticks / grid_s
    # the batch engine (``formation simulate --engine batch``, the default from 20 followers)
    best = float("inf")
    for _ in range(args.repeat):
        w0 = time.perf_counter()
        run_batch(grid)
        best = min(best, time.perf_counter() - w0)
    batch_rate = grid.run.ticks / best

    out = {
        "example1_ticks": ex1.run.ticks,
        "example1_followers": ex1.n,
        "example1_wall_s": round(ex1_s, 4),
        "example1_cpu_s": round(ex1_cpu, 4),
        "example1_ticks_per_s": round(ex1.run.ticks / ex1_s, 1),
        "example1_target_s": TARGET_EXAMPLE1_S,
        "example1_ok": ex1_s < TARGET_EXAMPLE1_S,
        "grid_followers": grid.n,
        "grid_edges": len(grid.topology.edges),
        "grid_ticks": grid.run.ticks,
        "grid_wall_s": round(grid_s, 4),
        "grid_cpu_s": round(grid_cpu, 4),
        "grid_ticks_per_s": round(grid_rate, 1),
        "grid_target_ticks_per_s": TARGET_GRID_TICKS_PER_S,
        "grid_ok": grid_rate >= TARGET_GRID_TICKS_PER_S,
        "grid_fast_ticks_per_s": round(batch_rate, 1),
        "repeat": args.repeat,
        "load_average_1min": round(os.getloadavg()[0], 2),
        "python": platform.python_version(),
        "numpy": np.__version__,
    }
    if args.json:
        print(json.dumps(out, sort_keys=True))
    else:
        mark = {True: "ok", False: "MISSED"}
        print(
            f"paper-example-1  {ex1.run.ticks} ticks, {ex1.n} followers: {ex1_s:.3f} s wall, "
            f"{ex1_cpu:.3f} s CPU "
            f"({ex1.run.ticks / ex1_s:.0f} ticks/s; target < {TARGET_EXAMPLE1_S:g} s: "
            f"{mark[out['example1_ok']]})"
        )
        print(
            f"grid {args.grid_side}x{args.grid_side}      {grid.run.ticks} ticks, {grid.n} "
            f"followers, {len(grid.topology.edges)} edges: {grid_s:.3f} s wall, "
            f"{grid_cpu:.3f} s CPU ({grid_rate:.0f} ticks/s; "
            f"target >= {TARGET_GRID_TICKS_PER_S:g}: {mark[out['grid_ok']]})"
        )
        print(f"grid, batch engine (--engine batch): {batch_rate:.0f} ticks/s")
        print(
            f"best of {args.repeat}; python {out['python']}, numpy {out['numpy']}; "
            f"load average {os.getloadavg()[0]:.1f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
