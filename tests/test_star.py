"""The run is a star, not a mesh (orchestrator/network.py, docs/architecture.md, start-up).

Unit tests of the network plan and the Zenoh options, and real runs that count each follower's
established TCP connections (its socket inodes in /proc/<pid>/fd looked up in /proc/net/tcp*):
a follower holds links to the orchestrator and to the world only (and to the recorder when the
run is recorded), whatever N.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import os
import socket
from pathlib import Path

import pytest

from formation.contract.errors import UserError
from formation.contract.hosts import Host, Inventory
from formation.orchestrator.network import plan_network
from formation.orchestrator.placement import Placement
from formation.transport.diagnosis import diagnose
from formation.transport.options import (
    CONNECT_RETRY,
    ZenohOptions,
    add_zenoh_args,
    options_from_args,
)
from tests.helpers import config_value, free_port, no_orphans, star_port  # noqa: F401  (no_orphans is an autouse fixture)

# --------------------------------------------------------------------------------------------
# transport/options.py: --no-gossip
# --------------------------------------------------------------------------------------------


def parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_zenoh_args(p)
    p.add_argument("--join-timeout", type=float, default=None)
    return p.parse_args(list(argv))


@pytest.mark.fast
def test_no_gossip_flag_round_trips_and_turns_gossip_off() -> None:
    on = options_from_args(parse("--connect", "tcp/127.0.0.1:1"))
    assert on.gossip and "--no-gossip" not in on.as_args()
    assert config_value(on, "scouting/gossip/enabled") is None  # Zenoh's default (on)
    off = options_from_args(parse("--connect", "tcp/127.0.0.1:1", "--no-gossip"))
    assert not off.gossip
    assert options_from_args(parse(*off.as_args())) == off
    assert config_value(off, "scouting/gossip/enabled") is False
    assert config_value(off, "listen/endpoints") == []  # nobody could learn of a random listener
    listening = ZenohOptions(listen=("tcp/127.0.0.1:5",), gossip=False)
    assert config_value(listening, "listen/endpoints") == ["tcp/127.0.0.1:5"]


@pytest.mark.fast
def test_a_process_with_a_join_deadline_retries_fast() -> None:
    opts = options_from_args(parse("--connect", "tcp/127.0.0.1:1", "--join-timeout", "4"))
    assert config_value(opts, "connect/retry") == CONNECT_RETRY
    assert config_value(opts, "connect/timeout_ms") == 4000


@pytest.mark.fast
def test_diagnose_names_only_the_endpoint_that_does_not_answer() -> None:
    with socket.socket() as up:
        up.bind(("127.0.0.1", 0))
        up.listen()
        good = f"tcp/127.0.0.1:{up.getsockname()[1]}"
        bad = f"tcp/127.0.0.1:{free_port()}"
        text = diagnose(ZenohOptions(connect=(good, bad), connect_timeout_s=2.0), "Timeout!")
    assert f"nothing answers at {bad}" in text, text
    assert good not in text, text


# --------------------------------------------------------------------------------------------
# orchestrator/network.py: plan_network
# --------------------------------------------------------------------------------------------


@pytest.mark.fast
def test_default_plan_is_a_star_on_127_0_0_1() -> None:
    plan = plan_network(ZenohOptions(lease_ms=2000), Placement())
    assert plan.star
    (orch,) = plan.own.listen
    (world,) = plan.world_listen
    assert (
        orch.startswith("tcp/127.0.0.1:") and world.startswith("tcp/127.0.0.1:") and orch != world
    )
    assert not plan.own.gossip
    w = plan.options("world")
    assert w.listen == (world,) and w.connect == (orch,) and not w.gossip
    for role, fid in (("leader", None), ("agent", 1), ("agent", 5)):
        o = plan.options(role, fid)
        assert o.connect == (orch, world) and o.listen == () and not o.gossip and o.lease_ms == 2000
    cmd = plan.manual_command("RUN", 3, 10)
    assert f"--connect {orch} --connect {world}" in cmd and "--no-gossip" in cmd
    assert "--lease-ms" not in cmd and "--listen" not in cmd  # (no edges given: no neighbour links)


@pytest.mark.fast
def test_neighbours_are_linked_directly_the_lower_id_listening() -> None:
    """paper-example-1's edges 1-2, 1-3, 2-3, 2-4, 3-5, 4-5: 1, 2, 3, 4 listen for their
    higher-id neighbours, who connect to them; a hand-started follower gets the same endpoints."""
    edges = [(1, 2), (1, 3), (2, 3), (2, 4), (3, 5), (4, 5)]
    # (--manual needs --listen: 127.0.0.1 here, for a follower started by hand on this machine)
    listen = (f"tcp/127.0.0.1:{free_port()}",)
    plan = plan_network(
        ZenohOptions(lease_ms=2000, listen=listen), Placement(manual_flag=(3,)), edges=edges
    )
    hubs = (*plan.own.listen, *plan.world_listen)
    ep = plan.neighbour_listen
    assert sorted(ep) == [1, 2, 3, 4] and len(set(ep.values())) == 4
    assert all(e.startswith("tcp/127.0.0.1:") for e in ep.values())
    want = {1: (), 2: (ep[1],), 3: (ep[1], ep[2]), 4: (ep[2],), 5: (ep[3], ep[4])}
    for i in range(1, 6):
        o = plan.options("agent", i)
        assert o.connect == (*hubs, *want[i]), i
        assert o.listen == ((ep[i],) if i in ep else ()), i
    cmd = plan.manual_command("RUN", 3, 10)
    assert f"--connect {ep[1]} --connect {ep[2]}" in cmd and f"--listen {ep[3]}" in cmd
    # a fixed orchestrator port: on another host the orchestrator's port + 2 + id, here a free one
    home = Host("lab1", "10.0.0.1", local=True)
    inventory = Inventory(
        machines={"lab1": home, "lab2": Host("lab2", "10.0.0.2")},
        world="lab1",
        leader="lab1",
        followers={1: "lab2", 2: "lab2"},
        port=7447,
    )
    fixed = plan_network(ZenohOptions(), Placement(inventory), edges=edges)
    assert (
        fixed.neighbour_listen[1] == "tcp/10.0.0.2:7450"
        and fixed.neighbour_listen[2] == "tcp/10.0.0.2:7451"
    )
    assert (
        fixed.neighbour_listen[3].startswith("tcp/10.0.0.1:")
        and fixed.neighbour_listen[3] != "tcp/10.0.0.1:7452"
    )


@pytest.mark.fast
def test_two_hand_started_neighbours_on_unknown_machines_are_one_clear_error() -> None:
    home = Host("lab1", "10.0.0.1", local=True)
    inventory = Inventory(
        machines={"lab1": home},
        world="lab1",
        leader="lab1",
        followers={3: "manual", 5: "manual"},
        port=7447,
    )
    with pytest.raises(
        UserError, match="followers 3 and 5 are graph neighbours and both started by hand"
    ):
        plan_network(ZenohOptions(), Placement(inventory), edges=[(1, 3), (3, 5)])
    # one of them alone: it connects to its neighbour, which listens on its host
    plan = plan_network(
        ZenohOptions(),
        Placement(dataclasses.replace(inventory, followers={3: "manual"})),
        edges=[(1, 3), (3, 5)],
    )
    assert sorted(plan.neighbour_listen) == [1, 5]  # (on the home host: free ports)
    # both on a machine with manual = true: started by hand, at an address the plan knows
    lab3 = Host("lab3", "10.0.0.3", manual=True)
    on_lab3 = dataclasses.replace(
        inventory, machines={"lab1": home, "lab3": lab3}, followers={3: "lab3", 5: "lab3"}
    )
    plan3 = plan_network(ZenohOptions(), Placement(on_lab3), edges=[(1, 3), (3, 5)])
    assert plan3.manual == (3, 5) and plan3.neighbour_listen[3] == "tcp/10.0.0.3:7452"
    assert plan3.options("agent", 5).connect[-1] == "tcp/10.0.0.3:7452"
    assert "--listen tcp/10.0.0.3:7452" in plan3.manual_command("R", 3, 10)
    assert plan.options("agent", 3).listen == ()
    assert plan.options("agent", 3).connect[-2:] == (
        plan.neighbour_listen[1],
        plan.neighbour_listen[5],
    )


@pytest.mark.fast
def test_recorded_star_the_recorder_listens_and_everyone_connects_to_it() -> None:
    plan = plan_network(ZenohOptions(listen=("tcp/0.0.0.0:7447",)), Placement(), recorder=True)
    assert plan.world_listen == ("tcp/0.0.0.0:7448",)  # beside a fixed port: reachable, predictable
    assert plan.recorder_listen == ("tcp/0.0.0.0:7449",)
    rec = plan.options("recorder")
    assert rec.listen == ("tcp/0.0.0.0:7449",)
    assert rec.connect == ("tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448")
    assert plan.options("world").connect == ("tcp/127.0.0.1:7447",)
    assert plan.options("agent", 2).connect == (
        "tcp/127.0.0.1:7447",
        "tcp/127.0.0.1:7448",
        "tcp/127.0.0.1:7449",
    )


@pytest.mark.fast
def test_connect_only_keeps_todays_behaviour() -> None:
    plan = plan_network(ZenohOptions(connect=("tcp/10.0.0.9:7447",)), Placement())
    assert not plan.star and plan.own.gossip and plan.own.listen == ()
    for role in ("world", "leader", "agent", "recorder"):
        o = plan.options(role, 1)
        assert o.connect == ("tcp/10.0.0.9:7447",) and o.gossip and o.listen == ()


@pytest.mark.processes
def test_placement_with_tls_world_on_the_home_address_children_listen_nowhere(
    tmp_path: Path,
) -> None:
    from formation.orchestrator.certs import make_certs

    make_certs(str(tmp_path), ["lab1=10.0.0.1", "lab2=10.0.0.2"])
    home = Host("lab1", "10.0.0.1", local=True)
    inventory = Inventory(
        machines={"lab1": home, "lab2": Host("lab2", "10.0.0.2")},
        world="lab1",
        leader="lab1",
        followers={1: "lab2", 2: "manual"},
        port=7447,
    )
    plan = plan_network(ZenohOptions(tls_dir=str(tmp_path)), Placement(inventory))
    assert plan.own.listen == ("tls/10.0.0.1:7447",) and plan.own.tls_host == "lab1"
    assert plan.world_listen == ("tls/10.0.0.1:7448",)
    w = plan.options("world")
    assert w.listen == ("tls/10.0.0.1:7448",) and w.tls_host == "lab1"
    remote = plan.options("agent", 1)
    assert remote.connect == ("tls/10.0.0.1:7447", "tls/10.0.0.1:7448")
    assert remote.listen == () and remote.tls_host == "lab2"
    assert config_value(remote, "listen/endpoints") == []
    assert plan.manual == (2,)
    assert "--connect tls/10.0.0.1:7447 --connect tls/10.0.0.1:7448" in plan.manual_command(
        "R", 2, 10
    )


@pytest.mark.fast
def test_a_taken_port_beside_the_orchestrator_is_one_clear_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        with pytest.raises(UserError, match=f"port {taken} .*world's.*in use"):
            plan_network(ZenohOptions(listen=(f"tcp/127.0.0.1:{taken - 1}",)), Placement())


# --------------------------------------------------------------------------------------------
# real runs: who holds links to whom
# --------------------------------------------------------------------------------------------


def tcp_peers(pid: int) -> list[int]:
    """The remote ports of the established TCP connections of a process."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = []
    for table in ("tcp", "tcp6"):
        path = Path(f"/proc/{pid}/net/{table}")
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "01" and f[9] in inodes:  # ESTABLISHED, one of its sockets
                ports.append(int(f[2].rsplit(":", 1)[1], 16))
    return sorted(ports)


def _endpoint_port(argv: tuple[str, ...], flag: str) -> list[int]:
    return [int(b.rsplit(":", 1)[1]) for a, b in itertools.pairwise(argv) if a == flag]


@pytest.mark.processes
@pytest.mark.parametrize("recorded", [False, True])
def test_followers_link_only_to_the_hubs_and_their_graph_neighbours(
    recorded: bool, tmp_path: Path
) -> None:
    """Each follower holds exactly one TCP link to the orchestrator, the world (and the recorder)
    and one to each of its graph neighbours: to the neighbour's listener when the neighbour has
    the lower id, from the neighbour otherwise; none to any other follower."""
    from formation.orchestrator.api import run, simulate
    from formation.orchestrator.recording import RecordOptions
    from tests.helpers import assert_same_trajectory, proc_info

    port = star_port()
    seen: dict[str, list[int]] = {}
    argv: dict[str, tuple[str, ...]] = {}
    pids: list[int] = []

    def on_running(keys: object, startup_s: float) -> None:  # tick 0 has started: everyone joined
        seen["world"] = tcp_peers(pids[0])
        seen["leader"] = tcp_peers(pids[1])
        for i, pid in enumerate(pids[2:], start=1):
            seen[f"agent {i}"] = tcp_peers(pid)
            info = proc_info(pid)
            argv[f"agent {i}"] = info.argv if info is not None else ()

    # paced at real time (the world's --pace): every process is still there when tick 0 is seen
    record = RecordOptions(path=tmp_path / "run.mcap" if recorded else None, speed=1.0)
    res = run(
        "paper-example-1",
        overrides=["run.T=3"],
        zenoh=ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)),
        on_started=lambda p, keys: pids.extend(p),
        on_running=on_running,
        record=record,
    )
    hubs = [port, port + 1] + ([port + 2] if recorded else [])
    assert seen["leader"] == hubs, (
        f"the leader links to ports {seen['leader']}, expected only {hubs}"
    )
    topology = res.scenario.topology
    listen = {i: _endpoint_port(argv[f"agent {i}"], "--listen") for i in range(1, 6)}
    for i in range(1, 6):
        lower = [j for j in topology.neighbours(i) if j < i]
        higher = [j for j in topology.neighbours(i) if j > i]
        assert listen[i] == ([] if not higher else listen[i][:1]), (i, listen)
        to_listeners = sorted(hubs + [listen[j][0] for j in lower])
        known = set(hubs) | {p for ps in listen.values() for p in ps}
        outgoing = sorted(p for p in seen[f"agent {i}"] if p in known)
        incoming = [p for p in seen[f"agent {i}"] if p not in known]  # a neighbour's ephemeral port
        assert outgoing == to_listeners, f"agent {i} links to {outgoing}, expected {to_listeners}"
        assert len(incoming) == len(higher), (
            f"agent {i}: {len(incoming)} links in, neighbours {higher} connect"
        )
    # the world: its link to the orchestrator, and (remote ports of) the 6 that connected to it
    assert port in seen["world"] and len(seen["world"]) == 1 + 6 + (1 if recorded else 0), seen[
        "world"
    ]
    ref = simulate("paper-example-1", overrides=["run.T=3"])
    assert_same_trajectory(res.trajectory, ref.trajectory)
    if recorded:
        assert res.info["messages_lost"] == 0, res.info
        assert res.info["recording_complete"], res.info


@pytest.mark.processes
def test_a_hand_started_follower_with_only_the_orchestrators_endpoint_is_told_about_the_world(
    tmp_path: Path,
) -> None:
    """The old way to start a follower by hand (one --connect) cannot reach the world in a star:
    it says so in one line, with exit code 3, instead of only 'not joined'."""
    import subprocess
    import uuid

    from tests.helpers import FORMATION, wait_for

    port = star_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run_id = f"hand-{uuid.uuid4().hex[:8]}"
    run = subprocess.Popen(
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
            "3",
            "--join-timeout",
            "30",
            "--no-record",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    try:
        wait_for(
            lambda: _listening(port) and _listening(port + 1),
            30,
            "the run's orchestrator and world to listen",
        )
        agent = subprocess.run(
            [
                *FORMATION,
                "agent",
                "--id",
                "3",
                "--run",
                run_id,
                "--connect",
                endpoint,
                "--no-gossip",
                "--join-timeout",
                "2",
            ],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
    finally:
        run.terminate()
        run.communicate(timeout=60)
    assert agent.returncode == 3, agent.stderr
    lines = agent.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in agent.stderr, agent.stderr
    assert (
        "waiting for the world" in lines[0] and "connect to the world's endpoint too" in lines[0]
    ), lines[0]


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


@pytest.mark.fast
def test_planned_listen_ports_are_below_the_ephemeral_range() -> None:
    """Every port the plan chooses for a process to listen on later (the orchestrator's, the
    world's, the recorder's, each neighbour link's) lies below the kernel's ephemeral range,
    from which the OS takes the local port of every outgoing connection: none of the run's own
    connections can take one before its listener starts (an N = 50 run once failed so)."""
    low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    edges = [(i, j) for i in range(1, 21) for j in range(i + 1, 21) if j - i <= 3]
    for _ in range(5):
        plan = plan_network(ZenohOptions(), Placement(), recorder=True, edges=edges)
        endpoints = [
            *plan.own.listen,
            *plan.world_listen,
            *plan.recorder_listen,
            *plan.neighbour_listen.values(),
        ]
        ports = [int(ep.rsplit(":", 1)[1]) for ep in endpoints]
        assert len(ports) == 3 + 20 - 1 and len(set(ports)) == len(ports), (
            ports
        )  # (follower 20 listens for no one)
        assert all(1024 <= p < low for p in ports), (low, sorted(ports))
