"""``formation bench``: the lockstep floor against the real thing (filled in by the benchmark work)."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("bench", help="measure ticks/s against the bare lockstep floor")
    p.add_argument("--json", action="store_true", help="print one JSON line last")
    p.set_defaults(func=cmd_bench)


def cmd_bench(args: argparse.Namespace) -> int:
    raise NotImplementedError("formation bench is being written")
