"""The scenario's types: frozen dataclasses, validated on the way in
(``contract.scenario.validate``).

Follower ids are 1-based, in the order of the ``[[followers]]`` tables.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from formation.contract.faults import Fault
from formation.contract.hosts import Inventory

Vector = tuple[float, ...]


@dataclass(frozen=True)
class SineTerm:
    """One term ``amp * sin(omega * t + phase)`` of a sum of sinusoids (amp is a vector)."""

    amp: Vector
    omega: float
    phase: float = 0.0


@dataclass(frozen=True)
class Offset:
    """A formation offset tau_p(t) = const + sum_k amp_k sin(omega_k t + phase_k).

    tau_v(t) is its exact time derivative and d(tau_v)/dt(t) its second derivative, so the
    offsets are consistent by construction (docs/model.md: tau_v = d(tau_p)/dt).
    """

    const: Vector
    terms: tuple[SineTerm, ...] = ()

    def at(self, t: float) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """Return (tau_p, tau_v, dtau_v) at time t, each a tuple of m floats.

        Plain float operations, in the order the batch engine repeats on arrays:
        tau_p = const + amp s, tau_v = 0 + (amp omega) c, dtau_v = 0 - (amp omega^2) s, term by
        term.
        """
        tau_p = [float(x) for x in self.const]
        tau_v = [0.0] * len(tau_p)
        dtau_v = [0.0] * len(tau_p)
        for term in self.terms:
            arg = term.omega * t + term.phase
            s = math.sin(arg)
            c = math.cos(arg)
            w = term.omega
            w2 = w * w
            tau_p = [a + x * s for a, x in zip(tau_p, term.amp, strict=False)]
            tau_v = [a + (x * w) * c for a, x in zip(tau_v, term.amp, strict=False)]
            dtau_v = [a - (x * w2) * s for a, x in zip(dtau_v, term.amp, strict=False)]
        return tuple(tau_p), tuple(tau_v), tuple(dtau_v)

    @property
    def is_constant(self) -> bool:
        return not self.terms


@dataclass(frozen=True)
class FollowerSpec:
    """One follower: 1-based id, initial state and formation offset."""

    id: int
    p: Vector
    v: Vector
    tau: Offset


@dataclass(frozen=True)
class ZeroInput:
    """u0(t) = 0: the autonomous leader."""

    kind: str = "zero"


@dataclass(frozen=True)
class SinusoidInput:
    """u0(t) = const + sum_k amp_k sin(omega_k t + phase_k) (Example 2 of the paper)."""

    const: Vector
    terms: tuple[SineTerm, ...] = ()
    kind: str = "sinusoid"


@dataclass(frozen=True)
class PiecewiseInput:
    """u0(t) = u_k for t_k <= t < t_{k+1}; zero before the first segment."""

    times: tuple[float, ...]
    values: tuple[Vector, ...]
    kind: str = "piecewise"


@dataclass(frozen=True)
class WaypointInput:
    """The leader tracks a piecewise-linear path through timed waypoints.

    With (p_ref, v_ref) the path's position and velocity at t (held at the last point after the
    last time), u0 = sat(kp (p_ref - p0) + kd (v_ref - v0), u_max): bounded by u_max, as
    Assumption 2 asks.
    """

    times: tuple[float, ...]
    points: tuple[Vector, ...]
    kp: float = 1.0
    kd: float = 2.0
    u_max: float = 1.0
    kind: str = "waypoints"


LeaderInput = ZeroInput | SinusoidInput | PiecewiseInput | WaypointInput


@dataclass(frozen=True)
class LeaderSpec:
    p: Vector
    v: Vector
    input: LeaderInput


@dataclass(frozen=True)
class Topology:
    """Undirected follower graph (1-based ids, each edge once as (low, high)) and b_i."""

    edges: tuple[tuple[int, int], ...]
    leader_links: tuple[int, ...]

    def neighbours(self, i: int) -> tuple[int, ...]:
        """Graph neighbours of follower i, sorted by id (the order every sum uses)."""
        out = [b for a, b in self.edges if a == i] + [a for a, b in self.edges if b == i]
        return tuple(sorted(out))


@dataclass(frozen=True)
class LawParams:
    """Everything one follower's law needs besides its inputs (gains, radii, switches, dt)."""

    dim: int
    dt: float
    k1: float
    k2: float
    k3: float
    eps1: float
    eps2: float
    ca: bool
    cp: bool
    chattering_free: bool
    k3_deadband: float
    r: float
    r_out: float
    r_bar: float
    R_t: float
    R_in: float
    R_out: float
    delta_ca: float
    delta_conn: float
    mu: float


@dataclass(frozen=True)
class RunSpec:
    dt: float
    T: float
    seed: int
    integrator: str
    on_agent_loss: str
    loss_deadline_s: float
    join_timeout_s: float
    links: str = (
        "emulated"  # "emulated": deterministic; "network": the real network's drops count too
    )
    link_timeout_ms: float = (
        100.0  # network links: how long a follower waits for a neighbour's data
    )

    @property
    def ticks(self) -> int:
        """K, the number of ticks: states exist at ticks 0..K."""
        return round(self.T / self.dt)


@dataclass(frozen=True)
class RecordSpec:
    """The ``[record]`` table: what a recorded run does when its recorder stalls (no heartbeat
    within ``run.loss_deadline_s``): ``"abort"`` the run (exit 5 at once) or ``"continue"`` it
    unrecorded (exit 5 at the end); and the log in segments, every ``split_s`` seconds of
    simulated time or at ``split_mb`` MB (0: one file; docs/logs.md)."""

    on_stall: str = "abort"
    split_s: float = 0.0
    split_mb: float = 0.0


@dataclass(frozen=True)
class MetricsSpec:
    """The ``[metrics]`` table: the window [after_s, until_s] (simulated seconds, within
    [0, T]) over which the row's ``window`` figures are taken (docs/results.md). The default is
    the whole run, and the row's other figures are over the whole run whatever it says."""

    after_s: float = 0.0
    until_s: float | None = None  # None: T

    def ticks(self, dt: float, ticks: int) -> tuple[int, int]:
        """(first tick, last tick) of the window on the tick grid, both included: the first k
        with k dt >= after_s, the last with k dt <= until_s (to 1e-9 of a tick)."""
        first = max(0, math.ceil(self.after_s / dt - 1e-9))
        last = ticks if self.until_s is None else min(ticks, math.floor(self.until_s / dt + 1e-9))
        return first, last


@dataclass(frozen=True)
class Scenario:
    """A whole, validated scenario. ``raw`` is the TOML table it came from (overrides applied);
    ``overrides`` the ``--set`` strings applied to it, in order (a run's result echoes them)."""

    name: str
    description: str
    dim: int
    run: RunSpec
    law: LawParams
    topology: Topology
    leader: LeaderSpec
    followers: tuple[FollowerSpec, ...]
    faults: tuple[Fault, ...] = ()
    hosts: Inventory = field(default_factory=Inventory, compare=False)  # its [hosts] table
    source: str = "<scenario>"
    raw: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)
    record: RecordSpec = field(default_factory=RecordSpec)
    overrides: tuple[str, ...] = field(default=(), compare=False)
    metrics: MetricsSpec = field(default_factory=MetricsSpec)

    @property
    def n(self) -> int:
        return len(self.followers)

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(f.id for f in self.followers)
