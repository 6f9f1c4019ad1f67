"""The world's tick, written once: the order every lockstep of the project runs in.

Tick k, for k = 0 .. K-1:

1. ``steps.begin_tick(k)`` (the world process: pacing, progress);
2. record the state of tick k: every body's p, v, the estimates reported for tick k, the
   leader's p0, v0 (and u0 applied over tick k-1), before anything of tick k acts;
3. ``steps.process_changes(k)``: the process faults due at tick k (kill, freeze, restart) and
   the lost followers that come back;
4. the inboxes of tick k (``WorldCore.inboxes``: distances, link states, sensing, noise, delays)
   and the link states recorded;
5. ``steps.answers(k, inboxes)``: what the followers answer: u_i(k) and the estimates of tick
   k+1. How is the caller's: an in-process call of every follower's core (the reference), or
   sending the inboxes and waiting on the network until every answer is in (the world process;
   the tests' lockstep over in-memory queues);
6. integrate to k+1 (a lost follower's u is 0) and ``steps.end_tick(k)``.

Then the state and the link states of tick K. A caller ends the run early by raising from a
step (a loss under ``on_agent_loss = "abort"``); the trajectory is then cut at that tick.

Used by ``world/lockstep.py`` (the world process), ``simulation/reference.py`` (the in-process
reference) and ``tests/test_nodes.py`` (the fake lockstep), so the three run one order. The
batch engine (``simulation/batch.py``) keeps its own copy of it, on arrays, and its tests hold it
to the reference bit for bit.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from formation.contract.messages.lockstep import Inbox
from formation.contract.trajectory import TrajectorySink
from formation.world.core import WorldCore

Array = NDArray[np.float64]


class LeaderAt(Protocol):
    """The leader's state at a tick: p0, v0, and u0 applied over the tick before (None at 0)."""

    @property
    def p0(self) -> Sequence[float] | Array: ...

    @property
    def v0(self) -> Sequence[float] | Array: ...

    @property
    def u0_prev(self) -> Sequence[float] | Array | None: ...


@dataclass(frozen=True)
class Answers:
    """The followers' answers for tick k, rows in id order: u(k) (0 for a lost follower) and the
    estimates of tick k+1 (a lost follower's row is not used)."""

    u: Array
    p0hat_next: Array
    v0hat_next: Array


class TickSteps:
    """What a lockstep supplies to :func:`run_ticks`: the leader's state, the process changes,
    the followers' answers. The hooks that do nothing by default are the optional ones."""

    def begin_tick(self, k: int) -> None:
        """Before anything of tick k."""

    def leader_at(self, k: int) -> LeaderAt:
        raise NotImplementedError

    def process_changes(self, k: int) -> None:
        """The process faults due at tick k and the followers that come back."""

    def answers(self, k: int, inboxes: list[Inbox | None]) -> Answers:
        """Deliver tick k's inboxes (None: a lost follower) and obtain the followers' answers."""
        raise NotImplementedError

    def end_tick(self, k: int) -> None:
        """After tick k is integrated (the world is at k + 1)."""


def open_tick(core: WorldCore, traj: TrajectorySink, steps: TickSteps) -> list[Inbox | None]:
    """Steps 2-4 of tick ``core.k``: record its state, apply its process changes, build its
    inboxes and record its link states."""
    k = core.k
    lead = steps.leader_at(k)
    traj.record_state(k, k * core.dt, core, lead.p0, lead.v0)
    if k > 0 and lead.u0_prev is not None:
        traj.record_u0(k - 1, lead.u0_prev)
    steps.process_changes(k)
    inboxes = core.inboxes(lead.p0, lead.v0)
    traj.record_links(k, core.edge_state, core.leader_up, core.active)
    return inboxes


def close_tick(core: WorldCore, traj: TrajectorySink, answers: Answers) -> None:
    """Step 6: record u(k) and integrate to k+1."""
    traj.record_u(core.k, answers.u)
    core.advance(answers.u, answers.p0hat_next, answers.v0hat_next)


def close_run(core: WorldCore, traj: TrajectorySink, steps: TickSteps) -> None:
    """The state and the link states of the last tick."""
    k = core.k
    lead = steps.leader_at(k)
    traj.record_state(k, k * core.dt, core, lead.p0, lead.v0)
    if k > 0 and lead.u0_prev is not None:
        traj.record_u0(k - 1, lead.u0_prev)
    traj.record_links(k, core.observe(), core.leader_up, core.active)


def run_ticks(core: WorldCore, traj: TrajectorySink, steps: TickSteps) -> None:
    """The run from the world's current tick to the last one, in the order above."""
    ticks = traj.ticks
    while core.k < ticks:
        k = core.k
        steps.begin_tick(k)
        inboxes = open_tick(core, traj, steps)
        close_tick(core, traj, steps.answers(k, inboxes))
        steps.end_tick(k)
    close_run(core, traj, steps)
