"""The per-tick metrics channel of a run log: one JSON message per tick on ``/metrics``, with its
JSON schema in the file, so that Foxglove plots them over time and a core install (no
foxglove-sdk) records them too. Built from the world's state of each tick; no I/O.

Fields (docs/logs.md, "The metrics channel"): the closest pair and the longest graph link, per
follower (``followers``, one object each: the paper's Figs 5, 6, 8 and 9 one series per
follower) ``‖e_p‖`` and ``‖e_v‖`` (the true tracking errors of eq. 3), ``‖u‖`` (the control
applied over the tick before), the estimator's error ``‖p0hat_i - p0‖``,
the distance to the closest other follower, and the position; the links up and down by cause,
and whether the followers' graph is connected, by range and by any cause (as the result row's
``connectivity``, docs/results.md).

The schema keeps to Foxglove's JSON-schema rules (log format 2, ``contract/logformat.py``): one
JSON type per field, objects and arrays of them, no ``null``. A value that does not exist (the
control at tick 0, the closest pair of one follower, a non-finite number) is a missing field.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from formation.contract.geometry import pair_lengths
from formation.contract.messages.recording import WorldState
from formation.contract.scenario import Scenario

METRICS_TOPIC = "/metrics"
# A Foxglove layout: the 3-D scene, the event log and plots of these metrics (docs/logs.md)
LAYOUT = Path(__file__).resolve().with_name("foxglove-layout.json")
METRICS_SCHEMA_NAME = "formation.TickMetrics"
CAUSES = ("range", "fault", "endpoint_lost")  # link states 1, 2, 3 (world/links.py)
NEAREST_CHUNK = 512  # rows of the distance matrix computed at once (memory O(chunk N))


def _num(description: str, minimum: float | None = 0) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "number", "description": description}
    if minimum is not None:
        out["minimum"] = minimum
    return out


def _int(description: str) -> dict[str, Any]:
    return {"type": "integer", "minimum": 0, "description": description}


def _object(required: list[str], properties: dict[str, Any], description: str) -> dict[str, Any]:
    return {
        "type": "object",
        "description": description,
        "additionalProperties": False,
        "required": required,
        "properties": properties,
    }


_COUNTS = _object(
    ["up", *CAUSES],
    {k: _int(f"links {'up' if k == 'up' else 'down: ' + k}") for k in ("up", *CAUSES)},
    "graph links up, and down by cause (one cause per link)",
)
_PAIR = _object(
    ["distance", "i", "j"],
    {"distance": _num("||p_j - p_i||"), "i": _int("follower id"), "j": _int("follower id")},
    "the closest pair of followers (absent with one follower)",
)
_LINK = _object(
    ["length", "i", "j"],
    {"length": _num("||p_j - p_i||"), "i": _int("follower id"), "j": _int("follower id")},
    "the longest graph link, up or down (absent without links)",
)
_FOLLOWER = _object(
    ["id", "active"],
    {
        "id": _int("the follower's id (1-based; the array is in id order)"),
        "active": {"type": "boolean", "description": "not lost"},
        "x": _num("position p_i, x", minimum=None),
        "y": _num("position p_i, y", minimum=None),
        "z": _num("position p_i, z (3-D scenarios only)", minimum=None),
        "e_p": _num("||p_i - p0 - tau_pi|| (eq. 3)"),
        "e_v": _num("||v_i - v0 - tau_vi|| (eq. 3)"),
        "u": _num("||u_i|| applied from tick k-1 to k (absent at tick 0)"),
        "p0hat_err": _num("||p0hat_i - p0||: the leader estimator's position error"),
        "nearest": _num("distance to the closest other follower (absent with one follower)"),
        "nearest_id": _int("the closest other follower's id"),
    },
    "one follower at tick k; a non-finite value is a missing field",
)

SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": METRICS_SCHEMA_NAME,
    **_object(
        [
            "timestamp",
            "tick",
            "t",
            "followers",
            "links",
            "leader_links_down",
            "active",
            "connected",
        ],
        {
            "timestamp": _object(
                ["sec", "nsec"],
                {
                    "sec": _int("seconds of t"),
                    "nsec": {**_int("nanoseconds of t"), "maximum": 999_999_999},
                },
                "simulated time t = k dt (the message's log time)",
            ),
            "tick": _int("k"),
            "t": _num("simulated time k dt, s"),
            "closest_pair": _PAIR,
            "longest_link": _LINK,
            "followers": {
                "type": "array",
                "items": _FOLLOWER,
                "description": "per follower, in id order: index i - 1 is follower i",
            },
            "e_p_sum": _num("sum over followers of ||e_p||"),
            "e_v_sum": _num("sum over followers of ||e_v||"),
            "u_norm_max": _num("the largest ||u_i|| (absent at tick 0)"),
            "links": _COUNTS,
            "leader_links_down": _int("followers that hear the leader but not this tick"),
            "active": _int("followers not lost"),
            "connected": _object(
                ["range", "any"],
                {
                    "range": {"type": "boolean", "description": "connected, by range alone"},
                    "any": {"type": "boolean", "description": "connected, by any cause"},
                },
                "whether the followers' graph is connected",
            ),
        },
        "One tick of a formation run (docs/logs.md, 'The metrics channel'). A value that does "
        "not exist is a missing field, never null.",
    ),
}
SCHEMA_BYTES = json.dumps(SCHEMA, separators=(",", ":")).encode()


def _put(obj: dict[str, Any], key: str, x: float) -> None:
    """obj[key] = x when x is finite (JSON has no NaN or Infinity: a missing field instead)."""
    if math.isfinite(x):
        obj[key] = x


def _connected(n: int, edges: list[tuple[int, int]], up: list[bool]) -> bool:
    """Is the graph of n followers over the edges that are up connected? (union-find)"""
    if n <= 1:
        return True
    parent = list(range(n))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    parts = n
    for (a, b), ok in zip(edges, up, strict=True):
        if ok:
            ra, rb = find(a), find(b)
            if ra != rb:
                parent[ra] = rb
                parts -= 1
    return parts == 1


def nearest(p: np.ndarray, chunk: int = NEAREST_CHUNK) -> tuple[np.ndarray, np.ndarray]:
    """Per point of ``p`` (N, m), N >= 2: the distance to the closest other point and its index
    (0-based, the first among equals), by the reference's formula ``sqrt(sum((p_j - p_i)^2))``,
    in row chunks (memory O(chunk N)). The first point at the smallest distance and its nearest
    are the closest pair of ``contract.geometry.closest_pair`` (its first in (i, j) order)."""
    n = p.shape[0]
    dist, idx = np.empty(n), np.empty(n, dtype=np.intp)
    for start in range(0, n, chunk):
        block = p[start : start + chunk]
        rel = p[np.newaxis, :, :] - block[:, np.newaxis, :]
        d = np.sqrt(np.sum(rel * rel, axis=-1))
        rows = np.arange(block.shape[0])
        d[rows, rows + start] = np.inf  # not itself
        j = np.argmin(d, axis=1)
        idx[start : start + len(block)] = j
        dist[start : start + len(block)] = d[rows, j]
    return dist, idx


class TickMetrics:
    """Builds the ``/metrics`` message of each tick from its world state (no I/O)."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.n = scenario.n
        self.dim = scenario.dim
        self.edges = [(a - 1, b - 1) for a, b in scenario.topology.edges]
        self.edge_a = np.array([a for a, _ in self.edges], dtype=np.intp)
        self.edge_b = np.array([b for _, b in self.edges], dtype=np.intp)
        self.hears = [i - 1 for i in scenario.topology.leader_links]
        self.offsets = [f.tau for f in scenario.followers]
        self.constant = all(o.is_constant for o in self.offsets)
        self._tau = self._taus(0.0) if self.constant else None

    def _taus(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        taus = [o.at(t) for o in self.offsets]
        return np.array([x[0] for x in taus]), np.array([x[1] for x in taus])

    def _followers(
        self, st: WorldState, norms: np.ndarray, near_id: np.ndarray | None
    ) -> list[dict[str, Any]]:
        """One object per follower: position, then the columns of ``norms`` (n, c) named by
        ``self._columns(...)``; a non-finite value is left out."""
        keys = [*("x", "y", "z")[: self.dim], *self._columns(st.u_prev is not None, near_id)]
        table = np.column_stack([st.p, norms])
        active = st.active.tolist()
        ids = [] if near_id is None else (near_id + 1).tolist()
        rows = table.tolist()
        if np.isfinite(table).all():  # the usual case: every field present
            out = [
                {"id": i + 1, "active": bool(active[i]), **dict(zip(keys, row, strict=True))}
                for i, row in enumerate(rows)
            ]
        else:
            out = []
            for i, row in enumerate(rows):
                f: dict[str, Any] = {"id": i + 1, "active": bool(active[i])}
                for key, x in zip(keys, row, strict=True):
                    _put(f, key, x)
                out.append(f)
        if ids:
            for f, j in zip(out, ids, strict=True):
                if "nearest" in f:
                    f["nearest_id"] = j
        return out

    @staticmethod
    def _columns(with_u: bool, near_id: np.ndarray | None) -> list[str]:
        cols = ["e_p", "e_v", "p0hat_err"]
        if with_u:
            cols.append("u")
        if near_id is not None:
            cols.append("nearest")
        return cols

    def message(self, st: WorldState, log_ns: int) -> dict[str, Any]:
        tau_p, tau_v = self._tau if self._tau is not None else self._taus(st.t)
        diffs = [st.p - st.p0 - tau_p, st.v - st.v0 - tau_v, st.p0hat - st.p0]
        if st.u_prev is not None:
            diffs.append(st.u_prev)
        d = np.stack(diffs)  # (c, n, m): one reduction for every per-follower norm
        norms = np.sqrt(np.sum(d * d, axis=2))  # (c, n)
        e_p, e_v = norms[0], norms[1]
        u = norms[3] if st.u_prev is not None else None
        state = st.link_state.tolist()
        msg: dict[str, Any] = {
            "timestamp": {"sec": log_ns // 1_000_000_000, "nsec": log_ns % 1_000_000_000},
            "tick": st.k,
            "t": st.t,
        }
        near_id = None
        if self.n >= 2:
            near, near_id = nearest(st.p)
            norms = np.vstack([norms, near])
            i = int(np.argmin(near))  # the closest pair: (i, its nearest), i < j (nearest())
            if math.isfinite(float(near[i])):
                j = int(near_id[i])
                msg["closest_pair"] = {"distance": float(near[i]), "i": i + 1, "j": j + 1}
        if self.edges:
            lengths = pair_lengths(st.p, self.edge_a, self.edge_b)
            e = int(np.argmax(lengths))
            if math.isfinite(float(lengths[e])):
                a, b = self.edges[e]
                msg["longest_link"] = {"length": float(lengths[e]), "i": a + 1, "j": b + 1}
        msg["followers"] = self._followers(st, norms.T, near_id)
        _put(msg, "e_p_sum", float(e_p.sum()))
        _put(msg, "e_v_sum", float(e_v.sum()))
        if u is not None and len(u):
            _put(msg, "u_norm_max", float(u.max()))
        msg["links"] = {
            "up": state.count(0),
            **{c: state.count(s) for s, c in enumerate(CAUSES, start=1)},
        }
        leader_up = st.leader_up.tolist()
        msg["leader_links_down"] = sum(1 for i in self.hears if not leader_up[i])
        msg["active"] = int(np.count_nonzero(st.active))
        msg["connected"] = {
            "range": _connected(self.n, self.edges, [s != 1 for s in state]),
            "any": _connected(self.n, self.edges, [s == 0 for s in state]),
        }
        return msg

    def encode(self, st: WorldState, log_ns: int) -> bytes:
        """The message as strict JSON bytes (no NaN, Infinity or null: a missing field). A
        diverged state (inf positions) gives missing fields, not numpy warnings."""
        with np.errstate(invalid="ignore", over="ignore"):
            msg = self.message(st, log_ns)
        return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
