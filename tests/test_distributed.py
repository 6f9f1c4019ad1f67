"""Distributed runs with real processes and real Zenoh sessions on 127.0.0.1.

Every run listens on its own free port (the orchestrator picks one, or the test does when it
must connect its own session). Every wait has a deadline; nothing synchronises by sleeping
(tests poll /proc or block on a queue fed by their own Zenoh subscriber, always with a deadline).
After every test no process of the project is left (``helpers.no_orphans``, autouse here).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import queue
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from formation.contract.keys import Keys
from formation.contract.messages.control import Progress
from formation.contract.messages.lockstep import Clock, encode_nbr, encode_out
from formation.contract.messages.wire import SCHEMA_VERSION, pack
from formation.contract.scenario import load_scenario
from formation.contract.trajectory import Trajectory
from formation.orchestrator.api import run, simulate
from formation.orchestrator.distributed import run_distributed
from formation.simulation.reference import simulate_reference
from formation.transport.options import ZenohOptions
from formation.transport.ports import listen_endpoint
from formation.transport.session import declare_publisher
from tests.helpers import (
    FORMATION,
    ReportingThread,
    alive,
    assert_same_trajectory,
    children_of,
    formation,
    free_port,
    hand_command,
    no_orphans,  # noqa: F401 (autouse: nothing left behind)
    star_port,
    star_session,
    wait_for,
)

METRICS = ("min_pair_distance", "final_pos_error", "max_control_jump")


# --------------------------------------------------------------------------------------------
# (1) equal to the reference
# --------------------------------------------------------------------------------------------


# Every shipped scenario, cut short (faults-partition's window moved into the cut); cp-stress is
# in test_faults.py (CP on and off), faults-crash's kill, restart and freezes there too
# (test_kill_restart_and_freezes_under_continue_equal_the_reference), ring-20 in
# test_generate.py (test_ring_20_distributed_equals_the_reference: its first 2 s, every array,
# every metric, no drop: one run of 22 processes serves both claims), paper-example-1 over its
# full 60 s below (test_cli_run_equals_simulate_over_the_full_60_s: every array, every metric,
# no drop, its ticks/s and start-up; a cut run of it beside that one would claim nothing more).
SHIPPED_SHORT = [
    ("paper-example-2", ["run.T=5"]),
    ("cp-permanent", ["run.T=5"]),
    ("faults-loss", ["run.T=3"]),
    ("faults-partition", ["run.T=2", "faults.1.t0=0.5", "faults.1.t1=1.5"]),
    ("sphere-50-3d", ["run.T=0.3"]),
]
ELSEWHERE = {"cp-stress", "faults-crash", "ring-20", "paper-example-1"}


@pytest.mark.fast
def test_every_shipped_scenario_is_covered_by_an_equality_test() -> None:
    from formation.contract.scenario import shipped_scenarios

    assert set(shipped_scenarios()) == {*ELSEWHERE, *(n for n, _ in SHIPPED_SHORT)}


@pytest.mark.processes
@pytest.mark.parametrize(("name", "overrides"), SHIPPED_SHORT, ids=[n for n, _ in SHIPPED_SHORT])
def test_run_equals_simulate_bit_for_bit(name: str, overrides: list[str]) -> None:
    ref = simulate(name, overrides=overrides)
    res = run(name, overrides=overrides)
    assert_same_trajectory(res.trajectory, ref.trajectory)
    assert res.metrics == ref.metrics
    assert res.info["messages_dropped"] == 0, res.info["messages_dropped_by_cause"]
    assert res.info["ticks_per_s"] > 0 and res.info["startup_s"] > 0
    if name == "faults-partition":  # the moved window does cut the links across it
        assert res.metrics.link_down_edge_ticks["fault"] > 0, res.metrics.link_down_edge_ticks


@pytest.mark.slow
# 6000 ticks of 9 processes beside a `formation simulate`: 22 s alone, past 120 s at load 25-40
@pytest.mark.timeout(300)
def test_cli_run_equals_simulate_over_the_full_60_s(tmp_path: Path) -> None:
    """``formation run paper-example-1`` against ``formation simulate``: 6000 ticks, every array
    at every tick to the bit, and every metric of ``simulate --json`` exactly (the wall time and
    the engine aside)."""
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    run_p = subprocess.Popen(
        [*FORMATION, "run", "paper-example-1", "--json", "--trajectory", str(a)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )  # it records into ./runs/ by default
    sim = formation(
        "simulate", "paper-example-1", "--json", "--trajectory", str(b), timeout_s=240, cwd=tmp_path
    )
    out, err = run_p.communicate(timeout=270)
    assert run_p.returncode == 0, err
    assert sim.returncode == 0, sim.stderr
    got, want = (
        json.loads(out.strip().splitlines()[-1]),
        json.loads(sim.stdout.strip().splitlines()[-1]),
    )
    assert got["ticks"] == want["ticks"] == 6000
    from formation.analysis.metrics import METRIC_KEYS
    from formation.orchestrator.api import BUILD_KEYS, INPUT_KEYS

    metrics = [
        *METRIC_KEYS,
        *INPUT_KEYS,
        *BUILD_KEYS,
        "theorem1",
        "exit_code",
        "error",
    ]  # not how it ran
    assert set(METRICS) <= set(metrics), metrics
    differ = {key: (got.get(key), want[key]) for key in metrics if got.get(key) != want[key]}
    assert not differ, f"run vs simulate: {differ}"
    assert got["messages_dropped"] == 0, got["messages_dropped_by_cause"]
    assert got["ticks_per_s"] > 0 and got["startup_s"] > 0
    ta, tb = Trajectory.load(a), Trajectory.load(b)
    assert ta.p.shape == (6001, 5, 2)
    assert_same_trajectory(ta, tb)


@pytest.mark.fast
def test_assert_same_trajectory_sees_one_ulp_in_any_array() -> None:
    """The shared comparison covers every field of the trajectory, bit for bit: one ulp (or one
    flipped flag) anywhere fails it, naming the array; so does -0.0 for 0.0 and a field only one
    side has."""
    ref = simulate_reference(load_scenario("paper-example-1", ["run.T=0.05"]))
    assert_same_trajectory(ref, copy.deepcopy(ref))
    for name in Trajectory.__dataclass_fields__:
        other = copy.deepcopy(ref)
        flat = getattr(other, name).reshape(-1)  # a view: the arrays are contiguous
        if flat.dtype == np.bool_:
            flat[-1] = not flat[-1]
        elif flat.dtype.kind == "f":
            flat[-1] = np.nextafter(flat[-1], np.inf)
        else:
            flat[-1] += 1
        with pytest.raises(pytest.fail.Exception, match=rf"\b{name}: "):
            assert_same_trajectory(ref, other)
    other = copy.deepcopy(ref)
    assert other.p0hat[0, 0, 0] == 0.0
    other.p0hat[0, 0, 0] = -0.0
    with pytest.raises(pytest.fail.Exception, match="p0hat"):
        assert_same_trajectory(ref, other)
    extra = dataclasses.make_dataclass("Extra", [("extra", np.ndarray)], bases=(Trajectory,))
    with pytest.raises(pytest.fail.Exception, match="extra: only in the second"):
        assert_same_trajectory(ref, extra(**vars(copy.deepcopy(ref)), extra=np.zeros(1)))


# --------------------------------------------------------------------------------------------
# (2) two runs at once
# --------------------------------------------------------------------------------------------


@pytest.mark.processes
def test_two_concurrent_runs_both_equal_the_reference(tmp_path: Path) -> None:
    """Two ``formation run`` at once (different scenarios, even different dimensions): run ids
    keep their keys apart, so neither drops a message and both equal the reference. 500 ticks
    each: both worlds are seen alive at once (asserted), and each run ticks for longer than the
    other takes to start."""
    runs = {"paper-example-1": ["run.T=5"], "paper-example-2": ["run.T=5"]}
    procs = {}
    for name, overrides in runs.items():
        sets = [x for o in overrides for x in ("--set", o)]
        procs[name] = subprocess.Popen(
            [
                *FORMATION,
                "run",
                name,
                *sets,
                "--json",
                "--trajectory",
                str(tmp_path / f"{name}.npz"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=tmp_path,
        )
    # Both must be under way at the same time: two worlds alive together.
    wait_for(
        lambda: all(any(c.role == "world" for c in children_of(p.pid)) for p in procs.values()),
        30,
        "both runs' world processes to be alive at once",
    )
    results = {name: p.communicate(timeout=120) for name, p in procs.items()}
    for name, overrides in runs.items():
        out, err = results[name]
        assert procs[name].returncode == 0, f"{name}: {err}"
        summary = json.loads(out.strip().splitlines()[-1])
        assert summary["messages_dropped"] == 0, (name, summary["messages_dropped_by_cause"])
        ref = simulate_reference(load_scenario(name, overrides))
        assert_same_trajectory(Trajectory.load(tmp_path / f"{name}.npz"), ref)


# --------------------------------------------------------------------------------------------
# (3) bad messages on the run's keys
# --------------------------------------------------------------------------------------------


class Injector(ReportingThread):
    """Connects its own session to the run, waits until the run ticks, then puts bad messages
    on the run's keys (once, at a tick >= ``at_tick``). The run is a star: the injector links to
    the orchestrator, the world and ``agents`` (the endpoints followers 3 and 4 listen on for
    their graph neighbours)."""

    def __init__(
        self, endpoint: str, keys: Keys, dim: int, at_tick: int = 5, agents: tuple[str, ...] = ()
    ) -> None:
        super().__init__("injector")
        self.endpoint, self.keys, self.dim, self.at_tick, self.agents = (
            endpoint,
            keys,
            dim,
            at_tick,
            agents,
        )
        self.sent: list[tuple[str, str]] = []
        self.at: int | None = None

    def _run(self) -> None:
        keys, m = self.keys, self.dim
        q: queue.Queue[tuple[str, str, bytes]] = queue.Queue()
        from formation.orchestrator.access import guest_session_id

        # the guest's session id: the run's listeners drop a stranger's puts
        with star_session(self.endpoint, *self.agents, zid=guest_session_id(keys.run_id)) as s:
            live = s.liveliness().declare_subscriber(
                keys.alive_all,
                lambda smp: q.put(("alive", str(smp.key_expr), str(smp.kind).encode())),
                history=True,
            )
            clock = s.declare_subscriber(
                keys.world_clock, lambda smp: q.put(("clock", "", smp.payload.to_bytes()))
            )
            seen: set[str] = set()
            wanted = {keys.alive("world"), keys.alive("agent", 3), keys.alive("agent", 4)}
            k = -1
            end = time.monotonic() + 60
            while not (wanted <= seen and k >= self.at_tick):
                item = q.get(timeout=max(end - time.monotonic(), 0.001))
                if item[0] == "alive" and item[2].upper().endswith(b"PUT"):
                    seen.add(item[1])
                elif item[0] == "clock":
                    k = Clock.decode(item[2]).k
            self.at = k
            z = [0.0] * m
            bad_version = pack(
                {
                    "ver": SCHEMA_VERSION + 1,
                    "type": "out",
                    "k": k + 2,
                    "seq": 0,
                    "src": 1,
                    "u": [1e6] * m,
                    "p0hat": z,
                    "v0hat": z,
                }
            )
            bad_version_inbox = pack(
                {"ver": 0, "type": "inbox", "k": k + 2, "seq": 0, "src": "world"}
            )
            z3 = np.zeros(m)
            big = z3 + 1e6
            puts = [
                (keys.agent_out(2), b"\xc1 garbage \x00\xff"),  # world: undecodable
                (keys.world_to(3), b"\xc1 garbage \x00\xff"),  # agent 3: undecodable
                (
                    keys.agent_out(99),
                    encode_out(k + 2, 0, 99, big, z3, z3, z3, z3),
                ),  # world: key (agent/99/out is no key of the run's)
                (
                    keys.agent_out(2),
                    encode_out(k + 2, 0, 3, big, z3, z3, z3, z3),
                ),  # world: sender (src != key)
                (keys.agent_out(1), bad_version),  # world: version
                (keys.world_to(4), bad_version_inbox),  # agent 4: version
                # On neighbour 2's key (3 and 4 hear 2), data of the coming ticks from src 5 (also a
                # neighbour of both): agents 3, 4: sender; if either law took it, it would be 1e6
                # off.
                *[(keys.agent_nbr(2), encode_nbr(k + d, 0, 5, big, big, big, big)) for d in (1, 2)],
            ]
            for key, payload in puts:
                pub = declare_publisher(s, key)  # CongestionControl.BLOCK, as the run's own
                pub.put(payload)
                self.sent.append((key, payload[:12].hex()))
                del pub
            del live, clock


@pytest.mark.processes
def test_injected_bad_messages_are_dropped_and_counted_and_change_nothing() -> None:
    """Bad messages on the world's, a follower's and a neighbour's keys, among them data on
    neighbour 2's key whose src is not 2: each dropped and counted by the process it reached, for
    its cause, and no law ever sees one (the run equals the reference, and no follower went
    without a neighbour's datum)."""
    from tests.helpers import proc_info

    overrides = ["run.T=10"]
    scenario = load_scenario("paper-example-1", overrides)
    port = star_port()
    endpoint = listen_endpoint(port)
    injectors: list[Injector] = []

    def on_started(pids: list[int], keys: Keys) -> None:
        # followers 3 and 4 listen for their neighbours 5 (the orchestrator handed them the
        # endpoints on their command lines): the injector links to them there
        listens = {}
        for pid in pids:
            info = proc_info(pid)
            argv = info.argv if info is not None else ()
            if "formation.agent" in argv and "--listen" in argv:
                listens[argv[argv.index("--id") + 1]] = argv[argv.index("--listen") + 1]
        inj = Injector(endpoint, keys, scenario.dim, agents=(listens["3"], listens["4"]))
        inj.start()
        injectors.append(inj)

    outcome = run_distributed(
        scenario, zenoh=ZenohOptions(listen=(endpoint,)), on_started=on_started
    )
    (inj,) = injectors
    inj.join(timeout=30)
    assert not inj.is_alive(), "the injector did not finish"
    assert inj.error is None, f"the injector failed: {inj.error!r}"
    assert inj.at is not None and inj.at < scenario.run.ticks - 100, inj.at
    info = outcome.info
    world = info["world_dropped"]
    total = info["messages_dropped_by_cause"]
    agents = {cause: total[cause] - world.get(cause, 0) for cause in total}
    # Each one dropped exactly once by the process it was meant for (the two on neighbour 2's
    # key by both followers that hear 2), for its cause.
    assert world == {"key": 1, "sender": 1, "undecodable": 1, "version": 1}, info
    assert {c: n for c, n in agents.items() if n} == {
        "undecodable": 1,
        "version": 1,
        "sender": 4,
    }, info
    assert len(inj.sent) == 8 and info["messages_dropped"] == 10, info
    assert_same_trajectory(outcome.trajectory, simulate_reference(scenario))
    assert info["unheard_by_cause"] == {} and info["network_drops"] == {}, info


# --------------------------------------------------------------------------------------------
# (4) join timeouts
# --------------------------------------------------------------------------------------------


@pytest.mark.processes
@pytest.mark.parametrize(
    "role_args", [["agent", "--id", "1"], ["leader"], ["world"]], ids=["agent", "leader", "world"]
)
def test_a_process_without_its_orchestrator_exits_3_naming_it(role_args: list[str]) -> None:
    endpoint = listen_endpoint(free_port())  # nobody listens there
    start = time.monotonic()
    res = formation(
        *role_args,
        "--run",
        "nobody-here-1",
        "--connect",
        endpoint,
        "--join-timeout",
        "1",
        timeout_s=30,
    )
    took = time.monotonic() - start
    assert res.returncode == 3, (res.returncode, res.stderr)
    assert "orchestrator" in res.stderr and endpoint in res.stderr, res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    assert 1.0 <= took < 15, took


@pytest.mark.processes
def test_run_with_a_tiny_join_timeout_exits_3_naming_the_missing(tmp_path: Path) -> None:
    res = formation(
        "run",
        "paper-example-1",
        "--no-record",
        "--join-timeout",
        "0.05",
        timeout_s=60,
        cwd=tmp_path,
    )
    assert res.returncode == 3, (res.returncode, res.stderr)
    assert "not joined after 0.05 s" in res.stderr, res.stderr
    for name in ("world", "leader", "agent 1", "agent 5"):
        assert name in res.stderr, res.stderr
    assert "endpoints tried: tcp/127.0.0.1:" in res.stderr, res.stderr
    # nobody was refused (tests/test_security.py: when one is); a forked child may have tried
    # and said so itself ("cannot connect within 0.05 s: ... the Zenoh session was refused": a
    # handshake cut by its own deadline), so only the orchestrator's hint is looked for
    assert "were refused meanwhile" not in res.stderr, res.stderr
    # Recording (the default), the recorder is the first process waited for.
    res = formation("run", "paper-example-1", "--join-timeout", "0.05", timeout_s=60, cwd=tmp_path)
    assert res.returncode == 3, (res.returncode, res.stderr)
    assert "0.05 s" in res.stderr and "recorder" in res.stderr, res.stderr


@pytest.mark.processes
def test_a_follower_that_cannot_link_to_its_neighbours_stops_the_run_at_join_naming_both(
    tmp_path: Path,
) -> None:
    """Follower 5 started by hand with only the orchestrator's and the world's endpoints (not its
    neighbours' 3 and 4, which the run hands out): it joins the world, but no neighbour link comes
    up; the run stops at join with exit 3, one line naming both followers of a link. Deadlines
    for a loaded machine (16 s each): the followers give up on their neighbours' links at three
    quarters of theirs, from their own start, a quarter of it (4 s) before the run's."""
    port = star_port()
    endpoint = listen_endpoint(port)
    run_id = f"nolink-{os.getpid()}-{int(time.monotonic() * 1000) % 100000}"
    run_p = subprocess.Popen(
        [
            *FORMATION,
            "run",
            "paper-example-1",
            "--set",
            "run.T=1",
            "--run-id",
            run_id,
            "--listen",
            endpoint,
            "--manual",
            "5",
            "--join-timeout",
            "16",
            "--no-record",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    said: list[str] = []
    printed = hand_command(run_p, said)  # for its session id: the run lets in only its own
    zid = printed[printed.index("--zenoh-set") + 1]
    hand = subprocess.Popen(
        [
            *FORMATION,
            "agent",
            "--id",
            "5",
            "--run",
            run_id,
            "--connect",
            endpoint,
            "--connect",
            listen_endpoint(port + 1),
            "--zenoh-set",
            zid,
            "--no-gossip",
            "--join-timeout",
            "16",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _, rest = run_p.communicate(timeout=60)
        err = "\n".join(said) + "\n" + rest
        _, hand_err = hand.communicate(timeout=30)
    finally:
        for p in (run_p, hand):
            if p.poll() is None:
                p.kill()
                p.communicate(timeout=10)
    assert run_p.returncode == 3, err
    lines = [
        ln
        for ln in err.strip().splitlines()
        if "waiting up to" not in ln and not ln.startswith("  ") and "the processes' logs" not in ln
    ]
    assert "Traceback" not in err and len(lines) == 1, err
    assert re.search(
        r"followers (3 and 5|5 and 3|4 and 5|5 and 4) cannot hear each other", lines[0]
    ), lines[0]
    assert hand.returncode == 3 and "cannot hear each other" in hand_err, hand_err


# --------------------------------------------------------------------------------------------
# (5) Ctrl-C and SIGTERM
# --------------------------------------------------------------------------------------------


def _wait_ticking(endpoint: str, deadline_s: float) -> int:
    """Block (with a deadline) until the run on ``endpoint`` reports progress past tick 0 (the
    world's progress: the run is a star, so we link to the world too, beside the orchestrator)."""
    q: queue.Queue[bytes] = queue.Queue()
    with star_session(endpoint) as s:
        sub = s.declare_subscriber(
            "formation/*/world/progress", lambda smp: q.put(smp.payload.to_bytes())
        )
        end = time.monotonic() + deadline_s
        while True:
            try:
                k = Progress.decode(q.get(timeout=max(end - time.monotonic(), 0.001))).k
            except queue.Empty:
                pytest.fail(f"no progress from the run on {endpoint} within {deadline_s:g} s")
            if k > 0:
                del sub
                return k


def _run_roles(pid: int) -> list[str]:
    return sorted(c.role for c in children_of(pid) if c.role in ("world", "leader", "agent"))


@pytest.mark.processes
@pytest.mark.parametrize(
    ("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["SIGINT", "SIGTERM"]
)
def test_a_signal_stops_the_run_and_every_child(sig: int, code: int, tmp_path: Path) -> None:
    endpoint = listen_endpoint(star_port())
    p = subprocess.Popen(
        [*FORMATION, "run", "paper-example-1", "--listen", endpoint],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        cwd=tmp_path,
    )
    try:
        wait_for(
            lambda: _run_roles(p.pid) == ["agent"] * 5 + ["leader", "world"],
            30,
            "the run's world, leader and 5 followers to appear",
        )
        _wait_ticking(endpoint, 30)
        pids = [c.pid for c in children_of(p.pid)]  # the recorder too, when it records
        start = time.monotonic()
        os.killpg(p.pid, sig)  # what a terminal's Ctrl-C does: the orchestrator's process group
        # the deadline of its exit holds on a loaded machine; how soon it came is asserted below
        _, err = p.communicate(timeout=60)
        took = time.monotonic() - start
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate(timeout=5)
    assert p.returncode == code, (p.returncode, err)
    assert "Traceback" not in err, err
    assert took < 2.0 + 1.5, f"took {took:.2f} s to stop"
    survivors = [pid for pid in pids if alive(pid)]
    assert survivors == [], f"children still alive after the orchestrator exited: {survivors}"


# --------------------------------------------------------------------------------------------
# formation bench (a smoke test: it runs and reports; the figures are docs/benchmarks.md's)
# --------------------------------------------------------------------------------------------


@pytest.mark.fast
@pytest.mark.parametrize("n", [5, 20, 50])
def test_bench_grid_formations_are_valid_connected_scenarios(n: int) -> None:
    from formation.contract.scenario import scenario_from_dict
    from formation.orchestrator.bench import grid_scenario_dict

    sc = scenario_from_dict(grid_scenario_dict(n, 100))
    assert sc.n == n and sc.run.ticks == 100 and sc.topology.leader_links == (1,)
    assert len(sc.topology.edges) >= n - 1  # validation also checked it is connected


@pytest.mark.processes
def test_bench_runs_the_floor_and_a_real_run_and_prints_one_json_line() -> None:
    res = formation("bench", "--n", "2", "--ticks", "60", "--json", timeout_s=120)
    assert "Traceback" not in res.stderr, res.stderr
    assert res.returncode == 0, res.stderr
    line = json.loads(res.stdout.strip().splitlines()[-1])
    assert line["n"] == [2]
    for key in (
        "ticks_per_s",
        "floor_ticks_per_s",
        "neighbour_floor_ticks_per_s",
        "ratio",
        "neighbour_ratio",
        "startup_s",
        "agent_rss_mb",
    ):
        assert (line[key]["2"] or 0) > 0, (key, line[key], line)
    assert "nbr floor" in res.stdout and "neighbour floor (60 ticks)" in res.stderr
    assert "floor ticks/s" in res.stdout
