"""The injected part of the link model, tick by tick: cuts, random and bursty loss, partitions,
delays, and measurement noise. Deterministic: every random draw comes from a generator seeded by
(run.seed, fault index) and is made in the same order at every tick, in the world process and in
the in-process reference alike.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from formation.contract.faults import Fault, first_tick

Bools = NDArray[np.bool_]

NOISE_STREAM = 1_000_003  # the noise generator's stream id, apart from every fault index


@dataclass(frozen=True)
class ProcessAction:
    """A process fault due at a tick: kill / freeze / restart of a role (and follower)."""

    kind: str
    role: str
    fid: int | None
    duration: float
    fault: Fault


class FaultModel:
    """Evaluates the scenario's faults at each tick; call each method once per tick, in order."""

    def __init__(
        self,
        faults: Sequence[Fault],
        edges: Sequence[tuple[int, int]],
        n: int,
        dt: float,
        seed: int,
    ) -> None:
        self.faults = tuple(faults)
        self.edges = list(edges)
        self.n = n
        self.dt = dt
        self.edge_index = {e: k for k, e in enumerate(self.edges)}
        self._windows = {f.index: f.tick_window(dt) for f in self.faults}
        self._rng = {
            f.index: np.random.default_rng([seed, f.index])
            for f in self.faults
            if f.kind in ("loss", "burst")
        }
        self._bad = {
            f.index: np.zeros(self._count(f), dtype=bool) for f in self.faults if f.kind == "burst"
        }
        self._noise_rng = np.random.default_rng([seed, NOISE_STREAM])
        self.max_delay = max((f.ticks for f in self.faults if f.kind == "delay"), default=0)
        self._drawn: tuple[int, Bools, Bools] | None = None  # (tick, edges down, leaders down)

    def _edge_count(self, f: Fault) -> int:
        return len(self.edges) if f.links is None else len(f.links)

    def _count(self, f: Fault) -> int:
        """The links a fault draws for each tick: its graph links, then its leader links."""
        return self._edge_count(f) + len(f.leader)

    def _mask(self, f: Fault) -> NDArray[np.intp]:
        if f.links is None:
            return np.arange(len(self.edges))
        return np.array([self.edge_index[e] for e in f.links], dtype=np.intp)

    def active(self, f: Fault, k: int) -> bool:
        start, end = self._windows[f.index]
        return start <= k < end

    def injected_down(self, k: int) -> Bools:
        """Per edge: is it cut at tick k by an injected fault (cut, loss, burst, partition)?"""
        return self._links_down(k)[0]

    def leader_down(self, k: int) -> Bools:
        """Per follower (index id-1): is its leader link cut at tick k (leader_cut, or a cut,
        loss or burst that names it)?"""
        return self._links_down(k)[1]

    def _links_down(self, k: int) -> tuple[Bools, Bools]:
        """(per edge, per follower's leader link) down at tick k by an injected fault. The
        random faults draw here once per tick (a second call for the same tick returns the same
        states): one number per link of the fault, its graph links first, then its leader links
        in id order, so a fault without leader links draws what it always drew."""
        if self._drawn is not None and self._drawn[0] == k:
            return self._drawn[1], self._drawn[2]
        down = np.zeros(len(self.edges), dtype=bool)
        leader = np.zeros(self.n, dtype=bool)
        for f in self.faults:
            if f.kind not in ("cut", "leader_cut", "loss", "burst", "partition"):
                continue
            if not self.active(f, k):
                continue
            if f.kind == "leader_cut":
                leader[[i - 1 for i in f.followers]] = True
                continue
            if f.kind == "partition":  # every edge with exactly one end in the group
                group = set(f.followers)
                for e, (a, b) in enumerate(self.edges):
                    if (a in group) != (b in group):
                        down[e] = True
                continue
            if f.kind == "cut":
                lost = np.ones(self._count(f), dtype=bool)
            elif f.kind == "loss":
                lost = self._rng[f.index].random(self._count(f)) < f.p
            else:  # burst
                rng = self._rng[f.index]
                bad = self._bad[f.index]
                u = rng.random(bad.shape[0])
                bad = np.where(bad, u >= f.p_bad_to_good, u < f.p_good_to_bad)
                self._bad[f.index] = bad
                v = rng.random(bad.shape[0])
                lost = np.where(bad, v < f.loss_bad, v < f.loss_good)
            split = self._edge_count(f)
            down[self._mask(f)[lost[:split]]] = True
            if f.leader:
                leader[np.array(f.leader, dtype=np.intp)[lost[split:]] - 1] = True
        self._drawn = (k, down, leader)
        return down, leader

    def delays(self, k: int) -> dict[int, int]:
        """Edge index -> delay in ticks for the delay faults active at tick k (largest wins)."""
        out: dict[int, int] = {}
        for f in self.faults:
            if f.kind == "delay" and f.ticks and self.active(f, k):
                for e in self._mask(f):
                    out[int(e)] = max(out.get(int(e), 0), f.ticks)
        return out

    def leader_delays(self, k: int) -> dict[int, int]:
        """Follower index (id-1) -> delay in ticks of its leader link at tick k (largest wins)."""
        out: dict[int, int] = {}
        for f in self.faults:
            if f.kind == "delay" and f.ticks and f.leader and self.active(f, k):
                for i in f.leader:
                    out[i - 1] = max(out.get(i - 1, 0), f.ticks)
        return out

    def noise_sigmas(self, k: int) -> tuple[float, float]:
        """(sigma_p, sigma_v) of the measurement noise at tick k (the largest active)."""
        sp = sv = 0.0
        for f in self.faults:
            if f.kind == "noise" and self.active(f, k):
                sp, sv = max(sp, f.sigma_p), max(sv, f.sigma_v)
        return sp, sv

    def noise(self, shape: tuple[int, ...], sigma: float) -> NDArray[np.float64]:
        """Gaussian noise of that shape; always drawn when asked, so the stream stays aligned."""
        return sigma * self._noise_rng.standard_normal(shape)

    def process_actions(self, k: int) -> list[ProcessAction]:
        """The kill / freeze / restart faults due at tick k, in fault order."""
        out = []
        for f in self.faults:
            if f.kind in ("kill", "freeze", "restart") and first_tick(f.t0, self.dt) == k:
                fid = f.followers[0] if f.followers else None
                out.append(ProcessAction(f.kind, f.role, fid, f.duration, f))
        return out

    @property
    def has_process_faults(self) -> bool:
        return any(f.kind in ("kill", "freeze", "restart") for f in self.faults)
