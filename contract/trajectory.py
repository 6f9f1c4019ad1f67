"""A run's trajectory: the ``.npz`` format every tool shares, and what every layer records into.

Row k of every array holds the values at tick k (t = k dt); states exist at ticks 0..K, controls
at ticks 0..K-1.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from formation.contract.errors import UserError

Array = NDArray[np.float64]
# a vector as it comes: a list (decoded from a message) or a numpy row
AnyVector = Sequence[float] | Array

TRAJECTORY_ARRAYS = ("t", "p", "v", "p0hat", "v0hat", "u", "p0", "v0")
META_ARRAY = "meta"  # JSON: the run's scenario, events and mode (``Trajectory.save(meta=...)``)


@dataclass(frozen=True, slots=True)
class StateRow:
    """Row k of a trajectory as recorded: what the world's ``world/state`` message of tick k
    carries (``contract.messages.recording.WorldState``). u_prev, u0_prev: u(k-1), u0(k-1)
    (None at tick 0)."""

    t: float
    p: Array
    v: Array
    p0hat: Array
    v0hat: Array
    p0: Array
    v0: Array
    link_state: NDArray[np.int8]
    leader_up: NDArray[np.bool_]
    active: NDArray[np.bool_]
    u_prev: Array | None
    u0_prev: Array | None


class TrajectorySink(Protocol):
    """What ``world/tick.py`` records a run into, row by row in tick order: a ``Trajectory`` in
    memory (the in-process reference), or a ``contract.trajectory_stream.TrajectoryStream``
    that writes it to a file as it goes (the world process)."""

    @property
    def ticks(self) -> int: ...

    def record_state(self, k: int, t: float, world: Any, p0: AnyVector, v0: AnyVector) -> None: ...

    def record_u0(self, k: int, u0: AnyVector) -> None: ...

    def record_links(
        self,
        k: int,
        state: NDArray[np.int8],
        leader_up: NDArray[np.bool_],
        active: NDArray[np.bool_],
    ) -> None: ...

    def record_u(self, k: int, u: AnyVector) -> None: ...

    def row(self, k: int) -> StateRow: ...


@dataclass
class Trajectory:
    """The whole run. Shapes: t (K+1,); p, v, p0hat, v0hat (K+1, N, m); u (K, N, m);
    p0, v0 (K+1, m); u0 (K, m); edges (E, 2) 1-based; link_up (K+1, E) bool;
    link_state (K+1, E) int8 (0 up, 1 range: d >= R_out, 2 a link fault, 3 an endpoint lost;
    one state per edge-tick, range > fault > endpoint lost: world/links.py);
    leader_up (K+1, N) bool (False while a leader_cut cuts follower i's leader link; it means
    something only for the followers that hear the leader, topology.leader_links);
    active (K+1, N) bool (False while a follower is lost)."""

    t: Array
    p: Array
    v: Array
    p0hat: Array
    v0hat: Array
    u: Array
    p0: Array
    v0: Array
    u0: Array
    edges: NDArray[np.int64]
    link_up: NDArray[np.bool_]
    link_state: NDArray[np.int8]
    leader_up: NDArray[np.bool_]
    active: NDArray[np.bool_]

    @classmethod
    def empty(cls, ticks: int, n: int, dim: int, edges: list[tuple[int, int]]) -> Trajectory:
        return cls(
            t=np.zeros(ticks + 1),
            p=np.zeros((ticks + 1, n, dim)),
            v=np.zeros((ticks + 1, n, dim)),
            p0hat=np.zeros((ticks + 1, n, dim)),
            v0hat=np.zeros((ticks + 1, n, dim)),
            u=np.zeros((ticks, n, dim)),
            p0=np.zeros((ticks + 1, dim)),
            v0=np.zeros((ticks + 1, dim)),
            u0=np.zeros((ticks, dim)),
            edges=np.array(edges, dtype=np.int64).reshape(-1, 2),
            link_up=np.zeros((ticks + 1, len(edges)), dtype=bool),
            link_state=np.zeros((ticks + 1, len(edges)), dtype=np.int8),
            leader_up=np.ones((ticks + 1, n), dtype=bool),
            active=np.ones((ticks + 1, n), dtype=bool),
        )

    def record_state(self, k: int, t: float, world: Any, p0: AnyVector, v0: AnyVector) -> None:
        """Row k of the states, from a WorldCore and the leader's state."""
        self.t[k] = t
        self.p[k], self.v[k] = world.p, world.v
        self.p0hat[k], self.v0hat[k] = world.p0hat, world.v0hat
        self.p0[k], self.v0[k] = p0, v0

    def record_u0(self, k: int, u0: AnyVector) -> None:
        """u0 applied over tick k (it comes with the leader's state of tick k + 1)."""
        self.u0[k] = u0

    def record_links(
        self,
        k: int,
        state: NDArray[np.int8],
        leader_up: NDArray[np.bool_],
        active: NDArray[np.bool_],
    ) -> None:
        self.link_state[k] = state
        self.link_up[k] = state == 0
        self.leader_up[k] = leader_up
        self.active[k] = active

    def record_u(self, k: int, u: AnyVector) -> None:
        """u(k), the followers' controls over tick k."""
        self.u[k] = u

    def row(self, k: int) -> StateRow:
        """Row k as recorded."""
        return StateRow(
            float(self.t[k]),
            self.p[k],
            self.v[k],
            self.p0hat[k],
            self.v0hat[k],
            self.p0[k],
            self.v0[k],
            self.link_state[k],
            self.leader_up[k],
            self.active[k],
            self.u[k - 1] if k > 0 else None,
            self.u0[k - 1] if k > 0 else None,
        )

    def truncated(self, k: int) -> Trajectory:
        """The run up to tick k (states 0..k, controls 0..k-1): what an aborted run has."""
        out = {}
        for name in self.__dataclass_fields__:
            arr = getattr(self, name)
            if name == "edges":
                out[name] = arr
            elif name in ("u", "u0"):
                out[name] = arr[:k].copy()
            else:
                out[name] = arr[: k + 1].copy()
        return Trajectory(**out)

    @property
    def ticks(self) -> int:
        return int(self.u.shape[0])

    def save(self, path: str | Path, meta: dict[str, Any] | None = None) -> None:
        """Write the ``.npz`` file (uncompressed, exact float64). ``meta``: what the file says
        about its run (the scenario as run, its events, the mode: ``--trajectory`` writes it so
        that ``formation report`` can read the file), stored as JSON in the array ``meta``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part")
        arrays = {k: getattr(self, k) for k in self.__dataclass_fields__}
        if meta is not None:
            arrays[META_ARRAY] = np.array(json.dumps(meta, default=str))
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
        tmp.replace(path)

    @staticmethod
    def load_meta(path: str | Path) -> dict[str, Any] | None:
        """The ``meta`` a ``.npz`` file was saved with, or None (a file without it)."""
        try:
            with np.load(path) as data:
                if META_ARRAY not in data:
                    return None
                meta = json.loads(str(data[META_ARRAY]))
        except (OSError, ValueError) as exc:
            raise UserError(f"{path}: cannot read trajectory: {exc}") from None
        if not isinstance(meta, dict):
            raise UserError(f"{path}: its meta is not a JSON object")
        return meta

    @classmethod
    def load(cls, path: str | Path) -> Trajectory:
        try:
            with np.load(path) as data:
                missing = [k for k in TRAJECTORY_ARRAYS if k not in data]
                if missing:
                    raise UserError(f"{path}: not a trajectory file: missing {', '.join(missing)}")
                arrays = {k: data[k] for k in cls.__dataclass_fields__ if k in data}
        except (OSError, ValueError) as exc:
            raise UserError(f"{path}: cannot read trajectory: {exc}") from None
        ticks = arrays["u"].shape[0]
        arrays.setdefault("u0", np.zeros((ticks, arrays["p0"].shape[1])))
        arrays.setdefault("edges", np.zeros((0, 2), dtype=np.int64))
        arrays.setdefault("link_up", np.zeros((ticks + 1, 0), dtype=bool))
        n = arrays["p"].shape[1]
        arrays.setdefault("link_state", np.where(arrays["link_up"], 0, 1).astype(np.int8))
        arrays.setdefault("leader_up", np.ones((ticks + 1, n), dtype=bool))
        arrays.setdefault("active", np.ones((ticks + 1, n), dtype=bool))
        return cls(**arrays)
