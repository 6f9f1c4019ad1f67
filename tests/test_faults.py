"""Communication faults and crashes: the link model, CP under range cuts, injected faults that
reproduce bit for bit and equal the reference, dead and frozen processes that never hang a run.

Real processes, real Zenoh on 127.0.0.1; every wait has a deadline; no orphans.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from formation.analysis.metrics import estimator_errors, tracking_errors
from formation.contract.errors import RunFailed
from formation.orchestrator import run, simulate
from tests.helpers import ProcWatch, assert_same_trajectory

FORMATION = [sys.executable, "-m", "formation.cli"]


# ---- process helpers ---------------------------------------------------------------------------


def processes_of(run_id: str) -> list[int]:
    """Pids of live processes whose command line names this run id."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().split(b"\0")
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        if stat.rsplit(")", 1)[-1].split()[0] == "Z":
            continue  # a zombie is dead, only not yet reaped
        if run_id.encode() in cmd and int(entry.name) != os.getpid():
            out.append(int(entry.name))
    return out


def wait_for(predicate, timeout: float, what: str, period: float = 0.02):
    """Poll ``predicate`` until it returns a truthy value, or fail naming what was awaited."""
    end = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > end:
            pytest.fail(f"waited {timeout:g} s for {what}")
        time.sleep(period)


def child_pid(run_id: str, role_args: list[str]) -> int | None:
    for pid in processes_of(run_id):
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if all(a in cmd for a in role_args):
            return pid
    return None


def wait_running(proc: subprocess.Popen[str], timeout: float = 30.0) -> list[str]:
    """Read the run's stderr until its "running" line (tick 0 has started), with a deadline."""
    import queue
    import threading

    lines: queue.Queue[str | None] = queue.Queue()

    def pump() -> None:
        for line in proc.stderr:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=pump, daemon=True).start()
    seen = []
    end = time.monotonic() + timeout
    while True:
        try:
            line = lines.get(timeout=max(end - time.monotonic(), 0.01))
        except queue.Empty:
            pytest.fail(f"no 'running' line within {timeout:g} s; stderr so far: {seen}")
        if line is None:
            pytest.fail(f"the run ended before it was running: {seen}")
        seen.append(line)
        if ": running (startup" in line:
            proc._lines = lines  # the rest of stderr, for the test to read
            return seen


def rest_of_stderr(proc: subprocess.Popen[str], timeout: float) -> str:
    """Wait for the run to exit and return what it printed on stderr after 'running'."""
    proc.wait(timeout=timeout)
    out = []
    while True:
        line = proc._lines.get(timeout=30)
        if line is None:
            return "".join(out)
        out.append(line)


def start_run(args: list[str], run_id: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [*FORMATION, "run", *args, "--run-id", run_id, "--json", "--no-record"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def assert_no_orphans(run_id: str, timeout: float = 30.0) -> None:
    wait_for(lambda: not processes_of(run_id), timeout, f"every process of run {run_id} to exit")


def new_id(tag: str) -> str:
    return f"test-{tag}-{uuid.uuid4().hex[:8]}"


def last_json(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


def assert_stopped_for(watch: ProcWatch, role: str, fid: int | None, duration: float) -> None:
    """The process of that role (and follower id) was seen stopped (state T) once, for about
    ``duration``: the true stop lies inside the samples that bracket it, and it lasts at least the
    duration (SIGCONT comes a timer's duration after SIGSTOP; 50 ms are left for the stop to take
    effect in a process that waits for a CPU); the thaw may come late under load."""
    found = watch.find(role, fid)
    assert len(found) == 1, f"{role} {fid or ''}: {len(found)} processes seen"
    stops = found[0].intervals("T")
    assert len(stops) == 1, (
        f"{role} {fid or ''} was seen stopped {len(stops)} times: {found[0].changes}"
    )
    before, first_in, last_in, after = stops[0]
    gap = f"(sampled every {watch.max_gap_s * 1000:.1f} ms at worst)"
    assert after - before >= duration - 0.05, f"stopped for at most {after - before:.3f} s {gap}"
    assert last_in - first_in <= duration + 0.25, (
        f"stopped for at least {last_in - first_in:.3f} s {gap}"
    )


def loop_wall_s(res) -> float:
    """The distributed run's tick loop, tick 0 to the last (the world's own clock)."""
    return res.scenario.run.ticks / res.info["ticks_per_s"]


# ---- CP under the range model ---------------------------------------------------------------


# cp-stress's range cuts (without CP) all fall in its first 5 s (ticks 134 to 385; 876 edge-ticks,
# the whole run's): the distributed runs are cut there. Over the full 60 s (the links back in
# range, the formation recovered): tests/test_claims.py, test_claim6_cp_stress, on the reference.
CP_STRESS_CUT = ["run.T=5"]


@pytest.mark.processes
def test_cp_stress_distributed_range_cuts_without_cp_and_none_with_cp():
    without = run("cp-stress", overrides=["control.cp=false", *CP_STRESS_CUT])
    with_cp = run("cp-stress", overrides=CP_STRESS_CUT)
    # Both equal the reference to the bit, every array and every metric.
    for res, overrides in ((without, ["control.cp=false"]), (with_cp, [])):
        ref = simulate("cp-stress", overrides=[*overrides, *CP_STRESS_CUT])
        assert_same_trajectory(res.trajectory, ref.trajectory)
        assert res.metrics == ref.metrics, (overrides, res.metrics, ref.metrics)
        assert res.info["messages_dropped"] == 0, res.info["messages_dropped_by_cause"]
    m0, m1 = without.metrics, with_cp.metrics
    assert m0.out_of_range_edge_ticks > 0, (
        f"without CP no link was ever cut (max link {m0.max_link_length:.2f})"
    )
    assert m0.link_down_edge_ticks["range"] == m0.out_of_range_edge_ticks
    assert m1.out_of_range_edge_ticks == 0, (
        f"with CP {m1.out_of_range_edge_ticks} edge-ticks were cut"
    )
    assert m1.collision_ticks == 0, f"with CP {m1.collision_ticks} collision ticks"
    assert m1.max_link_length < 39.0, f"with CP the longest link was {m1.max_link_length:.3f}"
    # the cuts are early and short: by the end of the cut run every link is back in range
    assert without.trajectory.link_up[-1].all(), "without CP some link is still cut at the end"
    assert m0.max_link_length > 39.0 > m1.max_link_length


@pytest.mark.slow
def test_cp_permanent_cut_without_cp_kept_with_cp():
    without = simulate("cp-permanent", overrides=["control.cp=false"])
    with_cp = simulate("cp-permanent")
    ep0, _ = tracking_errors(without.trajectory, without.scenario)
    ep1, _ = tracking_errors(with_cp.trajectory, with_cp.scenario)
    link = without.trajectory.link_up[:, 1]  # the edge 2-3
    last_up = int(np.flatnonzero(link)[-1])
    dt = without.scenario.run.dt
    # It breaks in the first second, comes back briefly while follower 3 swings, and from ~6 s on
    # it never comes back: follower 3 is on its own for the rest of the run.
    assert last_up * dt < 10.0, f"without CP the link 2-3 was still up at {last_up * dt:.2f} s"
    assert int(np.count_nonzero(~link)) > 0.8 * link.size
    assert with_cp.trajectory.link_up[:, 1].all(), "with CP the link 2-3 was cut"
    assert without.metrics.final_pos_error > 10 * with_cp.metrics.final_pos_error, (
        f"final position error without CP {without.metrics.final_pos_error:.2f}, "
        f"with CP {with_cp.metrics.final_pos_error:.2f}"
    )
    assert ep0[-1, 2] > 50 > ep1[-1, 2] + 45, (
        f"follower 3's error: {ep0[-1, 2]:.2f} vs {ep1[-1, 2]:.2f}"
    )


# ---- injected link faults: determinism and equality with the reference ------------------------

LINK_FAULTS = [
    "cut link=1-2 t0=0.5 t1=1",
    "leader_cut follower=1 t0=0.8 t1=1.2",
    "loss link=all p=0.2 t0=1 t1=1.5",
    "burst link=2-4 p_good_to_bad=0.1 p_bad_to_good=0.3",
    "partition group=4,5 t0=1.5 t1=2",
    "delay link=3-5 ticks=3 t0=0.2 t1=2.5",
    "noise sigma_p=0.01 sigma_v=0.01 t0=2.5 t1=2.8",
    # the symmetric grammar's forms (docs/faults.md, targets): the world applies them
    "delay link=all,leader ticks=2 t0=1.3 t1=2.0",
    "loss link=leader,2-4 p=0.5 t0=2.9",
    "cut link=all t0=2.8 t1=2.85",
]


@pytest.mark.slow
def test_seeded_random_faults_reproduce_bit_for_bit_and_depend_on_the_seed():
    a = simulate("faults-loss", overrides=["run.T=10"])
    b = simulate("faults-loss", overrides=["run.T=10"])
    c = simulate("faults-loss", overrides=["run.T=10", "run.seed=8"])
    assert_same_trajectory(a.trajectory, b.trajectory)
    assert a.metrics.link_down_edge_ticks["fault"] > 0
    assert not np.array_equal(a.trajectory.link_state, c.trajectory.link_state), (
        "another seed, same losses"
    )
    # About 30 % of the edge-ticks (plus the bursts on 1-2) are lost.
    share = a.metrics.link_down_edge_ticks["fault"] / a.trajectory.link_state.size
    assert 0.25 < share < 0.45, f"{share:.3f} of the edge-ticks were lost"


@pytest.mark.processes
def test_distributed_run_equals_reference_with_every_link_fault(tmp_path):
    overrides = ["run.T=3"]
    ref = simulate("paper-example-2", overrides=overrides, faults=LINK_FAULTS)
    dist = run("paper-example-2", overrides=overrides, faults=LINK_FAULTS)
    assert_same_trajectory(ref.trajectory, dist.trajectory)
    down = dist.metrics.link_down_edge_ticks
    assert down["fault"] > 0 and down == ref.metrics.link_down_edge_ticks
    assert (
        not dist.trajectory.leader_up[80:120, 0].any()
        and dist.trajectory.leader_up[120:290, 0].all()
        and not dist.trajectory.leader_up[290:, 0].all()
    )
    assert dist.info["messages_dropped"] == 0


@pytest.mark.processes
def test_same_seed_same_trajectory_file_twice(tmp_path):
    files = []
    for n in range(2):
        path = tmp_path / f"run{n}.npz"
        proc = subprocess.run(
            [
                *FORMATION,
                "run",
                "faults-loss",
                "--set",
                "run.T=2",
                "--json",
                "--no-record",
                "--trajectory",
                str(path),
            ],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        assert proc.returncode == 0, proc.stderr
        files.append(np.load(path))
    for name in files[0].files:
        if name == "meta":  # the file's scenario and events, and its run's id (each run its own)
            first, second = (
                {k: v for k, v in json.loads(str(f[name])).items() if k != "run_id"} for f in files
            )
            assert first == second
            continue
        assert np.array_equal(files[0][name], files[1][name]), f"{name} differs between two runs"


@pytest.mark.slow
def test_partition_estimates_diverge_then_reconverge():
    res = simulate("faults-partition", overrides=["run.T=30"])
    err = estimator_errors(res.trajectory)
    dt = res.scenario.run.dt
    before = err[int(9 / dt) : int(10 / dt), 3].max()
    during = err[int(10 / dt) : int(20 / dt), 3].max()
    after = err[int(25 / dt) :, 3].max()
    assert during > 3 * before, (
        f"follower 4's estimate did not diverge: {before:.3f} -> {during:.3f}"
    )
    assert after < 0.5 * during, (
        f"follower 4's estimate did not re-converge: {during:.3f} -> {after:.3f}"
    )
    item = res.metrics.estimator_reconverge_s[0]
    times = item["reconverge_s"]
    assert times["4"] is not None and times["5"] is not None, item
    assert 0 < times["4"] < 5, f"re-convergence of follower 4 took {times['4']} s"


# ---- dead and frozen processes ----------------------------------------------------------------


@pytest.mark.processes
def test_kill_fault_under_abort_ends_the_run_with_code_4_and_the_message():
    run_id = new_id("kill-abort")
    proc = start_run(
        ["paper-example-1", "--set", "run.T=20", "--fault", "kill follower=3 t=1"], run_id
    )
    try:
        _out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 4, err
    assert "follower 3 lost at tick 100: killed (fault)" in err, err
    assert "Traceback" not in err
    assert_no_orphans(run_id)


@pytest.mark.processes
def test_kill_by_hand_abort_stops_every_child_promptly_and_continue_completes():
    """Abort: follower 2 killed by hand while the run goes. Its loss is noticed by its
    liveliness token (not a tick's deadline), the world aborts (exits), and from then every
    child is gone within the orchestrator's stop (SIGTERM, ``stop_all``'s grace, SIGKILL). The
    times are /proc's (``ProcWatch``): the world's last sample alive to the last child's first
    sample gone, so the span measured is never shorter than the true one; the bound is the stop's
    own, plus a second for the orchestrator to see the world's exit on a loaded machine."""
    import inspect

    from formation.orchestrator.launch import Launcher

    grace_s = inspect.signature(Launcher.stop_all).parameters["grace_s"].default
    run_id = new_id("hand-abort")
    proc = start_run(["paper-example-1", "--set", "run.T=600"], run_id)
    try:
        with ProcWatch(proc.pid) as watch:
            wait_running(proc)
            os.kill(child_pid(run_id, ["formation.agent", "--id", "2"]), signal.SIGKILL)
            err = rest_of_stderr(proc, timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 4, err
    assert "follower 2 lost at tick" in err and "liveliness" in err, err
    (world,) = watch.find("world")
    children = list(watch.seen.values())
    gone = [w.gone_at for w in children if w.gone_at is not None]
    assert len(gone) == len(children), children
    stopped_s = max(gone) - world.last_alive
    bound_s = grace_s + 1.0 + watch.max_gap_s
    assert stopped_s <= bound_s, (
        f"the children took {stopped_s:.2f} s to be gone after the world's abort "
        f"(bound {bound_s:.2f} s: stop_all's grace {grace_s:g} s + 1 s)"
    )
    assert_no_orphans(run_id)

    # continue: the run completes without follower 2
    run_id = new_id("hand-continue")
    proc = start_run(
        ["paper-example-1", "--set", "run.T=5", "--set", "run.on_agent_loss=continue"], run_id
    )
    try:
        wait_running(proc)
        os.kill(child_pid(run_id, ["formation.agent", "--id", "2"]), signal.SIGKILL)
        err = rest_of_stderr(proc, timeout=120)
        out = proc.stdout.read()
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    summary = last_json(out)
    assert summary["ticks_done"] == 500
    lost = summary["followers_lost"]
    assert lost and lost[0]["follower"] == 2, summary
    assert_no_orphans(run_id)


@pytest.mark.processes
def test_kill_restart_and_freezes_under_continue_equal_the_reference():
    overrides = ["run.T=4", "run.on_agent_loss=continue", "run.loss_deadline_s=0.5"]
    faults = [
        "kill follower=4 t=1",
        "restart follower=4 t=1.5",
        "freeze follower=2 t=2 duration=0.1",  # shorter than the deadline: only slows
        "freeze follower=5 t=3 duration=1.5",  # longer: lost at that tick
    ]
    ref = simulate("paper-example-1", overrides=overrides, faults=faults)
    dist = run("paper-example-1", overrides=overrides, faults=faults)
    assert_same_trajectory(ref.trajectory, dist.trajectory)
    lost = [(x["follower"], x["tick"]) for x in dist.metrics.followers_lost]
    assert lost == [(4, 100), (5, 300)], dist.metrics.followers_lost
    assert "frozen" in dist.metrics.followers_lost[1]["cause"]
    assert [(x["follower"], x["tick"]) for x in dist.metrics.followers_rejoined] == [(4, 150)]
    assert not dist.trajectory.active[120, 3] and dist.trajectory.active[160, 3]
    # The lost follower's body drifts with zero input.
    assert np.all(dist.trajectory.u[300:, 4] == 0.0)


# One run, two freezes shorter than the loss deadline, one after the other: the leader's (it holds
# the world 17-32 ticks ahead: docs/architecture.md) at t = 0.5 for 0.6 s, follower 3's at t = 1
# for 0.3 s. Each test below asserts on its own process; neither freeze changes a number.
SHORT_FREEZES = ["freeze role=leader t=0.5 duration=0.6", "freeze follower=3 t=1 duration=0.3"]
SHORT_FREEZE_SETS = ["run.T=2", "run.loss_deadline_s=1.5"]


@pytest.fixture(scope="module")
def short_freezes():
    """The run with ``SHORT_FREEZES``, watched from outside (``ProcWatch``), and the plain
    reference."""
    plain = simulate("paper-example-1", overrides=SHORT_FREEZE_SETS)
    with ProcWatch(os.getpid()) as watch:  # the run's processes are this process's children
        frozen = run("paper-example-1", overrides=SHORT_FREEZE_SETS, faults=SHORT_FREEZES)
    return plain, frozen, watch


@pytest.mark.processes
def test_short_freeze_only_slows_the_run(short_freezes):
    """Seen from outside: follower 3's process stopped (/proc state T) for the freeze's 0.3 s,
    the tick loop at least that long; and not a number changed."""
    plain, frozen, watch = short_freezes
    assert_same_trajectory(plain.trajectory, frozen.trajectory)
    assert frozen.metrics.followers_lost == []
    assert_stopped_for(watch, "agent", 3, 0.3)
    for fid in (1, 2, 4, 5):
        assert watch.find("agent", fid)[0].intervals("T") == [], f"follower {fid} was stopped too"
    assert loop_wall_s(frozen) >= 0.3 - 0.01, f"the tick loop took {loop_wall_s(frozen):.3f} s"


@pytest.mark.processes
def test_freeze_past_the_deadline_under_abort_is_a_loss():
    with pytest.raises(RunFailed) as info:
        run(
            "paper-example-1",
            overrides=["run.T=5", "run.loss_deadline_s=0.5"],
            faults=["freeze follower=3 t=1 duration=2"],
        )
    assert info.value.exit_code == 4
    assert "follower 3 lost at tick 100" in str(info.value) and "frozen" in str(info.value)


@pytest.mark.processes
def test_a_frozen_leader_running_ahead_only_slows_the_run(short_freezes):
    """The leader holds the world 17-32 ticks ahead (docs/architecture.md): a freeze shorter than
    the deadline costs time, never a number, even when the world runs out of leader states."""
    plain, frozen, watch = short_freezes
    assert_same_trajectory(plain.trajectory, frozen.trajectory)
    assert frozen.info["messages_dropped"] == 0
    assert_stopped_for(watch, "leader", None, 0.6)
    # the world cannot finish before the thawed leader sends the last states
    assert loop_wall_s(frozen) >= 0.6 - 0.01, f"the tick loop took {loop_wall_s(frozen):.3f} s"


@pytest.mark.processes
def test_a_killed_leader_stops_the_run_at_once_however_far_ahead_it_was():
    with pytest.raises(RunFailed) as info:
        run("paper-example-1", overrides=["run.T=20"], faults=["kill role=leader t=1"])
    assert info.value.exit_code == 1
    message = str(info.value)
    assert "the leader left at tick" in message and "its process is gone" in message, message
    # its liveliness token: at tick 100 (+ the few ticks a token takes), not 32 ticks later
    tick = int(message.split("the leader left at tick ")[1].split()[0])
    assert 100 <= tick < 132, message


@pytest.mark.processes
def test_killing_the_world_or_the_orchestrator_leaves_no_orphans():
    for victim in ("world", "orchestrator"):
        run_id = new_id(f"kill-{victim}")
        proc = start_run(["paper-example-1", "--set", "run.T=600"], run_id)
        try:
            wait_running(proc)
            pid = proc.pid if victim == "orchestrator" else child_pid(run_id, ["formation.world"])
            os.kill(pid, signal.SIGKILL)
            if victim == "world":
                err = rest_of_stderr(proc, timeout=60)
                assert proc.returncode not in (0, None), err
                assert "the world exited" in err, err
            assert_no_orphans(run_id)
        finally:
            proc.kill()
            proc.wait(timeout=5)


@pytest.mark.processes
def test_bad_fault_flag_is_one_clear_line():
    proc = subprocess.run(
        [*FORMATION, "simulate", "--fault", "cut link=1-4 t0=1"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "formation: error: --fault 'cut link=1-4 t0=1': link: 1-4 is not a link of the topology"
    ]
