"""The distances the world senses with, bit for bit the same everywhere. Pure functions.

Collision avoidance uses every agent within r_bar, graph neighbour or not (sensed, not sent:
``world.core.WorldCore``); the radio's range cut, d_ij >= R_out, is the link model's
(``world.links.LinkModel``).
"""

from __future__ import annotations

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
