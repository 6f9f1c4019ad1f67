"""Scenario generation: a scenario for a formation of any size, built and checked here, pure (no
files, no flags: ``formation new``, its command, is ``cli/new.py``).

    formation new --n 50 --shape ring --topology k-nearest:3 --dim 2 --leader-links 1,2 > big.toml

Shapes (formation offsets tau_p, constant, centred on the leader):

* ``ring``: N points on a circle, adjacent ones ``--spacing`` apart (3-D: flat, at z = 0);
* ``grid``: a square lattice, row by row (3-D: a cubic lattice, layer by layer), ``--spacing``
  apart;
* ``sphere``: a Fibonacci sphere (3-D only), scaled so that the closest pair is ``--spacing``
  apart;
* ``wedge``: a V (follower 1 at the apex ahead, then the arms trailing behind, alternately left
  and right), ``--spacing`` apart along each arm, the arms at +-30 degrees from the direction of
  travel (3-D: flat, at z = 0).

Topologies (undirected, over the offsets):

* ``ring``: 1-2, 2-3, ..., N-1;
* ``k-nearest:K``: each follower linked to its K nearest in the formation (ties by id), symmetrised;
* ``delaunay``: the edges of the Delaunay triangulation of the offsets (2-D: Bowyer-Watson, no
  scipy needed; 3-D: falls back to ``k-nearest:6``, with a message on stderr and in the file's
  header: scipy is not a dependency, and the Delaunay tetrahedralisation of points on a sphere
  spans its interior anyway);
* ``complete``: every pair.

Guarantees, checked (a request that cannot meet them fails with exit code 2 and one line saying
which pair breaks which bound):

* in the desired formation every pair is farther apart than r_bar (so collision avoidance is
  quiet in formation) and every neighbour pair is closer than R_t (so connectivity preservation
  is quiet in formation);
* the graph is connected and ``--leader-links`` names followers that exist;
* the initial positions (offsets plus seeded noise, uniform in a ball of radius ``--jitter``)
  keep every pair at least 2 r + 1 apart and every neighbour link shorter than R_t;
* the text passes ``contract.scenario`` validation (it is parsed and validated before it is
  written) and every float is written with ``repr``, so it reads back to the same bits; the text
  is ``contract.scenario.dump``'s, the one TOML writer (the edges ``EDGES_PER_LINE`` a line).

The gains and radii are the paper's Example 1 (k1 = -1, k2 = -0.3, k3 = 0, r = 1, r_out = 5,
r_bar = 6, R_t = 32, R_in = 35, R_out = 39, delta 200, mu 0.1, eps 2); the leader is autonomous
(u0 = 0) and moves at a constant ``--leader-v`` (default [1, 0.5] or [1, 0.5, 0.25]). See
``docs/scaling.md``.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation.contract.errors import UserError
from formation.contract.geometry import closest_pair, edge_lengths
from formation.contract.graph import unreached
from formation.contract.scenario.dump import dump_scenario, fmt_value

Array = NDArray[np.float64]

SHAPES = ("ring", "grid", "sphere", "wedge")
TOPOLOGIES = ("ring", "k-nearest:K", "delaunay", "complete")

# The paper's Example 1 (docs/model.md, "The paper's two simulations, as read").
CONTROL = {
    "k1": -1.0,
    "k2": -0.3,
    "k3": 0.0,
    "eps1": 2.0,
    "eps2": 2.0,
    "ca": True,
    "cp": True,
    "chattering_free": True,
}
FIELD = {
    "r": 1.0,
    "r_out": 5.0,
    "r_bar": 6.0,
    "R_t": 32.0,
    "R_in": 35.0,
    "R_out": 39.0,
    "delta_ca": 200.0,
    "delta_conn": 200.0,
    "mu": 0.1,
}
INITIAL_MARGIN = 1.0  # initial pairs at least 2 r + this apart
DELAUNAY_3D_FALLBACK_K = 6
WEDGE_HALF_ANGLE = math.radians(30.0)
EDGES_PER_LINE = 8  # the edges' rows in the written file


class GenerateError(UserError):
    """A request ``formation new`` cannot satisfy (exit code 2)."""


@dataclass
class Generated:
    """A generated scenario: its TOML text, the dict it parses to and the notes of its header."""

    text: str
    raw: dict[str, Any]
    command: str
    notes: list[str] = field(default_factory=list)
    topology_used: str = ""


# --------------------------------------------------------------------------------------------
# Shapes
# --------------------------------------------------------------------------------------------


def shape_offsets(shape: str, n: int, dim: int, spacing: float) -> Array:
    """Formation offsets (n, dim), centred on the origin (the leader)."""
    if shape == "ring":
        pts = _ring(n, spacing)
    elif shape == "grid":
        pts = _grid(n, dim, spacing)
    elif shape == "sphere":
        if dim != 3:
            raise GenerateError(
                "--shape sphere needs --dim 3 (for a filled 2-D formation use --shape grid)"
            )
        pts = _sphere(n, spacing)
    elif shape == "wedge":
        pts = _wedge(n, spacing)
    else:
        raise GenerateError(f"--shape {shape!r}: expected one of {', '.join(SHAPES)}")
    if pts.shape[1] < dim:
        pts = np.concatenate([pts, np.zeros((n, dim - pts.shape[1]))], axis=1)
    if shape in ("grid", "wedge"):
        pts = pts - pts.mean(axis=0)
    pts = np.where(np.abs(pts) < 1e-12 * max(spacing, 1.0), 0.0, pts)  # clean -0.0 and 1e-15s
    return pts + 0.0


def _cos(x: NDArray[np.floating[Any]]) -> Array:
    """cos of each element with libm's ``math.cos``, as the law computes: numpy's vectorised
    kernels differ by an ulp between CPU extensions (AVX2, AVX-512), libm's do not
    (docs/model.md, "The same numbers on every machine")."""
    return np.array([math.cos(float(a)) for a in x], dtype=np.float64)


def _sin(x: NDArray[np.floating[Any]]) -> Array:
    """sin of each element with libm's ``math.sin`` (as :func:`_cos`)."""
    return np.array([math.sin(float(a)) for a in x], dtype=np.float64)


def _ring(n: int, spacing: float) -> Array:
    if n == 1:
        return np.zeros((1, 2))
    radius = spacing / (2.0 * math.sin(math.pi / n)) if n > 2 else spacing / 2.0
    ang = 2.0 * math.pi * np.arange(n) / n
    return np.stack([radius * _cos(ang), radius * _sin(ang)], axis=1)


def grid_side(n: int, dim: int) -> int:
    """The side of the smallest side^dim lattice that holds n points (2-D: ceil(sqrt(n)))."""
    side = math.ceil(round(n ** (1.0 / dim), 9))
    while side**dim < n:
        side += 1
    return side


def grid_lattice(n: int, dim: int) -> NDArray[np.intp]:
    """The first n points of that lattice, row by row (x fastest, then y, then z), as integer
    coordinates (n, dim): the one point lattice of every grid formation (``--shape grid`` here,
    ``formation bench``'s, ``bench/bench_reference.py``'s), which differ in what they build on
    it (signs of the axes, centring, edges, initial noise)."""
    side = grid_side(n, dim)
    idx = np.arange(n)
    cols = [idx % side, (idx // side) % side]
    if dim == 3:
        cols.append(idx // (side * side))
    return np.stack(cols, axis=1)


def grid_edges(n: int, dim: int) -> list[tuple[int, int]]:
    """The lattice's edges over its first n points: per point, in id order, its lower neighbour
    along x, then along y (then z), as 1-based (lower id, id) pairs."""
    side = grid_side(n, dim)
    cells = grid_lattice(n, dim)
    strides = [side**a for a in range(dim)]
    return [(i + 1 - strides[a], i + 1) for i in range(n) for a in range(dim) if cells[i, a] > 0]


def _grid(n: int, dim: int, spacing: float) -> Array:
    cells = grid_lattice(n, dim)
    # x decreases along a row (behind the leader, which travels towards +x), y across rows.
    cols = [-spacing * cells[:, 0], spacing * cells[:, 1]] + (
        [spacing * cells[:, 2]] if dim == 3 else []
    )
    return np.stack(cols, axis=1).astype(np.float64)


def _sphere(n: int, spacing: float) -> Array:
    if n == 1:
        return np.zeros((1, 3))
    golden = math.pi * (3.0 - math.sqrt(5.0))
    k = np.arange(n)
    z = 1.0 - 2.0 * (k + 0.5) / n
    rho = np.sqrt(1.0 - z * z)
    theta = golden * k
    unit = np.stack([rho * _cos(theta), rho * _sin(theta), z], axis=1)
    dmin, _, _ = closest_pair(unit)
    return unit * (spacing / dmin)


def _wedge(n: int, spacing: float) -> Array:
    pts = [(0.0, 0.0)]
    for i in range(1, n):
        k = (i + 1) // 2  # position along the arm
        side = 1.0 if i % 2 else -1.0  # alternately left and right
        pts.append(
            (
                -spacing * k * math.cos(WEDGE_HALF_ANGLE),
                side * spacing * k * math.sin(WEDGE_HALF_ANGLE),
            )
        )
    return np.array(pts, dtype=np.float64)


# --------------------------------------------------------------------------------------------
# Topologies
# --------------------------------------------------------------------------------------------


def parse_topology(text: str) -> tuple[str, int]:
    """('ring' | 'k-nearest' | 'delaunay' | 'complete', K)."""
    if text in ("ring", "delaunay", "complete"):
        return text, 0
    if text.startswith(("k-nearest:", "knn:")):
        value = text.split(":", 1)[1]
        if not value.isdigit() or int(value) < 1:
            raise GenerateError(
                f"--topology {text!r}: K must be a positive integer, e.g. k-nearest:3"
            )
        return "k-nearest", int(value)
    raise GenerateError(
        f"--topology {text!r}: expected one of ring, k-nearest:K, delaunay, complete"
    )


def topology_edges(
    kind: str, k: int, offsets: Array, notes: list[str]
) -> tuple[list[tuple[int, int]], str]:
    """Edges (1-based, (low, high), sorted) and the name of the topology actually built."""
    n = offsets.shape[0]
    if kind == "ring":
        if n == 1:
            return [], "ring"
        pairs = {(min(i, i % n + 1), max(i, i % n + 1)) for i in range(1, n + 1)}
        return sorted(pairs), "ring"
    if kind == "complete":
        return [(i, j) for i in range(1, n + 1) for j in range(i + 1, n + 1)], "complete"
    if kind == "k-nearest":
        return knn_edges(offsets, k), f"k-nearest:{k}"
    if offsets.shape[1] == 2:
        return delaunay_edges_2d(offsets), "delaunay"
    notes.append(
        "delaunay in 3-D is not built in (scipy is not a dependency): used "
        f"k-nearest:{DELAUNAY_3D_FALLBACK_K} instead"
    )
    return knn_edges(offsets, DELAUNAY_3D_FALLBACK_K), f"k-nearest:{DELAUNAY_3D_FALLBACK_K}"


def knn_edges(p: Array, k: int, chunk: int = 512) -> list[tuple[int, int]]:
    """Each follower to its k nearest (ties: lower id first), symmetrised."""
    n = p.shape[0]
    k = min(k, n - 1)
    out: set[tuple[int, int]] = set()
    if k <= 0:
        return []
    for start in range(0, n, chunk):
        block = p[start : start + chunk]
        rel = p[np.newaxis, :, :] - block[:, np.newaxis, :]
        d = np.sqrt(np.sum(rel * rel, axis=-1))
        rows = np.arange(block.shape[0])
        d[rows, rows + start] = np.inf
        order = np.argsort(d, axis=1, kind="stable")[:, :k]
        for r, js in enumerate(order):
            i = start + r
            for j in js:
                out.add((min(i, int(j)) + 1, max(i, int(j)) + 1))
    return sorted(out)


def delaunay_edges_2d(points: Array) -> list[tuple[int, int]]:
    """Edges of the Delaunay triangulation of 2-D points (Bowyer-Watson), 1-based, sorted.

    The points are nudged by a tiny seeded perturbation (1e-7 of their spread) first, so that
    lattices (four points on a circle) are not degenerate; a far super-triangle encloses them.
    """
    n = points.shape[0]
    if n < 2:
        return []
    if n == 2:
        return [(1, 2)]
    spread = float(np.max(np.ptp(points, axis=0))) or 1.0
    rng = np.random.default_rng(12345)
    pts = points + rng.uniform(-1e-7, 1e-7, points.shape) * spread
    centre = pts.mean(axis=0)
    big = 100.0 * spread
    sup = np.array(
        [
            centre + big * np.array([0.0, 3.0]),
            centre + big * np.array([-3.0, -2.0]),
            centre + big * np.array([3.0, -2.0]),
        ]
    )
    allp = np.concatenate([pts, sup])
    cap = 2 * n + 8
    tri = np.zeros((cap * 2, 3), dtype=np.intp)
    cc = np.zeros((cap * 2, 2))
    r2 = np.zeros(cap * 2)
    alive = np.zeros(cap * 2, dtype=bool)
    count = 0

    def add(a: int, b: int, c: int) -> None:
        nonlocal tri, cc, r2, alive, count
        if count == tri.shape[0]:
            grow = tri.shape[0]
            tri = np.concatenate([tri, np.zeros((grow, 3), dtype=np.intp)])
            cc = np.concatenate([cc, np.zeros((grow, 2))])
            r2 = np.concatenate([r2, np.zeros(grow)])
            alive = np.concatenate([alive, np.zeros(grow, dtype=bool)])
        (ax, ay), (bx, by), (cx, cy) = allp[a], allp[b], allp[c]
        dd = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
        a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
        ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / dd
        uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / dd
        tri[count] = (a, b, c)
        cc[count] = (ux, uy)
        r2[count] = (ax - ux) ** 2 + (ay - uy) ** 2
        alive[count] = True
        count += 1

    add(n, n + 1, n + 2)
    for i in np.lexsort((pts[:, 1], pts[:, 0])):  # insert in x order: a compact cavity each time
        x = allp[i]
        live = np.flatnonzero(alive[:count])
        rel = cc[live] - x
        bad = live[np.sum(rel * rel, axis=1) < r2[live]]
        boundary: dict[tuple[int, int], int] = {}
        for t in bad:
            a, b, c = (int(v) for v in tri[t])
            for e in ((a, b), (b, c), (c, a)):
                key = (min(e), max(e))
                boundary[key] = boundary.get(key, 0) + 1
        alive[bad] = False
        for (a, b), seen in boundary.items():
            if seen == 1:
                add(a, b, int(i))
    edges: set[tuple[int, int]] = set()
    for t in np.flatnonzero(alive[:count]):
        a, b, c = (int(v) for v in tri[t])
        if max(a, b, c) >= n:
            continue  # a triangle on the super-triangle
        # A sliver over collinear points (a lattice's boundary) exists only because of the nudge:
        # the Delaunay triangulation of the real points has no such triangle.
        (ax, ay), (bx, by), (cx, cy) = points[a], points[b], points[c]
        area2 = abs((bx - ax) * (cy - ay) - (by - ay) * (cx - ax))
        longest = max(
            np.sum((points[a] - points[b]) ** 2),
            np.sum((points[b] - points[c]) ** 2),
            np.sum((points[c] - points[a]) ** 2),
        )
        if area2 <= 1e-9 * longest:
            continue
        for u, w in ((a, b), (b, c), (c, a)):
            edges.add((min(u, w) + 1, max(u, w) + 1))
    return sorted(edges)


# --------------------------------------------------------------------------------------------
# Initial positions
# --------------------------------------------------------------------------------------------


def swap_slots(
    n: int, edges: Sequence[tuple[int, int]], rng: np.random.Generator
) -> tuple[NDArray[np.intp], int]:
    """A seeded maximal matching of the graph: each matched pair starts in each other's slot.
    Returns (slot each follower starts in, 0-based; number of swapped pairs)."""
    slot = np.arange(n)
    taken = np.zeros(n, dtype=bool)
    pairs = 0
    for e in rng.permutation(len(edges)):
        a, b = edges[int(e)][0] - 1, edges[int(e)][1] - 1
        if not taken[a] and not taken[b]:
            taken[a] = taken[b] = True
            slot[a], slot[b] = b, a
            pairs += 1
    return slot, pairs


def initial_positions(
    offsets: Array,
    leader_p: Array,
    edges: Sequence[tuple[int, int]],
    jitter: float,
    rng: np.random.Generator,
    min_gap: float,
    max_link: float,
    start_slot: NDArray[np.intp] | None = None,
) -> Array:
    """Offsets (of ``start_slot``, default their own) + leader position + seeded noise uniform in
    a ball of radius ``jitter``; a follower too close to another (< min_gap) or with a link
    >= max_link gets a new draw (up to 200 rounds)."""
    n, dim = offsets.shape

    def ball(count: int) -> Array:
        direction = rng.standard_normal((count, dim))
        norm = np.sqrt(np.sum(direction * direction, axis=1, keepdims=True))
        norm[norm == 0.0] = 1.0
        # libm's pow, element by element: numpy's vectorised power differs by an ulp between
        # CPU extensions (AVX2, AVX-512), as its sin and cos do (``_cos``)
        u = rng.uniform(0.0, 1.0, count)
        radius = jitter * np.array([[math.pow(float(x), 1.0 / dim)] for x in u], dtype=np.float64)
        return direction / norm * radius

    base = offsets[start_slot] + leader_p if start_slot is not None else offsets + leader_p
    p = base + ball(n)
    for _ in range(200):
        bad = _violators(p, edges, min_gap, max_link)
        if not bad:
            return p
        idx = np.array(sorted(bad), dtype=np.intp)
        p[idx] = base[idx] + ball(len(idx))
    lengths = edge_lengths(p, edges)
    if len(lengths) and lengths.max() >= max_link:
        e = int(np.argmax(lengths))
        why = (
            f"the link {edges[e][0]}-{edges[e][1]} would start {lengths[e]:.4g} long, not under "
            f"R_t = {max_link:g}"
            + (
                "; --swap moves followers one link away from their slots: use a denser --topology"
                if start_slot is not None
                else ""
            )
        )
    else:
        why = (
            f"some pair would start closer than {min_gap:g} (2 r + {INITIAL_MARGIN:g}); use a "
            "smaller --jitter"
        )
    raise GenerateError(f"could not place the initial positions (--jitter {jitter:g}): {why}")


def _violators(
    p: Array, edges: Sequence[tuple[int, int]], min_gap: float, max_link: float, chunk: int = 512
) -> set[int]:
    n = p.shape[0]
    bad: set[int] = set()
    for start in range(0, n, chunk):
        block = p[start : start + chunk]
        rel = p[np.newaxis, :, :] - block[:, np.newaxis, :]
        d = np.sqrt(np.sum(rel * rel, axis=-1))
        rows = np.arange(block.shape[0])
        d[rows, rows + start] = np.inf
        for r, c in zip(*np.nonzero(d < min_gap), strict=False):
            bad.add(int(max(start + r, c)))  # redraw the higher id of the pair
    if edges:
        lengths = edge_lengths(p, edges)
        for (_, b), length in zip(edges, lengths, strict=False):
            if length >= max_link:
                bad.add(b - 1)
    return bad


# --------------------------------------------------------------------------------------------
# The whole scenario
# --------------------------------------------------------------------------------------------


def parse_ids(text: str, n: int, flag: str = "--leader-links") -> list[int]:
    try:
        ids = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise GenerateError(
            f"{flag} {text!r}: expected follower ids separated by commas, e.g. 1,2"
        ) from None
    if not ids:
        raise GenerateError(f"{flag} {text!r}: at least one follower must hear the leader")
    for i in ids:
        if not 1 <= i <= n:
            raise GenerateError(
                f"{flag} {text!r}: follower {i} does not exist (followers are 1..{n})"
            )
    if len(set(ids)) != len(ids):
        raise GenerateError(f"{flag} {text!r}: a follower is listed twice")
    return sorted(ids)


def parse_vector(text: str, dim: int, flag: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        raise GenerateError(
            f"{flag} {text!r}: expected {dim} numbers separated by commas"
        ) from None
    if len(vals) != dim or not all(math.isfinite(x) for x in vals):
        raise GenerateError(
            f"{flag} {text!r}: expected {dim} finite numbers separated by commas (--dim {dim})"
        )
    return vals


def default_leader_v(dim: int) -> list[float]:
    return [1.0, 0.5] if dim == 2 else [1.0, 0.5, 0.25]


def generate(
    n: int,
    shape: str = "grid",
    topology: str = "k-nearest:3",
    dim: int = 2,
    leader_links: Sequence[int] | str = (1,),
    seed: int = 0,
    spacing: float = 8.0,
    name: str | None = None,
    T: float = 60.0,
    dt: float = 0.01,
    jitter: float = 1.5,
    leader_v: Sequence[float] | None = None,
    swap: bool = False,
    output: str | None = None,
) -> Generated:
    """Build, check and validate a scenario; raises :class:`GenerateError` (exit 2) if it cannot.
    ``output`` only goes into the header's command line (``-o FILE``)."""
    if n < 1:
        raise GenerateError(f"--n {n}: need at least one follower")
    if dim not in (2, 3):
        raise GenerateError(f"--dim {dim}: must be 2 or 3")
    if shape not in SHAPES:
        raise GenerateError(f"--shape {shape!r}: expected one of {', '.join(SHAPES)}")
    if not (math.isfinite(spacing) and spacing > 0):
        raise GenerateError(f"--spacing {spacing!r}: must be a positive number")
    if not (math.isfinite(jitter) and jitter >= 0):
        raise GenerateError(f"--jitter {jitter!r}: must be >= 0")
    if seed < 0:
        raise GenerateError(f"--seed {seed}: must be >= 0")
    links = (
        parse_ids(leader_links, n)
        if isinstance(leader_links, str)
        else parse_ids(",".join(map(str, leader_links)), n)
    )
    kind, k = parse_topology(topology)
    v0 = list(map(float, leader_v)) if leader_v is not None else default_leader_v(dim)
    if len(v0) != dim:
        raise GenerateError(f"--leader-v: expected {dim} numbers (--dim {dim}), got {len(v0)}")
    name = name or f"{shape}-{n}" + ("-3d" if dim == 3 else "")
    r_bar, R_t, r = FIELD["r_bar"], FIELD["R_t"], FIELD["r"]
    notes: list[str] = []

    offsets = shape_offsets(shape, n, dim, spacing)
    edges, used = topology_edges(kind, k, offsets, notes)
    what = f"{shape} of {n} (--spacing {spacing:g})"
    if n > 1:
        dmin, i, j = closest_pair(offsets)
        if not dmin > r_bar:
            raise GenerateError(
                f"{what}: followers {i + 1} and {j + 1} are {dmin:.4g} apart in the formation, not "
                f"outside r_bar = {r_bar:g}; use a larger --spacing"
            )
    lengths = edge_lengths(offsets, edges)
    if len(lengths) and not lengths.max() < R_t:
        e = int(np.argmax(lengths))
        a, b = edges[e]
        raise GenerateError(
            f"{what}, topology {used}: neighbours {a} and {b} are {lengths[e]:.4g} apart in the "
            f"formation, not inside R_t = {R_t:g}; use a sparser --topology (ring, k-nearest:K), a "
            f"smaller --spacing or fewer followers"
            + (
                " (a Delaunay triangulation has the convex hull's edges: long on a ring "
                "or a partly filled grid)"
                if kind == "delaunay"
                else ""
            )
        )
    cut_off = unreached(n, edges)
    if cut_off:
        shown = ", ".join(map(str, cut_off[:10])) + (" ..." if len(cut_off) > 10 else "")
        raise GenerateError(
            f"{what}, topology {used}: the graph is not connected (followers {shown} cannot be "
            f"reached from follower 1); use a larger K or another --topology"
        )

    rng = np.random.default_rng(seed)
    leader_p = np.zeros(dim)
    min_gap = 2.0 * r + INITIAL_MARGIN
    start_slot, swapped = swap_slots(n, edges, rng) if swap else (None, 0)
    p_init = initial_positions(offsets, leader_p, edges, jitter, rng, min_gap, R_t, start_slot)

    command = canonical_command(
        n, shape, topology, dim, links, seed, spacing, name, T, dt, jitter, leader_v, swap
    )
    if output:
        command += f" -o {output}"
    ticks = round(T / dt)
    raw: dict[str, Any] = {
        "name": name,
        "description": f"generated: {shape} of {n} followers in {dim}-D, topology {used}, leader "
        f"heard by {', '.join(map(str, links))}",
        "dim": dim,
        "run": {"dt": float(dt), "T": float(T), "seed": int(seed)},
        "control": dict(CONTROL),
        "field": dict(FIELD),
        "topology": {"edges": [list(e) for e in edges], "leader_links": links},
        "leader": {"p": [float(x) for x in leader_p], "v": v0, "input": {"kind": "zero"}},
        "followers": [
            {
                "p": [float(x) for x in p_init[i]],
                "v": [0.0] * dim,
                "tau": [float(x) for x in offsets[i]],
            }
            for i in range(n)
        ],
    }
    init_min = closest_pair(p_init)[0] if n > 1 else math.inf
    init_link = float(edge_lengths(p_init, edges).max()) if edges else 0.0
    header = [
        f"Generated by: {command}",
        (
            f"{shape} of {n} followers in {dim}-D"
            f"{' (flat, z = 0)' if dim == 3 and shape in ('ring', 'wedge') else ''}, "
            f"topology {used} ({len(edges)} edges), leader heard by {', '.join(map(str, links))}; "
            f"the paper's Example 1 gains and radii; autonomous leader at v0 = {fmt_value(v0)}."
        ),
        (
            f"Checked: in formation every pair > r_bar = {r_bar:g} apart (closest "
            f"{closest_pair(offsets)[0] if n > 1 else math.inf:.4g}), every link < R_t = {R_t:g} "
            f"(longest {float(lengths.max()) if len(lengths) else 0.0:.4g}); graph connected;"
        ),
        f"initially every pair >= {min_gap:g} apart (closest {init_min:.4g}), every link < R_t "
        f"(longest {init_link:.4g}).",
        f"{ticks} ticks of dt = {dt:g} s. Initial positions: offsets + noise in a ball of radius "
        f"{jitter:g}, seed {seed}"
        + (f"; {swapped} neighbour pairs start in each other's slots (--swap)." if swap else "."),
    ] + [f"Note: {x}" for x in notes]
    text = dump_scenario(raw, header="\n".join(header), rows_per_line=EDGES_PER_LINE)
    # What we write must read back to the same dict and validate.
    back = tomllib.loads(text)
    if back != raw:
        raise AssertionError("generated TOML does not read back to the same values")
    from formation.contract.scenario import scenario_from_dict

    scenario_from_dict(back, source=f"<formation new {name}>")
    return Generated(text=text, raw=raw, command=command, notes=notes, topology_used=used)


def canonical_command(
    n: int,
    shape: str,
    topology: str,
    dim: int,
    links: Sequence[int],
    seed: int,
    spacing: float,
    name: str,
    T: float,
    dt: float,
    jitter: float,
    leader_v: Sequence[float] | None,
    swap: bool = False,
) -> str:
    def num(x: float) -> str:  # exact (repr), without a trailing .0
        return repr(float(x)).removesuffix(".0")

    parts = [
        f"formation new --n {n} --shape {shape} --topology {topology} --dim {dim}",
        f"--leader-links {','.join(map(str, links))} --seed {seed} --spacing {num(spacing)}",
        f"--jitter {num(jitter)} --T {num(T)} --dt {num(dt)}",
    ]
    if leader_v is not None:
        parts.append("--leader-v " + ",".join(num(x) for x in leader_v))
    if swap:
        parts.append("--swap")
    parts.append(f"--name {name}")
    return " ".join(parts)
