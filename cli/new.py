"""``formation new``: write a scenario TOML for a formation of any size (docs/scaling.md).

    formation new --n 50 --shape ring --topology k-nearest:3 --dim 2 --leader-links 1,2 > big.toml

The parser and the command; the scenario is built, checked and written as text by
``contract.scenario.generate`` (shapes, topologies and guarantees: its docstring).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from formation.contract.scenario.generate import (
    SHAPES,
    TOPOLOGIES,
    GenerateError,
    generate,
    parse_vector,
)


def add_parser(sub: argparse._SubParsersAction[Any]) -> None:  # (of cli.main._Parser)
    p = sub.add_parser(
        "new",
        help="write a scenario TOML for a formation of any size",
        description="Write a scenario for N followers in a ring, grid, sphere or wedge formation, "
        "with a ring, k-nearest, Delaunay or complete graph, the paper's Example 1 gains, and "
        "seeded initial positions; checks that the formation keeps pairs outside r_bar and links "
        "inside R_t (docs/scaling.md).",
    )
    p.add_argument("--n", type=int, required=True, help="number of followers")
    p.add_argument("--shape", choices=SHAPES, default="grid", help="formation shape (default grid)")
    p.add_argument(
        "--topology",
        default="k-nearest:3",
        metavar="|".join(TOPOLOGIES),
        help="follower graph (default k-nearest:3)",
    )
    p.add_argument("--dim", type=int, choices=(2, 3), default=2, help="dimension (default 2)")
    p.add_argument(
        "--leader-links",
        default="1",
        metavar="I,J,...",
        help="followers that hear the leader (default 1)",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the initial noise (and run.seed; default 0)"
    )
    p.add_argument(
        "--spacing",
        type=float,
        default=8.0,
        help="distance between adjacent followers in formation (default 8; must exceed r_bar = 6)",
    )
    p.add_argument(
        "--jitter",
        type=float,
        default=1.5,
        help="initial positions: offsets + noise uniform in a ball of this radius (default 1.5)",
    )
    p.add_argument(
        "--leader-v",
        default=None,
        metavar="VX,VY[,VZ]",
        help="the leader's constant velocity (default 1,0.5 or 1,0.5,0.25)",
    )
    p.add_argument(
        "--swap",
        action="store_true",
        help="start the pairs of a seeded matching of the graph in each other's slots, so that "
        "they must pass each other (a collision-avoidance stress test)",
    )
    p.add_argument("--T", type=float, default=60.0, help="run length, s (default 60)")
    p.add_argument("--dt", type=float, default=0.01, help="control period, s (default 0.01)")
    p.add_argument("--name", default=None, help="scenario name (default SHAPE-N[-3d])")
    p.add_argument(
        "-o", "--output", metavar="FILE", default=None, help="write here instead of stdout"
    )
    p.set_defaults(func=cmd_new)


def cmd_new(args: argparse.Namespace) -> int:
    leader_v = (
        None if args.leader_v is None else parse_vector(args.leader_v, args.dim, "--leader-v")
    )
    gen = generate(
        n=args.n,
        shape=args.shape,
        topology=args.topology,
        dim=args.dim,
        leader_links=args.leader_links,
        seed=args.seed,
        spacing=args.spacing,
        name=args.name,
        T=args.T,
        dt=args.dt,
        jitter=args.jitter,
        leader_v=leader_v,
        swap=args.swap,
        output=args.output,
    )
    for note in gen.notes:
        print(f"formation new: {note}", file=sys.stderr)
    if args.output:
        path = Path(args.output)
        try:
            path.write_text(gen.text, encoding="utf-8")
        except OSError as exc:
            raise GenerateError(f"-o {args.output}: cannot write: {exc}") from None
        print(
            f"formation new: wrote {path} ({args.n} followers, "
            f"{len(gen.raw['topology']['edges'])} edges)",
            file=sys.stderr,
        )
    else:
        sys.stdout.write(gen.text)
    return 0
