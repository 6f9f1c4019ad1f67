"""The per-tick metrics channel of a run log: one JSON message per tick on ``/metrics``, with its
JSON schema in the file, so that Foxglove plots them over time and a core install (no
foxglove-sdk) records them too. Built from the world's state of each tick; no I/O.

Fields (docs/logs.md, "The metrics channel"): the closest pair, ``‖e_p‖`` and ``‖e_v‖`` per
follower (the true tracking errors of eq. 3), each follower's ``‖u‖`` (the control applied over
the tick before), the links up and down by cause, and whether the followers' graph is connected,
by range and by any cause (as the result row's ``connectivity``, docs/results.md).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from formation.contract.geometry import closest_pair
from formation.contract.messages.recording import WorldState
from formation.contract.scenario import Scenario

METRICS_TOPIC = "/metrics"
# A Foxglove layout: the 3-D scene, the event log and plots of these metrics (docs/logs.md)
LAYOUT = Path(__file__).resolve().with_name("foxglove-layout.json")
METRICS_SCHEMA_NAME = "formation.TickMetrics"
CAUSES = ("range", "fault", "endpoint_lost")  # link states 1, 2, 3 (world/links.py)

_NUMBER_OR_NULL = {"type": ["number", "null"]}
_PER_FOLLOWER = {"type": "array", "items": _NUMBER_OR_NULL}
_COUNTS = {
    "type": "object",
    "additionalProperties": False,
    "required": ["up", *CAUSES],
    "properties": {k: {"type": "integer", "minimum": 0} for k in ("up", *CAUSES)},
}

SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": METRICS_SCHEMA_NAME,
    "description": "One tick of a formation run (docs/logs.md). Follower arrays are indexed by "
    "id - 1.",
    "type": "object",
    "additionalProperties": False,
    "required": [
        "timestamp",
        "tick",
        "t",
        "closest_pair",
        "e_p",
        "e_v",
        "u_norm",
        "links",
        "connected",
    ],
    "properties": {
        "timestamp": {
            "type": "object",
            "description": "simulated time t = k dt",
            "additionalProperties": False,
            "required": ["sec", "nsec"],
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
            },
        },
        "tick": {"type": "integer", "minimum": 0},
        "t": {"type": "number", "minimum": 0},
        "closest_pair": {
            "type": "object",
            "additionalProperties": False,
            "required": ["distance", "i", "j"],
            "description": "the closest pair of followers (null with one follower)",
            "properties": {
                "distance": _NUMBER_OR_NULL,
                "i": {"type": ["integer", "null"]},
                "j": {"type": ["integer", "null"]},
            },
        },
        "e_p": {**_PER_FOLLOWER, "description": "per follower ||p_i - p0 - tau_pi||"},
        "e_v": {**_PER_FOLLOWER, "description": "per follower ||v_i - v0 - tau_vi||"},
        "e_p_sum": _NUMBER_OR_NULL,
        "e_v_sum": _NUMBER_OR_NULL,
        "u_norm": {
            **_PER_FOLLOWER,
            "description": "per follower ||u_i|| applied from tick k-1 to k (null at tick 0)",
        },
        "u_norm_max": _NUMBER_OR_NULL,
        "links": {
            **_COUNTS,
            "description": "graph links up, and down by cause (one cause per link)",
        },
        "leader_links_down": {"type": "integer", "minimum": 0},
        "active": {"type": "integer", "minimum": 0, "description": "followers not lost"},
        "connected": {
            "type": "object",
            "additionalProperties": False,
            "required": ["range", "any"],
            "properties": {"range": {"type": "boolean"}, "any": {"type": "boolean"}},
        },
    },
}
SCHEMA_BYTES = json.dumps(SCHEMA, separators=(",", ":")).encode()


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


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


class TickMetrics:
    """Builds the ``/metrics`` message of each tick from its world state (no I/O)."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.n = scenario.n
        self.edges = [(a - 1, b - 1) for a, b in scenario.topology.edges]
        self.hears = [i - 1 for i in scenario.topology.leader_links]
        self.offsets = [f.tau for f in scenario.followers]
        self.constant = all(o.is_constant for o in self.offsets)
        self._tau = self._taus(0.0) if self.constant else None

    def _taus(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        taus = [o.at(t) for o in self.offsets]
        return np.array([x[0] for x in taus]), np.array([x[1] for x in taus])

    def message(self, st: WorldState, log_ns: int) -> dict[str, Any]:
        tau_p, tau_v = self._tau if self._tau is not None else self._taus(st.t)
        e_p = np.sqrt(np.sum((st.p - st.p0 - tau_p) ** 2, axis=1))
        e_v = np.sqrt(np.sum((st.v - st.v0 - tau_v) ** 2, axis=1))
        if self.n >= 2:
            d, i, j = closest_pair(st.p)
            pair = {"distance": _finite(float(d)), "i": i + 1, "j": j + 1}
        else:
            pair = {"distance": None, "i": None, "j": None}
        state = st.link_state.tolist()
        counts = {
            "up": state.count(0),
            **{c: state.count(s) for s, c in enumerate(CAUSES, start=1)},
        }
        u = None if st.u_prev is None else np.sqrt(np.sum(st.u_prev * st.u_prev, axis=1))
        ep, ev = [_finite(x) for x in e_p.tolist()], [_finite(x) for x in e_v.tolist()]
        return {
            "timestamp": {"sec": log_ns // 1_000_000_000, "nsec": log_ns % 1_000_000_000},
            "tick": st.k,
            "t": st.t,
            "closest_pair": pair,
            "e_p": ep,
            "e_v": ev,
            "e_p_sum": _finite(float(e_p.sum())),
            "e_v_sum": _finite(float(e_v.sum())),
            "u_norm": [None] * self.n if u is None else [_finite(x) for x in u.tolist()],
            "u_norm_max": None if u is None or not len(u) else _finite(float(u.max())),
            "links": counts,
            "leader_links_down": int(sum(1 for i in self.hears if not st.leader_up[i])),
            "active": int(np.count_nonzero(st.active)),
            "connected": {
                "range": _connected(self.n, self.edges, [s != 1 for s in state]),
                "any": _connected(self.n, self.edges, [s == 0 for s in state]),
            },
        }

    def encode(self, st: WorldState, log_ns: int) -> bytes:
        """The message as strict JSON bytes (no NaN or Infinity: null)."""
        return json.dumps(self.message(st, log_ns), separators=(",", ":"), allow_nan=False).encode()
