"""The run is a star, not a mesh (orchestrator/placement.py, docs/architecture.md, start-up).

Unit tests of the network plan and the Zenoh options, and real runs that count each follower's
established TCP connections (its socket inodes in /proc/<pid>/fd looked up in /proc/net/tcp*):
a follower holds links to the orchestrator and to the world only (and to the recorder when the
run is recorded), whatever N.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
from pathlib import Path

import pytest

from contract.errors import UserError
from contract.hosts import Host, Placement
from orchestrator.placement import plan_network
from tests.helpers import free_port, no_orphans, star_port  # noqa: F401  (no_orphans is an autouse fixture)
from transport.net import (
    CONNECT_RETRY,
    ZenohOptions,
    add_zenoh_args,
    build_config,
    diagnose,
    options_from_args,
)

# --------------------------------------------------------------------------------------------
# transport/net.py: --no-gossip
# --------------------------------------------------------------------------------------------


def parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_zenoh_args(p)
    p.add_argument("--join-timeout", type=float, default=None)
    return p.parse_args(list(argv))


def config_value(opts: ZenohOptions, key: str) -> object:
    conf = json.loads(str(build_config(opts)))
    for part in key.split("/"):
        conf = conf[part]
    return conf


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


def test_a_process_with_a_join_deadline_retries_fast() -> None:
    opts = options_from_args(parse("--connect", "tcp/127.0.0.1:1", "--join-timeout", "4"))
    assert config_value(opts, "connect/retry") == CONNECT_RETRY
    assert config_value(opts, "connect/timeout_ms") == 4000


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
# orchestrator/placement.py: plan_network
# --------------------------------------------------------------------------------------------


def test_default_plan_is_a_star_on_127_0_0_1() -> None:
    plan = plan_network(ZenohOptions(lease_ms=2000), Placement())
    assert plan.star
    (orch,) = plan.own.listen
    (world,) = plan.world_listen
    assert orch.startswith("tcp/127.0.0.1:") and world.startswith("tcp/127.0.0.1:") and orch != world
    assert not plan.own.gossip
    w = plan.options("world")
    assert w.listen == (world,) and w.connect == (orch,) and not w.gossip
    for role, fid in (("leader", None), ("agent", 1), ("agent", 5)):
        o = plan.options(role, fid)
        assert o.connect == (orch, world) and o.listen == () and not o.gossip and o.lease_ms == 2000
    cmd = plan.manual_command("RUN", 3, 10)
    assert f"--connect {orch} --connect {world}" in cmd and "--no-gossip" in cmd
    assert "--lease-ms" not in cmd and "--listen" not in cmd


def test_recorded_star_the_recorder_listens_and_everyone_connects_to_it() -> None:
    plan = plan_network(ZenohOptions(listen=("tcp/0.0.0.0:7447",)), Placement(), recorder=True)
    assert plan.world_listen == ("tcp/0.0.0.0:7448",)  # beside a fixed port: reachable, predictable
    assert plan.recorder_listen == ("tcp/0.0.0.0:7449",)
    rec = plan.options("recorder")
    assert rec.listen == ("tcp/0.0.0.0:7449",)
    assert rec.connect == ("tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448")
    assert plan.options("world").connect == ("tcp/127.0.0.1:7447",)
    assert plan.options("agent", 2).connect == ("tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448", "tcp/127.0.0.1:7449")


def test_connect_only_keeps_todays_behaviour() -> None:
    plan = plan_network(ZenohOptions(connect=("tcp/10.0.0.9:7447",)), Placement())
    assert not plan.star and plan.own.gossip and plan.own.listen == ()
    for role in ("world", "leader", "agent", "recorder"):
        o = plan.options(role, 1)
        assert o.connect == ("tcp/10.0.0.9:7447",) and o.gossip and o.listen == ()


def test_placement_with_tls_world_on_the_home_address_children_listen_nowhere(tmp_path: Path) -> None:
    from orchestrator.certs import make_certs

    make_certs(str(tmp_path), ["lab1=10.0.0.1", "lab2=10.0.0.2"])
    home = Host("lab1", "10.0.0.1", local=True)
    placement = Placement(machines={"lab1": home, "lab2": Host("lab2", "10.0.0.2")}, world="lab1",
                          leader="lab1", followers={1: "lab2", 2: "manual"}, port=7447)
    plan = plan_network(ZenohOptions(tls_dir=str(tmp_path)), placement)
    assert plan.own.listen == ("tls/10.0.0.1:7447",) and plan.own.tls_host == "lab1"
    assert plan.world_listen == ("tls/10.0.0.1:7448",)
    w = plan.options("world")
    assert w.listen == ("tls/10.0.0.1:7448",) and w.tls_host == "lab1"
    remote = plan.options("agent", 1)
    assert remote.connect == ("tls/10.0.0.1:7447", "tls/10.0.0.1:7448")
    assert remote.listen == () and remote.tls_host == "lab2"
    assert config_value(remote, "listen/endpoints") == []
    assert plan.manual == (2,)
    assert "--connect tls/10.0.0.1:7447 --connect tls/10.0.0.1:7448" in plan.manual_command("R", 2, 10)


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


@pytest.mark.parametrize("recorded", [False, True])
def test_followers_link_only_to_the_world_and_the_orchestrator(recorded: bool, tmp_path: Path) -> None:
    from orchestrator.api import run, simulate
    from orchestrator.recording import RecordOptions
    from tests.helpers import assert_same_trajectory

    port = star_port()
    seen: dict[str, list[int]] = {}
    pids: list[int] = []

    def on_running(keys: object, startup_s: float) -> None:  # tick 0 has started: everyone joined
        seen["world"] = tcp_peers(pids[0])
        seen["leader"] = tcp_peers(pids[1])
        for i, pid in enumerate(pids[2:], start=1):
            seen[f"agent {i}"] = tcp_peers(pid)

    # paced at real time (the world's --pace): every process is still there when tick 0 is seen
    record = RecordOptions(path=tmp_path / "run.mcap" if recorded else None, speed=1.0)
    res = run("paper-example-1", overrides=["run.T=3"], zenoh=ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)),
              on_started=lambda p, keys: pids.extend(p), on_running=on_running, record=record)
    hubs = [port, port + 1] + ([port + 2] if recorded else [])
    for name in ("leader", *(f"agent {i}" for i in range(1, 6))):
        assert seen[name] == hubs, f"{name} links to ports {seen[name]}, expected only {hubs}"
    # the world: its link to the orchestrator, and (remote ports of) the 6 that connected to it
    assert port in seen["world"] and len(seen["world"]) == 1 + 6 + (1 if recorded else 0), seen["world"]
    ref = simulate("paper-example-1", overrides=["run.T=3"])
    assert_same_trajectory(res.trajectory, ref.trajectory)
    if recorded:
        assert res.info["messages_lost"] == 0, res.info
        assert res.info["recording_complete"], res.info


def test_a_hand_started_follower_with_only_the_orchestrators_endpoint_is_told_about_the_world(
        tmp_path: Path) -> None:
    """The old way to start a follower by hand (one --connect) cannot reach the world in a star:
    it says so in one line, with exit code 3, instead of only 'not joined'."""
    import subprocess
    import uuid

    from tests.helpers import FORMATION, wait_for

    port = star_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run_id = f"hand-{uuid.uuid4().hex[:8]}"
    run = subprocess.Popen([*FORMATION, "run", "paper-example-1", "--set", "run.T=1", "--run-id", run_id,
                            "--listen", endpoint, "--manual", "3", "--join-timeout", "30", "--no-record"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        wait_for(lambda: _listening(port) and _listening(port + 1), 30, "the run's orchestrator and world to listen")
        agent = subprocess.run([*FORMATION, "agent", "--id", "3", "--run", run_id, "--connect", endpoint,
                                "--no-gossip", "--join-timeout", "2"], capture_output=True, text=True, timeout=60,
                               check=False)
    finally:
        run.terminate()
        run.communicate(timeout=15)
    assert agent.returncode == 3, agent.stderr
    lines = agent.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in agent.stderr, agent.stderr
    assert "waiting for the world" in lines[0] and "connect to the world's endpoint too" in lines[0], lines[0]


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0
