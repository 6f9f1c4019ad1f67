"""Every fault kind does what docs/faults.md says, seen in what it changes.

* Link faults (cut, leader_cut, loss, burst, partition): the link states of the trajectory, down
  ("fault") exactly inside their windows and up outside them.
* delay and noise: what the followers' laws took, against the true trajectory. The reference shows
  every inbox with the neighbours' rows that reached the law (``run_reference(on_inboxes=...)``);
  a recorded distributed run has them in its MCAP log (the world's inboxes and the neighbours'
  data they let through, rebuilt as ``replay --verify`` does: ``analysis.verify.law_inputs``). A
  delayed row is the sender's data of exactly n ticks before; the noise's sigma is estimated
  from the sensed-minus-true residual.
* Each of these faults alone, against a fault-free run: nothing differs before its first effect,
  and the run changes at that very tick.
* Process faults, from outside the run: /proc (the follower's pid, its death, its stopped state,
  the new pid of a restart) and the exit status the orchestrator reaped (-9 for a SIGKILL). The
  world's own "lost" mark is not taken as evidence of anything.

Real processes, real Zenoh on 127.0.0.1; every wait has a deadline; no orphans.
"""

from __future__ import annotations

import json
import math
import subprocess
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation.analysis.verify import law_inputs
from formation.contract.keys import Keys
from formation.contract.messages.lockstep import INBOX
from formation.contract.messages.wire import unpack
from formation.contract.scenario import Scenario, load_scenario
from formation.contract.trajectory import Trajectory
from formation.orchestrator import run, simulate
from formation.simulation.reference import run_reference
from formation.transport.ports import listen_endpoint
from tests.helpers import (  # noqa: F401  (no_orphans is an autouse fixture)
    FORMATION,
    ProcWatch,
    assert_no_project_processes,
    assert_same_trajectory,
    no_orphans,
    star_port,
    star_session,
)

SCENARIO = "paper-example-1"  # edges 1-2, 1-3, 2-3, 2-4, 3-5, 4-5; follower 1 hears the leader
OVERRIDES = ["run.T=4"]  # dt = 0.01: 400 ticks
TICKS = 400

# One fault of each kind that acts on links or sensing, in windows (ticks [start, end)) that do
# not overlap, so each one's effect is on its own.
# (Noise comes first: later on no two followers are within r_bar, so nothing is sensed for CA.)
NOISE = "noise sigma_p=0.05 sigma_v=0.02 t0=0.2 t1=1.4"
CUT = "cut link=1-2 t0=1.5 t1=1.8"
PARTITION = "partition group=4,5 t0=1.9 t1=2.2"
LOSS = "loss link=all p=0.3 t0=2.3 t1=2.7"
BURST = "burst link=2-4 p_good_to_bad=0.2 p_bad_to_good=0.3 t0=2.8 t1=3.2"
LEADER_CUT = "leader_cut follower=1 t0=3.3 t1=3.5"
DELAY = "delay link=3-5 ticks=3 t0=3.6 t1=3.9"
FAULTS = {
    "noise": NOISE,
    "cut": CUT,
    "partition": PARTITION,
    "loss": LOSS,
    "burst": BURST,
    "leader_cut": LEADER_CUT,
    "delay": DELAY,
}
WINDOW = {
    "noise": (20, 140),
    "cut": (150, 180),
    "partition": (190, 220),
    "loss": (230, 270),
    "burst": (280, 320),
    "leader_cut": (330, 350),
    "delay": (360, 390),
}
LOSS_P, DELAY_TICKS, DELAY_LINK = 0.3, 3, (3, 5)
SIGMA_P, SIGMA_V = 0.05, 0.02

Boxes = dict[int, list[Any]]  # tick -> per follower (index id-1): its Inbox, or None


# --------------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------------


def reference(faults: list[str]) -> tuple[Scenario, Trajectory, Boxes]:
    sc = load_scenario(SCENARIO, OVERRIDES, faults)
    boxes: Boxes = {}
    out = run_reference(sc, on_inboxes=lambda k, inboxes: boxes.__setitem__(k, list(inboxes)))
    assert out.aborted is None
    return sc, out.trajectory, boxes


def log_inboxes(path: Path, n: int, dim: int) -> Boxes:
    """The inboxes of a recorded run as the followers' laws took them: the world's world/to/<i>
    messages with the neighbours' data (from their outs) that they let through."""
    boxes = law_inputs(str(path))
    assert all(len(row) == n for row in boxes.values())
    return boxes


def inbox_values(box: Any) -> tuple[Any, ...]:
    """What a follower's law uses of an inbox, as plain floats (the seq number aside)."""
    if box is None:
        return (None,)

    def rows(xs: Any) -> tuple[tuple[float, ...], ...]:
        return tuple(tuple(float(x) for x in r) for r in xs)

    return (
        box.k,
        tuple(map(float, box.p)),
        tuple(map(float, box.v)),
        rows(box.nbrs),
        rows(box.ca_rows),
        None if box.leader is None else tuple(map(float, box.leader)),
        tuple(box.delayed),
    )


@pytest.fixture(scope="module")
def clean() -> Trajectory:
    return reference([])[1]


@pytest.fixture(scope="module")
def ref_all() -> tuple[Scenario, Trajectory, Boxes]:
    return reference(list(FAULTS.values()))


@pytest.fixture(scope="module")
def dist_all(tmp_path_factory: pytest.TempPathFactory) -> tuple[Trajectory, Boxes, dict[str, Any]]:
    """The same faults in a distributed run, recorded (the log holds every inbox sent)."""
    path = tmp_path_factory.mktemp("effects") / "run.mcap"
    run_id = f"test-effects-{uuid.uuid4().hex[:8]}"
    res = run(
        SCENARIO, overrides=OVERRIDES, faults=list(FAULTS.values()), record=path, run_id=run_id
    )
    assert_no_project_processes(run_id=run_id)
    assert res.info["messages_lost"] == 0 and res.info["messages_dropped"] == 0, res.info
    return res.trajectory, log_inboxes(path, res.scenario.n, res.scenario.dim), res.info


def both(ref_all: Any, dist_all: Any, which: str) -> tuple[Trajectory, Boxes]:
    return (ref_all[1], ref_all[2]) if which == "reference" else (dist_all[0], dist_all[1])


# --------------------------------------------------------------------------------------------
# The checks
# --------------------------------------------------------------------------------------------


def first_difference(a: Trajectory, b: Trajectory) -> int | None:
    """The first tick k whose step differs between two runs: its link states, its controls, or
    the states it leads to (row k+1). None if the runs are equal."""
    firsts = []
    for name in Trajectory.__dataclass_fields__:
        if name == "edges":
            continue
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, name
        off = np.flatnonzero([rx.tobytes() != ry.tobytes() for rx, ry in zip(x, y, strict=False)])
        if off.size:
            shift = 1 if name in ("t", "p", "v", "p0hat", "v0hat", "p0", "v0") else 0
            firsts.append(int(off[0]) - shift)
    return min(firsts) if firsts else None


def edge_index(traj: Trajectory, a: int, b: int) -> int:
    return [tuple(e) for e in traj.edges.tolist()].index((a, b))


def check_link_states(traj: Trajectory) -> None:
    """Each link fault downs its links ("fault", 2) exactly inside its window; all else is up."""
    state = traj.link_state
    assert state.shape == (TICKS + 1, 6)
    assert set(np.unique(state).tolist()) <= {0, 2}, (
        "a link went down for another cause (range, lost)"
    )
    assert np.array_equal(traj.link_up, state == 0)
    allowed = np.zeros(state.shape, dtype=bool)  # where an injected fault may down a link
    required = np.zeros(state.shape, dtype=bool)  # where one must
    s, e = WINDOW["cut"]
    required[s:e, edge_index(traj, 1, 2)] = True
    s, e = WINDOW["partition"]
    for a, b in ((2, 4), (3, 5)):  # the edges with exactly one end in {4, 5}
        required[s:e, edge_index(traj, a, b)] = True
    allowed |= required
    s, e = WINDOW["loss"]
    allowed[s:e, :] = True
    s, e = WINDOW["burst"]
    allowed[s:e, edge_index(traj, 2, 4)] = True
    stray = np.argwhere((state != 0) & ~allowed)
    assert stray.size == 0, f"links down outside every window (tick, edge): {stray[:5].tolist()}"
    missing = np.argwhere((state != 2) & required)
    assert missing.size == 0, (
        f"links up inside a cut or partition window (tick, edge): {missing[:5].tolist()}"
    )
    # loss: each edge-tick of the window is down with probability p, independently (5 sigma)
    s, e = WINDOW["loss"]
    draws = state[s:e].size
    down = int(np.count_nonzero(state[s:e] == 2))
    spread = 5 * math.sqrt(draws * LOSS_P * (1 - LOSS_P))
    assert abs(down - LOSS_P * draws) <= spread, (
        f"loss p={LOSS_P}: {down} of {draws} edge-ticks down"
    )
    # burst: the link spends some ticks in its bad state (down), not all
    s, e = WINDOW["burst"]
    column = state[s:e, edge_index(traj, 2, 4)]
    assert 0 < np.count_nonzero(column == 2) < column.size, column.tolist()
    # leader_cut: follower 1 does not hear the leader exactly inside its window
    s, e = WINDOW["leader_cut"]
    expect = np.ones(traj.leader_up.shape, dtype=bool)
    expect[s:e, 0] = False
    assert np.array_equal(traj.leader_up, expect), np.argwhere(traj.leader_up != expect)[
        :5
    ].tolist()


def neighbour_row(traj: Trajectory, k: int, j: int) -> tuple[float, ...]:
    """Follower j's row as its neighbours get it at tick k: [j, p, v, p0hat, v0hat] (true
    values)."""
    return (
        float(j),
        *traj.p[k, j - 1].tolist(),
        *traj.v[k, j - 1].tolist(),
        *traj.p0hat[k, j - 1].tolist(),
        *traj.v0hat[k, j - 1].tolist(),
    )


def check_delay(traj: Trajectory, boxes: Boxes, reference_at: Trajectory | None = None) -> None:
    """Inside the window each end of the delayed link gets the other's row of exactly n ticks
    before, marked as delayed, and only if the link was up then as well as now; outside it, the
    current row. Other neighbours' rows are current. Checked on every tick outside the noise's
    window (whose rows are measured, not true). ``reference_at``: a run equal to this one before
    the window (the fault-free one), whose rows at k - n the window's first n ticks must match."""
    start, end = WINDOW["delay"]
    n = DELAY_TICKS
    link = edge_index(traj, *DELAY_LINK)
    noisy = range(*WINDOW["noise"])
    for k in range(TICKS):
        if k in noisy:
            continue
        lag = n if start <= k < end else 0
        up = traj.link_state[k, link] == 0 and traj.link_state[k - lag, link] == 0
        for recv, send in (DELAY_LINK, DELAY_LINK[::-1]):
            box = boxes[k][recv - 1]
            rows = {int(r[0]): tuple(map(float, r)) for r in box.nbrs}
            if not up:
                assert send not in rows, (
                    f"tick {k}: follower {recv} got a row from {send} over a down link"
                )
                continue
            assert send in rows, f"tick {k}: follower {recv} got no row from {send}"
            assert rows[send] == neighbour_row(traj, k - lag, send), (
                f"tick {k}: follower {recv}'s row of {send} is not its tick {k - lag} data"
            )
            if reference_at is not None and lag and k - lag < start:
                assert rows[send] == neighbour_row(reference_at, k - lag, send), k
            assert tuple(box.delayed) == (((send, n),) if lag else ()), (k, box.delayed)
            for j, row in rows.items():
                if j != send:
                    assert row == neighbour_row(traj, k, j), (
                        f"tick {k}: {recv}'s row of {j} is not current"
                    )


def assert_gaussian(residual: np.ndarray, sigma: float, what: str) -> None:
    """``residual`` holds M samples of N(0, sigma^2) noise: its mean square matches sigma^2
    within 5 standard errors (var(s^2) = 2 sigma^4 / M) and its mean 0 within 5 sigma / sqrt(M)."""
    x = residual.ravel()
    m = x.size
    assert m >= 500, f"{what}: only {m} samples"
    ratio = float(np.mean(x * x)) / sigma**2
    assert abs(ratio - 1.0) <= 5 * math.sqrt(2.0 / m), (
        f"{what}: sigma estimated {math.sqrt(ratio) * sigma:.4g} from {m} samples, "
        f"the fault's is {sigma:g}"
    )
    assert abs(float(np.mean(x))) <= 5 * sigma / math.sqrt(m), f"{what}: mean {np.mean(x):.3g}"


def check_noise(traj: Trajectory, boxes: Boxes, r_bar: float) -> None:
    """What a follower senses of itself (and reports) is the truth plus N(0, sigma^2) noise inside
    the window and exactly the truth outside; the same for what it senses of the others (CA).
    The CA sensing set is chosen on the true distances."""
    start, end = WINDOW["noise"]
    own_p, own_v, rel_p, rel_v = [], [], [], []
    for k in range(TICKS):
        inside = start <= k < end
        p, v = traj.p[k], traj.v[k]
        dist = np.sqrt(((p[np.newaxis] - p[:, np.newaxis]) ** 2).sum(axis=-1))
        for i, box in enumerate(boxes[k]):
            dp, dv = np.subtract(box.p, p[i]), np.subtract(box.v, v[i])
            sensed = np.array(box.ca_rows).reshape(-1, 1 + 2 * p.shape[1])
            js = sensed[:, 0].astype(int) - 1
            near = [j for j in range(len(p)) if j != i and dist[i, j] <= r_bar]
            assert js.tolist() == near, (
                f"tick {k}: follower {i + 1} senses {js + 1}, within r_bar: {near}"
            )
            sp = sensed[:, 1 : 1 + p.shape[1]] - (p[js] - p[i])
            sv = sensed[:, 1 + p.shape[1] :] - (v[js] - v[i])
            if inside:
                own_p.append(dp)
                own_v.append(dv)
                rel_p.append(sp.ravel())
                rel_v.append(sv.ravel())
            else:
                assert not dp.any() and not dv.any(), (
                    f"tick {k}: follower {i + 1}'s own state is noisy"
                )
                assert not sp.any() and not sv.any(), (
                    f"tick {k}: follower {i + 1}'s sensed rows are noisy"
                )
            # its neighbours get what it measured of itself
            for row in box.nbrs:
                j = int(row[0])
                if j not in dict(box.delayed):
                    assert list(row[1 : 1 + 2 * p.shape[1]]) == [
                        *boxes[k][j - 1].p,
                        *boxes[k][j - 1].v,
                    ], (k, i, j)
    assert_gaussian(np.concatenate(own_p), SIGMA_P, "own position")
    assert_gaussian(np.concatenate(own_v), SIGMA_V, "own velocity")
    assert_gaussian(np.concatenate(rel_p), SIGMA_P, "sensed relative positions")
    assert_gaussian(np.concatenate(rel_v), SIGMA_V, "sensed relative velocities")


# --------------------------------------------------------------------------------------------
# In the reference: each fault alone against the fault-free run
# --------------------------------------------------------------------------------------------


@pytest.mark.fast
@pytest.mark.parametrize("kind", list(FAULTS))
def test_each_fault_alone_changes_the_run_from_its_first_effect_on(
    kind: str, clean: Trajectory
) -> None:
    _sc, traj, boxes = reference([FAULTS[kind]])
    start, end = WINDOW[kind]
    if kind == "leader_cut":
        effect = int(np.flatnonzero(~traj.leader_up[:, 0])[0])
        assert effect == start and np.count_nonzero(~traj.leader_up) == end - start
    elif kind in ("delay", "noise"):
        effect = start
        assert np.array_equal(traj.link_state, np.zeros_like(traj.link_state))
    else:
        down = np.flatnonzero((traj.link_state == 2).any(axis=1))
        assert down.size, f"{kind}: no link was ever down"
        effect = int(down[0])
        assert start <= effect and int(down[-1]) < end, (
            f"{kind}: links down at ticks {down.tolist()}"
        )
        if kind in ("cut", "partition"):
            assert down.tolist() == list(range(start, end))
    first = first_difference(traj, clean)
    assert first == effect, (
        f"{kind}: the run first differs at tick {first}, the fault acts from {effect}"
    )
    if kind == "delay":
        check_delay(traj, boxes, reference_at=clean)
    if kind == "noise":  # outside its window every inbox holds the true values
        for k in (*range(start), *range(end, TICKS)):
            for i, box in enumerate(boxes[k]):
                assert (
                    list(box.p) == traj.p[k, i].tolist() and list(box.v) == traj.v[k, i].tolist()
                ), (k, i)


@pytest.mark.fast
def test_every_fault_together_leaves_the_run_alone_before_the_first(
    ref_all: Any, clean: Trajectory
) -> None:
    assert first_difference(ref_all[1], clean) == min(start for start, _end in WINDOW.values())


# --------------------------------------------------------------------------------------------
# Every link fault, delay and noise at once: the reference and a distributed run
# --------------------------------------------------------------------------------------------


@pytest.mark.processes
def test_the_distributed_run_got_the_reference_inboxes(ref_all: Any, dist_all: Any) -> None:
    _sc, ref, ref_boxes = ref_all
    traj, boxes, _info = dist_all
    assert_same_trajectory(traj, ref)
    assert sorted(boxes) == sorted(ref_boxes) == list(range(TICKS))
    for k in range(TICKS):
        for i in range(len(ref_boxes[k])):
            assert inbox_values(boxes[k][i]) == inbox_values(ref_boxes[k][i]), (
                f"tick {k}, follower {i + 1}"
            )


@pytest.mark.processes
@pytest.mark.parametrize("which", ["reference", "distributed"])
def test_link_faults_down_their_links_inside_their_windows_only(
    which: str, ref_all: Any, dist_all: Any
) -> None:
    check_link_states(both(ref_all, dist_all, which)[0])


@pytest.mark.processes
@pytest.mark.parametrize("which", ["reference", "distributed"])
def test_a_delayed_link_carries_the_data_of_n_ticks_before(
    which: str, ref_all: Any, dist_all: Any
) -> None:
    check_delay(*both(ref_all, dist_all, which))


@pytest.mark.processes
@pytest.mark.parametrize("which", ["reference", "distributed"])
def test_noise_has_the_fault_sigma_inside_its_window_and_none_outside(
    which: str, ref_all: Any, dist_all: Any
) -> None:
    check_noise(*both(ref_all, dist_all, which), r_bar=ref_all[0].law.r_bar)


# --------------------------------------------------------------------------------------------
# Process faults
# --------------------------------------------------------------------------------------------


@pytest.mark.fast
def test_kill_restart_and_freeze_in_the_reference() -> None:
    """What the reference models (docs/faults.md, tick by tick); the processes are checked below."""
    faults = [
        "kill follower=4 t=1",
        "restart follower=4 t=1.5",
        "freeze follower=2 t=2 duration=1",
        "freeze follower=3 t=2.5 duration=0.2",
    ]
    overrides = ["run.T=3", "run.on_agent_loss=continue", "run.loss_deadline_s=0.5"]
    res = simulate(SCENARIO, overrides=overrides, faults=faults)
    plain = simulate(SCENARIO, overrides=overrides)
    traj = res.trajectory
    assert first_difference(traj, plain.trajectory) == 100
    edges4 = [e for e, (a, b) in enumerate(traj.edges.tolist()) if 4 in (a, b)]
    edges2 = [e for e, (a, b) in enumerate(traj.edges.tolist()) if 2 in (a, b)]
    active4 = np.ones(301, dtype=bool)
    active4[100:150] = False
    assert np.array_equal(traj.active[:, 3], active4)
    assert (traj.link_state[100:150][:, edges4] == 3).all() and (traj.u[100:150, 3] == 0).all()
    # the lost body drifts: p(k+1) = p(k) + v(k) dt, v constant
    assert np.array_equal(traj.v[100:151, 3], np.repeat(traj.v[100:101, 3], 51, axis=0))
    # a long freeze: no control at its tick, lost from the next; a short one changes nothing
    assert traj.active[200, 1] and not traj.active[201:, 1].any() and (traj.u[200:, 1] == 0).all()
    assert (traj.link_state[201:][:, edges2] == 3).all()
    assert traj.active[:, 2].all()
    assert [(x["follower"], x["tick"]) for x in res.metrics.followers_lost] == [(4, 100), (2, 200)]
    assert [(x["follower"], x["tick"]) for x in res.metrics.followers_rejoined] == [(4, 150)]


@pytest.mark.processes
def test_a_kill_is_a_sigkill_at_its_tick_and_a_restart_a_new_process(tmp_path: Path) -> None:
    """``formation run`` paced at real time (10 ms a tick), watched from outside: /proc for the
    pids, this test's own Zenoh subscriber for the ticks (follower 1's inboxes), the orchestrator's
    reaped exit statuses for the signal. The kill is due at tick 100, the restart at tick 150."""
    run_id = f"test-sigkill-{uuid.uuid4().hex[:8]}"
    endpoint = listen_endpoint(star_port())
    faults = ["kill follower=4 t=1", "restart follower=4 t=1.5"]
    overrides = ["run.T=2", "run.on_agent_loss=continue"]
    args = [
        "run",
        SCENARIO,
        "--speed",
        "1",
        "--no-record",
        "--json",
        "--listen",
        endpoint,
        "--run-id",
        run_id,
        "--trajectory",
        str(tmp_path / "t.npz"),
        *[x for o in overrides for x in ("--set", o)],
        *[x for f in faults for x in ("--fault", f)],
    ]
    received: dict[int, float] = {}  # tick -> when this test got follower 1's inbox of it

    def on_inbox(sample: Any) -> None:
        k = unpack(sample.payload.to_bytes(), INBOX)["k"]
        received.setdefault(k, time.monotonic())

    proc = subprocess.Popen(
        [*FORMATION, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        with ProcWatch(proc.pid) as watch, star_session(endpoint) as session:
            sub = session.declare_subscriber(Keys(run_id).world_to(1), on_inbox)
            out, err = proc.communicate(timeout=90)
            del sub
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=5)
    assert proc.returncode == 0, err
    missing = [k for k in (90, 105, 140, 150, 190) if k not in received]
    assert not missing, f"this test's subscriber missed ticks {missing} (got {len(received)} ticks)"
    summary = json.loads(out.strip().splitlines()[-1])
    reaped = summary["processes"]
    fours = watch.find("agent", 4)
    assert len(fours) == 2, f"follower 4's processes: {fours}"
    first, second = fours
    gap = f"(sampled every {watch.max_gap_s * 1000:.1f} ms at worst)"
    # the kill: the first process of follower 4 died by SIGKILL at tick 100. The signal goes out
    # before the world publishes tick 100, but a SIGKILLed process takes a few ms to be gone (its
    # threads and memory torn down): it must be gone within 5 ticks (50 ms) of it. The lower
    # bound leaves 10 ticks for this test's subscriber to lag behind the world.
    assert reaped["agent 4"] == {"pid": first.pid, "exit": -9}, reaped
    assert first.gone_at is not None, "the killed follower's process never went away"
    assert first.gone_at > received[90], f"follower 4's process was gone before tick 90 {gap}"
    assert first.last_alive < received[105], f"follower 4's process was alive after tick 105 {gap}"
    # the restart: a new pid, started with --rejoin at tick 150 (the world waits for its hello
    # before it publishes tick 150), alive to the end
    assert second.pid != first.pid and "--rejoin" in second.argv and "--rejoin" not in first.argv
    assert reaped["agent 4 #2"] == {"pid": second.pid, "exit": 0}, reaped
    # (a forked child joins within tens of ms, so the watcher may first see it up to one
    # sampling gap after the world published tick 150)
    assert received[140] < second.first_seen < received[150] + watch.max_gap_s, (
        f"the new process appeared late or early {gap}"
    )
    assert second.gone_at is None or second.gone_at > received[190]
    for fid in (1, 2, 3, 5):  # nobody else died
        (w,) = watch.find("agent", fid)
        assert w.gone_at is None or w.gone_at > received[190], (
            f"follower {fid} left before tick 190 {gap}"
        )
        assert reaped[f"agent {fid}"] == {"pid": w.pid, "exit": 0}, reaped
    ref = simulate(SCENARIO, overrides=overrides, faults=faults)
    assert_same_trajectory(Trajectory.load(tmp_path / "t.npz"), ref.trajectory)
