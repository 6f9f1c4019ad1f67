"""Recounts of result fields from their definitions (docs/results.md), in plain Python: no numpy
on the counting path, no code of the package. The tests compare the rows with these."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def components(n: int, up_edges: Sequence[tuple[int, int]]) -> int:
    """The number of connected components of n followers (1-based) over the given edges, by a
    union-find with path halving."""
    parent = list(range(n + 1))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    count = n
    for a, b in up_edges:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
            count -= 1
    return count


def connectivity(
    link_state: Sequence[Sequence[int]], edges: Sequence[tuple[int, int]], n: int, dt: float
) -> dict[str, dict[str, Any]]:
    """docs/results.md, "connectivity": per view (``range``: state 1; ``any``: any state but 0),
    tick by tick, a union-find over the edges up in that view; the runs of each edge's down ticks
    walked one by one."""
    out = {}
    for view, is_down in (("range", lambda s: s == 1), ("any", lambda s: s != 0)):
        apart = 0
        ever = [False] * len(edges)
        run = [0] * len(edges)
        longest = [(0, 0)] * len(
            edges
        )  # per edge: (its longest run, the tick its earliest such run starts)
        for k, row in enumerate(link_state):
            up = [edges[e] for e, s in enumerate(row) if not is_down(s)]
            if n > 1 and components(n, up) > 1:
                apart += 1
            for e, s in enumerate(row):
                if is_down(s):
                    ever[e] = True
                    run[e] += 1
                    if run[e] > longest[e][0]:
                        longest[e] = (run[e], k - run[e] + 1)
                else:
                    run[e] = 0
        # the edge with the longest run; the first in the topology's order among equal ones
        e = None
        for i, (length, _) in enumerate(longest):
            if length > 0 and (e is None or length > longest[e][0]):
                e = i
        length, first = longest[e] if e is not None else (0, None)
        out[view] = {
            "disconnected_ticks": apart,
            "disconnected_s": round(apart * dt, 9),
            "edges_ever_down": sum(ever),
            "longest_down_ticks": length,
            "longest_down_s": round(length * dt, 9),
            "longest_down_edge": None if e is None else list(edges[e]),
            "longest_down_from_tick": first,
        }
    return out
