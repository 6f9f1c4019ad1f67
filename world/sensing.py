"""What the world senses for the followers, and the radio's range model. Pure functions.

* Collision avoidance uses every agent within r_bar, graph neighbour or not (sensed, not sent).
* A graph link (i, j) carries nothing while d_ij >= R_out (docs/model.md, communication model).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def distance_matrix(p: Array) -> Array:
    """D[i, j] = ||p_j - p_i|| for a stack of positions (N, m); row/column index = id - 1."""
    rel = p[np.newaxis, :, :] - p[:, np.newaxis, :]
    return np.sqrt(squared_norms(rel))


def squared_norms(x: Array) -> Array:
    """sum(x * x, axis=-1), summed left to right over the last axis (x_1^2 + x_2^2 + x_3^2).

    The same bits as ``np.sum(x * x, axis=-1)`` (a reduction over a short last axis adds its
    items in order), computed a coordinate at a time: a reduction over an axis of 2 or 3 items
    is several times slower in numpy than two or three whole-array adds."""
    acc = x[..., 0] * x[..., 0]
    for c in range(1, x.shape[-1]):
        acc = acc + x[..., c] * x[..., c]
    return acc


def sensed_indices(dist: Array, i: int, r_bar: float) -> NDArray[np.intp]:
    """0-based indices j != i with D[i, j] <= r_bar, ascending (the order CA sums in)."""
    row = dist[i]
    idx = np.flatnonzero(row <= r_bar)
    return idx[idx != i]


def sense(p: Array, v: Array, dist: Array, i: int, r_bar: float) -> tuple[NDArray[np.intp], Array, Array]:
    """(indices, p_j - p_i, v_j - v_i) for the agents follower i (0-based) senses for CA."""
    idx = sensed_indices(dist, i, r_bar)
    return idx, p[idx] - p[i], v[idx] - v[i]


def range_up(dist: Array, edges: Sequence[tuple[int, int]], R_out: float) -> NDArray[np.bool_]:
    """Per edge (1-based ids, in the given order): True while d < R_out (the radio's range)."""
    if not edges:
        return np.zeros(0, dtype=bool)
    a = np.fromiter((e[0] - 1 for e in edges), dtype=np.intp, count=len(edges))
    b = np.fromiter((e[1] - 1 for e in edges), dtype=np.intp, count=len(edges))
    return dist[a, b] < R_out
