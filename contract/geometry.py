"""Geometry every layer shares, the one home of each formula: squared norms, distance matrices,
the lengths of pairs and of graph edges, all pairs within a radius (by a uniform grid of cells),
the closest pair. Pure functions.

Two formulas compute a distance, with the same bits (``tests/test_nodes.py``): the distance
matrix adds the squared coordinates one at a time (``squared_norms``, the world's sensing),
every other function sums them with ``np.sum(rel * rel, axis=-1)`` (the reference's formula).
Each caller keeps the one it had."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
Ints = NDArray[np.intp]

_CELL_MARGIN = (
    1e-6  # cells a little larger than the radius: a pair within it is never 2 cells apart
)


def squared_norms(x: Array) -> Array:
    """sum(x * x, axis=-1), summed left to right over the last axis (x_1^2 + x_2^2 + x_3^2).

    The same bits as ``np.sum(x * x, axis=-1)`` (a reduction over a short last axis adds its
    items in order), computed a coordinate at a time: a reduction over an axis of 2 or 3 items
    is several times slower in numpy than two or three whole-array adds."""
    acc = x[..., 0] * x[..., 0]
    for c in range(1, x.shape[-1]):
        acc = acc + x[..., c] * x[..., c]
    return acc


def distance_matrix(p: Array) -> Array:
    """D[..., i, j] = ||p_j - p_i|| for positions (N, m), or a stack of them (..., N, m) (a
    trajectory's ticks); row/column index = id - 1. The world senses with it."""
    rel = p[..., np.newaxis, :, :] - p[..., :, np.newaxis, :]
    return np.sqrt(squared_norms(rel))


def pair_lengths(p: Array, a: Ints, b: Ints) -> Array:
    """||p_b - p_a|| for the pairs of points (a[q], b[q]) (0-based indices into the points axis
    of ``p`` (..., M, m)), as ``sqrt(sum((p_b - p_a)^2))`` (the reference's formula)."""
    rel = p[..., b, :] - p[..., a, :]
    return np.sqrt(np.sum(rel * rel, axis=-1))


def edge_lengths(p: Array, edges: Sequence[tuple[int, int]]) -> Array:
    """The length of each graph edge (a, b) (1-based follower ids, in the order given) at
    positions (..., N, m): ``pair_lengths`` of the edges' ends; (..., 0) without edges."""
    e = np.array(edges, dtype=np.intp).reshape(-1, 2) - 1
    return pair_lengths(p, e[:, 0], e[:, 1])


def _offsets(dim: int) -> NDArray[np.int64]:
    grids = np.meshgrid(*([np.array([-1, 0, 1])] * dim), indexing="ij")
    return np.stack([g.ravel() for g in grids], axis=1).astype(np.int64)


_OFFSETS = {2: _offsets(2), 3: _offsets(3)}


def close_pairs(
    p: Array, radius: float, group: NDArray[np.int64] | None = None
) -> tuple[Ints, Ints, Array]:
    """All pairs (i < j) with ||p_j - p_i|| <= radius, as (i, j, d), d computed as
    ``sqrt(sum((p_j - p_i)^2))`` (the reference's formula). ``p`` is (M, m); with ``group`` (M,)
    only pairs within the same group count (used to search many ticks at once)."""
    m_pts, dim = p.shape
    empty = (np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp), np.zeros(0))
    if m_pts < 2:
        return empty
    h = radius * (1.0 + _CELL_MARGIN)
    cell = np.floor(p / h).astype(np.int64)
    cell -= cell.min(axis=0)
    if (
        float(np.prod((cell.max(axis=0) + 3).astype(np.float64)))
        * (1.0 if group is None else group.max() + 1.0)
        > 2.0**50
    ):
        # A very spread-out swarm: number the cell columns in use (with their neighbours) per
        # axis instead, so that the keys fit; c - 1, c, c + 1 keep consecutive ranks.
        for c in range(dim):
            used = np.unique(np.concatenate([cell[:, c] - 1, cell[:, c], cell[:, c] + 1]))
            cell[:, c] = np.searchsorted(used, cell[:, c]) + 1
    extent = cell.max(axis=0) + 3  # room for the -1..+1 offsets without wrapping
    cell += 1
    strides = np.ones(dim + 1, dtype=np.int64)
    for c in range(dim):
        strides[c + 1] = strides[c] * extent[c]
    key = cell @ strides[:dim]
    cells = int(strides[dim])
    if group is not None:
        key = key + group.astype(np.int64) * strides[dim]
        cells *= int(group.max()) + 1
    order = np.argsort(key, kind="stable")
    offs = _OFFSETS[dim] @ strides[:dim]
    # Half of the 3^m neighbour cells (and the cell itself, keeping j > i): each pair once.
    offs = offs[offs >= 0]
    queries = (key[:, np.newaxis] + offs[np.newaxis, :]).ravel()
    if cells <= max(1 << 20, 16 * m_pts):  # a dense table of the cells: a lookup per query
        count = np.bincount(key, minlength=cells + int(offs.max()) + 1)
        lo = (np.cumsum(count) - count)[queries]
        cnt = count[queries]
    else:  # a sparse, spread-out swarm: binary search in the sorted keys
        skey = key[order]
        lo = np.searchsorted(skey, queries, side="left")
        cnt = np.searchsorted(skey, queries, side="right") - lo
    total = int(cnt.sum())
    if total == 0:
        return empty
    owner = np.repeat(np.repeat(np.arange(m_pts), offs.shape[0]), cnt)
    first = np.repeat(lo, cnt)
    within = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    other = order[first + within]
    same_cell = np.repeat(np.tile(offs == 0, m_pts), cnt)
    keep = np.where(same_cell, other > owner, True)
    a = np.minimum(owner[keep], other[keep])
    b = np.maximum(owner[keep], other[keep])
    d = pair_lengths(p, a, b)
    near = d <= radius
    return a[near], b[near], d[near]


def closest_pair(p: Array, chunk: int = 512) -> tuple[float, int, int]:
    """The closest pair of points ``p`` (M, m) over all pairs: (distance, i, j), 0-based, i < j,
    the first in (i, j) order among equals; (inf, 0, 0) for fewer than two points. Distances
    by the reference's formula, ``sqrt(sum((p_j - p_i)^2))``, in row chunks (memory
    O(chunk M))."""
    n = p.shape[0]
    best = (math.inf, 0, 0)
    for start in range(0, n, chunk):
        block = p[start : start + chunk]
        rel = p[np.newaxis, :, :] - block[:, np.newaxis, :]
        d = np.sqrt(np.sum(rel * rel, axis=-1))
        rows = np.arange(block.shape[0])[:, np.newaxis] + start
        d = np.where(np.arange(n)[np.newaxis, :] > rows, d, np.inf)  # keep j > i only
        flat = int(np.argmin(d))
        r, c = divmod(flat, n)
        if d[r, c] < best[0]:
            best = (float(d[r, c]), start + r, c)
    return best
