"""Zenoh's conventions (docs/multi-host.md, "Zenoh configuration"): ``ZENOH_CONFIG`` applies first,
the keys a run must set win over it, and it reaches every child (remote ones through their
command line); zenoh's example flags ``-e``, ``-l``, ``-c``/``--config`` and ``--cfg KEY:VALUE``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
from pathlib import Path
from typing import Any

import pytest

from formation.contract.hosts import Host, Inventory
from formation.orchestrator.network import plan_network
from formation.orchestrator.placement import Placement
from formation.transport.options import (
    CONFIG_ENV,
    FOLLOWER_RUNTIME,
    RUNTIME_ENV,
    ZenohOptions,
    add_zenoh_args,
    options_from_args,
    use_role_runtime,
)
from tests.helpers import FORMATION, config_value, no_orphans, wait_for  # noqa: F401  (no_orphans: autouse, no process left behind)

# a key the run never sets, and keys it must set (mode, endpoints) that the file tries to change
CONFIG = """{
  // a Zenoh JSON5 config, as a user of zenoh's own tools writes it
  mode: "client",
  connect: { endpoints: ["tcp/10.99.99.99:7447"] },
  transport: { link: { rx: { buffer_size: 32768 } } },
}
"""


def parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_zenoh_args(p)
    return p.parse_args(list(argv))


@pytest.fixture()
def config_file(tmp_path: Path) -> Path:
    path = tmp_path / "zenoh.json5"
    path.write_text(CONFIG)
    return path


@pytest.mark.fast
def test_zenoh_config_applies_first_and_the_runs_keys_win(
    config_file: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(CONFIG_ENV, str(config_file))
    opts = options_from_args(parse("-e", "tcp/127.0.0.1:7000"))
    assert opts.config_file == str(config_file)
    assert config_value(opts, "transport/link/rx/buffer_size") == 32768  # the file's own key
    assert config_value(opts, "mode") == "peer"  # the run's keys win
    assert config_value(opts, "connect/endpoints") == ["tcp/127.0.0.1:7000"]
    # without the variable the key is Zenoh's default
    monkeypatch.delenv(CONFIG_ENV)
    assert config_value(options_from_args(parse()), "transport/link/rx/buffer_size") == 65535


@pytest.mark.fast
def test_an_explicit_config_flag_beats_the_variable(
    config_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    other = tmp_path / "other.json5"
    other.write_text("{ transport: { link: { rx: { buffer_size: 16384 } } } }")
    monkeypatch.setenv(CONFIG_ENV, str(config_file))
    for flag in ("-c", "--config", "--zenoh-config"):
        opts = options_from_args(parse(flag, str(other)))
        assert (
            opts.config_file == str(other)
            and config_value(opts, "transport/link/rx/buffer_size") == 16384
        )


@pytest.mark.fast
def test_zenoh_flag_aliases_are_the_long_flags() -> None:
    short = options_from_args(
        parse(
            "-e",
            "tcp/127.0.0.1:1",
            "-l",
            "tcp/127.0.0.1:2",
            "--cfg",
            "transport/link/tx/lease:3000",
            "--cfg",
            'connect/endpoints:["tcp/127.0.0.1:9"]',
        )
    )
    long = options_from_args(
        parse(
            "--connect",
            "tcp/127.0.0.1:1",
            "--listen",
            "tcp/127.0.0.1:2",
            "--zenoh-set",
            "transport/link/tx/lease=3000",
            "--zenoh-set",
            'connect/endpoints=["tcp/127.0.0.1:9"]',
        )
    )
    assert short == long and short.connect == ("tcp/127.0.0.1:1",)
    assert config_value(short, "transport/link/tx/lease") == 3000
    assert config_value(short, "connect/endpoints") == [
        "tcp/127.0.0.1:9"
    ]  # --cfg comes last: it wins


@pytest.mark.processes
def test_a_missing_config_is_one_line_exit_2(tmp_path: Path) -> None:
    env = {**os.environ, CONFIG_ENV: str(tmp_path / "nowhere.json5")}
    proc = subprocess.run(
        [*FORMATION, "run", "--set", "run.T=0.1", "--no-record"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        check=False,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert (
        proc.stderr.strip()
        == f"formation: error: ${CONFIG_ENV} {tmp_path / 'nowhere.json5'}: no such file"
    )


@pytest.mark.fast
def test_the_config_reaches_every_child_remote_ones_too(config_file: Path) -> None:
    """The plan hands the file to every child as --zenoh-config (a remote child's ssh command
    line is built from these flags: docs/multi-host.md, the same path on every host)."""
    base = ZenohOptions(config_file=str(config_file))
    remote = Host(name="lab2", address="10.0.0.2")
    inventory = Inventory(
        machines={"lab1": Host(name="lab1", address="127.0.0.1", local=True), "lab2": remote},
        world="lab1",
        leader="lab1",
        followers={1: "lab2"},
        port=17447,
    )
    plan = plan_network(base, Placement(inventory), recorder=True)
    for role, fid in (
        ("world", None),
        ("leader", None),
        ("recorder", None),
        ("agent", 1),
        ("agent", 2),
    ):
        args = plan.options(role, fid).as_args()
        assert args[args.index("--zenoh-config") + 1] == str(config_file), (role, fid, args)
    assert plan.placement.host("agent", 1) is remote


def exec_argv(pid: int) -> list[str] | None:
    """Process pid's argv once it runs ``python -m <module>``; None before (or if it is gone)."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
    except OSError:
        return None
    return argv if "-m" in argv[1:3] else None


@pytest.mark.processes
def test_a_run_under_zenoh_config_passes_it_to_its_processes(
    config_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A real run (7 processes) with ZENOH_CONFIG set: it completes, and each child's command line
    (read from /proc while it runs) names the file."""
    from formation.orchestrator.api import run

    monkeypatch.setenv(CONFIG_ENV, str(config_file))
    opts = options_from_args(parse())
    seen: dict[int, list[str]] = {}

    def on_started(pids: list[int], keys: Any) -> None:
        for pid in pids:  # once the child has exec'd its module (before, /proc shows its parent's)
            seen[pid] = wait_for(
                lambda pid=pid: exec_argv(pid), 30, f"process {pid} to exec its module"
            )

    res = run("paper-example-1", overrides=["run.T=0.2"], zenoh=opts, on_started=on_started)
    assert res.exit_code == 0 and res.metrics.ticks_done == 20
    assert len(seen) == 7, seen
    for argv in seen.values():
        assert argv[argv.index("--zenoh-config") + 1] == str(config_file), argv


# What Zenoh 1.10 shows of a put its access control denies (docs/multi-host.md, "What is seen of a
# denied put"): the sender's put returns as if it went; the receiver gets nothing; the admin
# space's metrics (``@/<zid>/<whatami>/metrics``) hold only the build's line, no drop counter (the
# Python wheel is built without Zenoh's ``stats`` feature). If this test fails on a newer Zenoh,
# it exposes a count: count it (docs/multi-host.md says where the run would).
@pytest.mark.processes
def test_zenoh_shows_nothing_of_a_denied_put_but_its_trace_log() -> None:
    import gzip
    import json
    import queue
    import socket
    import time

    import zenoh

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    acl = {
        "enabled": True,
        "default_permission": "allow",
        "rules": [
            {
                "id": "no-denied",
                "permission": "deny",
                "flows": ["ingress"],
                "messages": ["put"],
                "key_exprs": ["demo/denied/**"],
            }
        ],
        "subjects": [{"id": "anyone"}],
        "policies": [{"id": "p", "rules": ["no-denied"], "subjects": ["anyone"]}],
    }

    def config(**keys: str) -> zenoh.Config:
        c = zenoh.Config()
        c.insert_json5("scouting/multicast/enabled", "false")
        for key, value in keys.items():
            c.insert_json5(key.replace("__", "/"), value)
        return c

    got: queue.SimpleQueue[str] = queue.SimpleQueue()
    with zenoh.open(
        config(
            listen__endpoints=json.dumps([f"tcp/127.0.0.1:{port}"]),
            access_control=json.dumps(acl),
            adminspace__enabled="true",
            adminspace__permissions__read="true",
        )
    ) as hub:
        sub = hub.declare_subscriber("demo/**", lambda smp: got.put(str(smp.key_expr)))
        with zenoh.open(config(connect__endpoints=json.dumps([f"tcp/127.0.0.1:{port}"]))) as peer:
            deadline = time.monotonic() + 20.0
            seen: list[str] = []
            while "demo/ok/first" not in seen:  # until the hub's subscriber is known here
                assert time.monotonic() < deadline, "the hub's subscriber never got a put"
                peer.put("demo/ok/first", b"1")
                try:
                    seen.append(got.get(timeout=0.1))
                except queue.Empty:
                    pass
            for _ in range(5):
                peer.put("demo/denied/x", b"1")  # returns as if it went
            peer.put("demo/ok/last", b"1")  # one link, in order: after the denied ones
            while "demo/ok/last" not in seen:
                seen.append(got.get(timeout=max(deadline - time.monotonic(), 0.01)))
            assert not [k for k in seen if "denied" in k], seen
            zid = str(hub.info.zid())
            replies = list(hub.get(f"@/{zid}/peer/metrics", timeout=10.0))
        del sub
    (reply,) = [r.ok for r in replies if r.ok is not None]
    data = reply.payload.to_bytes()
    try:
        data = gzip.decompress(data)
    except OSError:  # not compressed
        pass
    lines = [ln for ln in data.decode().splitlines() if ln.strip() and not ln.startswith("#")]
    assert len(lines) == 1 and lines[0].startswith("zenoh_build_info"), lines


@pytest.mark.fast
def test_a_follower_hands_zenohs_runtimes_over_unless_the_user_set_them(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """docs/architecture.md, "Zenoh's threads": the role's value before the first session; the
    other roles keep Zenoh's own; a user's ZENOH_RUNTIME wins for every role."""
    monkeypatch.setenv(RUNTIME_ENV, "")  # so that monkeypatch restores the process's own after
    monkeypatch.delenv(RUNTIME_ENV)
    assert use_role_runtime("world") is None and RUNTIME_ENV not in os.environ
    assert use_role_runtime("agent") == FOLLOWER_RUNTIME == os.environ[RUNTIME_ENV]
    monkeypatch.setenv(RUNTIME_ENV, "()")
    assert use_role_runtime("agent") == "()" == os.environ[RUNTIME_ENV]
