"""The batch engine: the in-process reference with every follower's tick done at once.

``run_batch(scenario)`` returns what ``simulation.reference.run_reference(scenario)`` returns
(the trajectory, the loss / rejoin events, the abort message) and **the same bits**. This
module is its world: the tick loop over all followers, the link states, the faults, what each
follower senses and hears. The followers' law is ``agent.law_batch.follower_steps``, the
declared twin of ``agent.law.follower_step`` (equation for equation; see that module for how
the order of every sum is kept). ``tests/test_batch_engine.py`` compares the two engines tick by
tick on the shipped scenarios, on generated ones and under every fault kind.

The world's part, done as ``world/core.py`` and ``simulation/reference.py`` do it:

* the link model is the world's: range on the edge distances (the same formula), and every
  fault of ``world/faults.py`` (cut, leader_cut, loss, burst, partition, delay, noise, and the
  kill / freeze / restart process faults with the meaning ``simulation/reference.py`` gives
  them), drawn from the same seeded streams in the same order (the ``FaultModel`` itself is
  reused);
* the CA sensing set (every body within r_bar) comes from a uniform grid of cells of side r_bar
  (``contract.geometry.close_pairs``) and a Verlet list on top (``Sensing``) instead of the
  reference's N x N distance matrix, with the distances computed by the same formula
  (``sqrt(sum((p_j - p_i)^2))``), so the same pairs are found;
* a delayed link's slot carries the sender's tick k-n data and offsets, as the world's
  ``_delayed_rows`` and ``AgentCore.inputs`` do.

Which engine runs a scenario is chosen by ``orchestrator.api.simulate(engine=...)``;
``unsupported`` says what this engine cannot run.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation.agent.law_batch import BatchInputs, BatchOffsets, follower_steps
from formation.contract.errors import UserError
from formation.contract.geometry import close_pairs, pair_lengths
from formation.contract.integrator import integrator
from formation.contract.radio import FAULT, LOST, RANGE, UP
from formation.contract.scenario import Scenario
from formation.contract.trajectory import Trajectory
from formation.leader.core import LeaderCore
from formation.simulation.reference import ReferenceOutcome
from formation.world.faults import FaultModel

Array = NDArray[np.float64]
Ints = NDArray[np.intp]
Bools = NDArray[np.bool_]
Progress = Callable[[int, int], None]
# per earlier tick: every follower's row, the link states, the leader's row, the leader links
History = deque[tuple[Array, NDArray[np.int8], Array, Bools]]

SKIN = 0.25  # the Verlet list holds the pairs within (1 + SKIN) r_bar

# The fault kinds this engine models (world / leader process faults exist only in distributed
# runs, in this engine as in the reference).
SUPPORTED_FAULTS = (
    "cut",
    "leader_cut",
    "loss",
    "burst",
    "partition",
    "delay",
    "noise",
    "kill",
    "freeze",
    "restart",
)


class BatchUnsupported(UserError):
    """The scenario uses something the batch engine does not model (exit code 2)."""


def unsupported(scenario: Scenario) -> str | None:
    """None when the batch engine runs this scenario exactly; else why not (a short sentence)."""
    for f in scenario.faults:
        if f.kind in ("kill", "freeze", "restart") and f.role != "agent":
            continue  # world / leader process faults: distributed runs only (as in the reference)
        if f.kind not in SUPPORTED_FAULTS:
            return (
                f"fault kind {f.kind!r} (faults.{f.index + 1}) is not supported by the batch engine"
            )
    return None


def _slots(scenario: Scenario) -> tuple[Ints, Ints, Bools]:
    """Per follower, its graph neighbours sorted by id as slots: (index (N, D), edge (N, D),
    valid)."""
    n = scenario.n
    edges = scenario.topology.edges
    nbrs: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    for e, (a, b) in enumerate(edges):
        nbrs[a - 1].append((b - 1, e))
        nbrs[b - 1].append((a - 1, e))
    deg = max((len(x) for x in nbrs), default=0)
    idx = np.zeros((n, deg), dtype=np.intp)
    edge = np.zeros((n, deg), dtype=np.intp)
    valid = np.zeros((n, deg), dtype=bool)
    for i, row in enumerate(nbrs):
        row.sort()
        for s, (j, e) in enumerate(row):
            idx[i, s], edge[i, s], valid[i, s] = j, e, True
        idx[i, len(row) :] = i
    return idx, edge, valid


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------


def run_batch(scenario: Scenario, progress: Progress | None = None) -> ReferenceOutcome:
    """The reference run, every follower at once: same trajectory, events and abort as
    ``run_reference``. Raises :class:`BatchUnsupported` for a scenario it cannot run exactly."""
    reason = unsupported(scenario)
    if reason is not None:
        raise BatchUnsupported(
            f"{scenario.source}: {reason}; use the scalar engine (--engine scalar)"
        )
    law = scenario.law
    run = scenario.run
    n, m = scenario.n, scenario.dim
    ticks, dt = run.ticks, run.dt
    abort = run.on_agent_loss == "abort"
    deadline = run.loss_deadline_s
    integrate = integrator(run.integrator)
    edges = list(scenario.topology.edges)
    ea = np.array([e[0] - 1 for e in edges], dtype=np.intp)
    eb = np.array([e[1] - 1 for e in edges], dtype=np.intp)
    faults = FaultModel(scenario.faults, edges, n, dt, run.seed)
    max_delay = faults.max_delay
    history: History = deque(maxlen=max_delay)
    hears = np.array([i in scenario.topology.leader_links for i in scenario.ids])
    nb_idx, nb_edge, nb_valid = _slots(scenario)
    offsets = BatchOffsets(scenario)
    leader = LeaderCore(scenario)
    sensing = Sensing(law.r_bar, skin=SKIN * law.r_bar)
    no_rows = (np.zeros(0, dtype=np.intp), np.zeros((0, m)), np.zeros((0, m)))
    no_delays = (np.zeros((0, 2), dtype=np.intp), np.zeros((0, 6 * m)))

    p = np.array([f.p for f in scenario.followers], dtype=np.float64).reshape(n, m)
    v = np.array([f.v for f in scenario.followers], dtype=np.float64).reshape(n, m)
    p0hat = np.zeros_like(p)
    v0hat = np.zeros_like(v)
    active = np.ones(n, dtype=bool)
    traj = Trajectory.empty(ticks, n, m, edges)
    events: list[dict[str, Any]] = []

    def link_states(k: int) -> tuple[NDArray[np.int8], Bools]:
        """LinkModel.edge_states and leader_up of tick k (the fault streams advance here)."""
        state = np.zeros(len(edges), dtype=np.int8)
        if edges:
            injected = faults.injected_down(k)
            state[~(active[ea] & active[eb])] = LOST
            state[injected] = FAULT
            state[pair_lengths(p, ea, eb) >= law.R_out] = RANGE
        return state, ~faults.leader_down(k)

    def record_state(k: int) -> None:
        traj.t[k] = k * dt
        traj.p[k], traj.v[k] = p, v
        traj.p0hat[k], traj.v0hat[k] = p0hat, v0hat
        traj.p0[k], traj.v0[k] = leader.p0, leader.v0

    def record_links(k: int, state: NDArray[np.int8], leader_up: Bools) -> None:
        traj.link_state[k] = state
        traj.link_up[k] = state == UP
        traj.leader_up[k] = leader_up
        traj.active[k] = active

    def aborted(k: int) -> ReferenceOutcome:
        last = events[-1]
        message = f"follower {last['follower']} lost at tick {k}: {last['cause']}"
        return ReferenceOutcome(trajectory=traj.truncated(k), events=events, aborted=message)

    for k in range(ticks + 1):
        record_state(k)
        if k == ticks:
            state, leader_up = link_states(k)
            record_links(k, state, leader_up)
            break
        # ---- process faults at the tick boundary (simulation/reference.py) ----
        frozen: list[int] = []
        for action in faults.process_actions(k):
            if action.role != "agent" or action.fid is None:
                continue
            fid = action.fid
            if action.kind == "kill" and active[fid - 1]:
                active[fid - 1] = False
                events.append({"k": k, "event": "lost", "follower": fid, "cause": "killed (fault)"})
            elif action.kind == "freeze" and active[fid - 1] and action.duration > deadline:
                frozen.append(fid)
            elif action.kind == "restart" and not active[fid - 1]:
                active[fid - 1] = True
                p0hat[fid - 1] = 0.0  # a fresh estimator
                v0hat[fid - 1] = 0.0
                events.append({"k": k, "event": "rejoin", "follower": fid})
        if abort and events and events[-1]["event"] == "lost":
            return aborted(k)

        # ---- the world: link states, measurements, what crosses each link ----
        state, leader_up = link_states(k)
        tau_p, tau_v, dtau_v = offsets.at(k * law.dt)
        sigma_p, sigma_v = faults.noise_sigmas(k)
        noisy = sigma_p > 0.0 or sigma_v > 0.0
        pm, vm = p, v
        if noisy:
            pm = p + faults.noise(p.shape, sigma_p)
            vm = v + faults.noise(v.shape, sigma_v)
        delays = faults.delays(k) if max_delay else {}
        live = nb_valid & (state[nb_edge] == UP) if edges else nb_valid
        live = live & active[:, np.newaxis]
        delayed = no_delays
        if delays:
            live, delayed = _delayed(live, nb_idx, nb_edge, delays, history, offsets, k, law.dt, m)
        leader_p0, leader_v0 = np.asarray(leader.p0), np.asarray(leader.v0)
        hears_now = hears & leader_up
        lead_lags = faults.leader_delays(k) if max_delay else {}
        if lead_lags:
            leader_p0, leader_v0, hears_now = _delayed_leader(
                np.asarray(leader.p0), np.asarray(leader.v0), hears_now, lead_lags, history, m
            )
        if max_delay:
            history.append(
                (
                    np.concatenate([pm, vm, p0hat, v0hat], axis=1),
                    state.copy(),
                    np.concatenate([np.asarray(leader.p0), np.asarray(leader.v0)]),
                    hears & leader_up,
                )
            )
        record_links(k, state, leader_up)
        sensed = no_rows
        if law.ca or noisy:  # the world senses (and draws the sensing noise) even with CA off
            sensed = _sensed(sensing, p, v, active, faults if noisy else None, sigma_p, sigma_v)
            if not law.ca:
                sensed = no_rows

        # ---- every follower's law, all at once (agent.law_batch) ----
        out = follower_steps(
            BatchInputs(
                p=pm,
                v=vm,
                p0hat=p0hat,
                v0hat=v0hat,
                tau_p=tau_p,
                tau_v=tau_v,
                dtau_v=dtau_v,
                nbr_index=nb_idx,
                nbr_live=live,
                leader_p0=leader_p0,
                leader_v0=leader_v0,
                hears_leader=hears_now,
                sensed_owner=sensed[0],
                sensed_rel_p=sensed[1],
                sensed_rel_v=sensed[2],
                delayed_slots=delayed[0],
                delayed_rows=delayed[1],
            ),
            law,
        )
        u = np.where(active[:, np.newaxis], out.u, 0.0)

        for fid in frozen:
            u[fid - 1] = 0.0
            active[fid - 1] = False
            cause = f"no control within the {deadline:g} s deadline (frozen, fault)"
            events.append({"k": k, "event": "lost", "follower": fid, "cause": cause})
        if abort and frozen:
            return aborted(k)
        traj.u[k] = u
        p, v = integrate(p, v, u, dt)
        p0hat = np.where(active[:, np.newaxis], out.p0hat_next, p0hat)
        v0hat = np.where(active[:, np.newaxis], out.v0hat_next, v0hat)
        traj.u0[k] = leader.advance()
        if progress is not None:
            progress(k + 1, ticks)
    return ReferenceOutcome(trajectory=traj, events=events)


def _delayed(
    live: Bools,
    nb_idx: Ints,
    nb_edge: Ints,
    delays: Mapping[int, int],
    history: History,
    offsets: BatchOffsets,
    k: int,
    dt: float,
    m: int,
) -> tuple[Bools, tuple[Ints, Array]]:
    """Delayed links (WorldCore._delayed_rows, AgentCore.inputs): the slot carries the sender's
    tick k-n data and offsets, and only if the link was up at tick k-n as well as now. Returns
    the live slots and the delayed ones, (i, s) with their rows [p, v, p0hat, v0hat, tau_p,
    tau_v] (``BatchInputs.delayed_slots``, ``delayed_rows``)."""
    live = live.copy()
    slots: list[tuple[int, int]] = []
    rows: list[Array] = []
    for i, s in zip(*np.nonzero(live), strict=False):
        lag = delays.get(int(nb_edge[i, s]), 0)
        if lag == 0:
            continue
        if lag > len(history):
            live[i, s] = False  # no message that old exists yet
            continue
        old_table, old_state, _, _ = history[-lag]
        if old_state[nb_edge[i, s]] != UP:
            live[i, s] = False
            continue
        j = int(nb_idx[i, s])
        tp, tv, _ = offsets.at((k - lag) * dt)
        slots.append((int(i), int(s)))
        rows.append(np.concatenate([old_table[j], tp[j], tv[j]]))
    if not slots:
        return live, (np.zeros((0, 2), dtype=np.intp), np.zeros((0, 6 * m)))
    return live, (np.array(slots, dtype=np.intp), np.array(rows))


def _delayed_leader(
    p0: Array, v0: Array, hears: Bools, lags: Mapping[int, int], history: History, m: int
) -> tuple[Array, Array, Bools]:
    """Delayed leader links (WorldCore._leader_rows): per follower the leader's p0, v0 (N, m)
    its law takes, of tick k-n over a link delayed by n, and whether it hears it (the link up
    at tick k-n as well as now; nothing before tick n)."""
    n = hears.shape[0]
    rows_p = np.tile(p0, (n, 1))
    rows_v = np.tile(v0, (n, 1))
    hears = hears.copy()
    for i, lag in lags.items():
        if not hears[i]:
            continue
        if lag > len(history):
            hears[i] = False
            continue
        _, _, old_row, old_up = history[-lag]
        if not old_up[i]:
            hears[i] = False
            continue
        rows_p[i], rows_v[i] = old_row[:m], old_row[m:]
    return rows_p, rows_v, hears


class Sensing:
    """The pairs within r_bar at every tick, from a Verlet list: the pairs within r_bar + skin,
    found by the grid and kept while no body has moved more than skin / 2 since (then no pair
    outside the list can be within r_bar). Exact: the list only narrows where the distances,
    computed by the reference's formula, are looked at."""

    def __init__(self, r_bar: float, skin: float) -> None:
        self.r_bar = r_bar
        self.skin = skin
        self.ref: Array | None = None
        self.a = self.b = np.zeros(0, dtype=np.intp)

    def pairs(self, p: Array) -> tuple[Ints, Ints]:
        """(i, j), i < j, with ||p_j - p_i|| <= r_bar."""
        if self.ref is None or self.ref.shape != p.shape or self._moved(p) > 0.45 * self.skin:
            self.a, self.b, _ = close_pairs(p, self.r_bar + self.skin)
            self.ref = p.copy()
        near = pair_lengths(p, self.a, self.b) <= self.r_bar
        return self.a[near], self.b[near]

    def _moved(self, p: Array) -> float:
        assert self.ref is not None
        step = p - self.ref
        return float(np.sqrt(np.max(np.sum(step * step, axis=-1)))) if p.shape[0] else 0.0


def _sensed(
    sensing: Sensing,
    p: Array,
    v: Array,
    active: Bools,
    faults: FaultModel | None,
    sigma_p: float,
    sigma_v: float,
) -> tuple[Ints, Array, Array]:
    """What every active follower senses for CA (WorldCore.inboxes): the bodies within r_bar,
    as rows (i, p_j - p_i, v_j - v_i) sorted by (i, j), with the sensing noise when it is on."""
    n = p.shape[0]
    a, b = sensing.pairs(p)
    # Directed pairs (i senses j), sorted by (i, j): the order of the sensed rows.
    src = np.concatenate([a, b])
    J = np.concatenate([b, a])
    keep = active[src]
    src, J = src[keep], J[keep]
    order = np.lexsort((J, src))
    src, J = src[order], J[order]
    rel_p = p[J] - p[src]
    rel_v = v[J] - v[src]
    if faults is not None:
        rel_p, rel_v = _sensing_noise(src, rel_p, rel_v, n, faults, sigma_p, sigma_v)
    return src, rel_p, rel_v


def _sensing_noise(
    src: Ints,
    rel_p: Array,
    rel_v: Array,
    n: int,
    faults: FaultModel,
    sigma_p: float,
    sigma_v: float,
) -> tuple[Array, Array]:
    """The world draws, follower by follower (active ones, by id), rel_p's noise then rel_v's:
    one stream, so one draw of the whole length, cut the same way."""
    m = rel_p.shape[1]
    total = src.shape[0]
    if total == 0:
        return rel_p, rel_v
    z = faults.noise((2 * total * m,), 1.0)
    counts = np.bincount(src, minlength=n)
    start = np.cumsum(counts) - counts  # first pair of each follower
    pos = np.arange(total) - start[src]
    base = 2 * m * start[src]  # where each sensing follower's draws begin
    cols = np.arange(m)
    ip = (base + pos * m)[:, np.newaxis] + cols
    iv = (base + counts[src] * m + pos * m)[:, np.newaxis] + cols
    return rel_p + sigma_p * z[ip], rel_v + sigma_v * z[iv]
