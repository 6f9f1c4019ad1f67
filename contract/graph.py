"""The follower graph: which followers the edges reach."""

from __future__ import annotations

from collections.abc import Sequence


def unreached(n: int, edges: Sequence[tuple[int, int]]) -> list[int]:
    """Followers (1-based, ascending) not reachable from follower 1 over the undirected
    ``edges`` (1-based pairs); empty when the graph of followers 1..n is connected."""
    adjacency: list[list[int]] = [[] for _ in range(n + 1)]
    for a, b in edges:
        adjacency[a].append(b)
        adjacency[b].append(a)
    seen = {1}
    stack = [1]
    while stack:
        for j in adjacency[stack.pop()]:
            if j not in seen:
                seen.add(j)
                stack.append(j)
    return [i for i in range(1, n + 1) if i not in seen]
