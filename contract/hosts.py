"""The inventory: the contract of the scenario's ``[hosts]`` table, or of an inventory file
given with ``--hosts FILE`` (a TOML file holding the same ``[hosts]`` table): parsing and
validating it. Which process runs where, and at which address, is answered from it by
``orchestrator/placement.py``.

    [hosts]
    world = "lab1"                       # host of the world (and of the orchestrator)
    leader = "lab1"
    port = 7447                          # the orchestrator's listen port (default: a free one)
    followers = { lab2 = [1, 2], manual = [3] }   # unlisted followers go with the world

    [hosts.machines.lab1]
    address = "10.200.0.1"               # where the others reach it
    local = true                         # this is the machine formation run runs on

    [hosts.machines.lab2]
    address = "10.200.0.2"
    user = "alice"                       # ssh alice@10.200.0.2
    venv = "/opt/formation/.venv"        # or python = "/usr/bin/python3"
    ssh_options = ["-i", "~/.ssh/lab", "-p", "22"]

``manual`` followers are started by hand (``formation agent --id I --run RUN --connect ...``):
the run waits for them up to the join deadline. So are the followers of a machine with
``manual = true``: the run does not start them over SSH, but knows the address their graph
neighbours reach them at. ``docs/multi-host.md`` has the whole story.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from formation.contract.errors import ScenarioError

MANUAL = "manual"


@dataclass(frozen=True)
class Host:
    name: str
    address: str
    local: bool = False
    user: str | None = None
    python: str | None = None
    ssh_options: tuple[str, ...] = ()
    manual: bool = False  # its followers are started by hand (the run prints their commands)

    @property
    def ssh_target(self) -> str:
        return f"{self.user}@{self.address}" if self.user else self.address

    @property
    def interpreter(self) -> str:
        return self.python or "python3"


@dataclass(frozen=True)
class Inventory:
    """A validated ``[hosts]`` table (empty: none given, every process on this host).
    ``followers`` maps an id to a machine name or ``manual``; unlisted followers go with the
    world."""

    machines: dict[str, Host] = field(default_factory=dict)
    world: str | None = None
    leader: str | None = None
    followers: dict[int, str] = field(default_factory=dict)
    port: int | None = None


def parse_hosts(raw: Any, n: int, source: str) -> Inventory:
    """Validate a ``[hosts]`` table for a run of n followers."""
    if raw is None or raw == {}:
        return Inventory()
    if not isinstance(raw, dict):
        raise ScenarioError(source, "hosts", "expected a table")
    allowed = {"machines", "world", "leader", "followers", "port"}
    for key in raw:
        if key not in allowed:
            raise ScenarioError(
                source, f"hosts.{key}", f"unknown key (allowed: {', '.join(sorted(allowed))})"
            )
    machines_raw = raw.get("machines")
    if not isinstance(machines_raw, dict) or not machines_raw:
        raise ScenarioError(
            source, "hosts.machines", "expected one or more [hosts.machines.NAME] tables"
        )
    machines = {name: _host(name, item, source) for name, item in machines_raw.items()}
    locals_ = [h.name for h in machines.values() if h.local]
    world = raw.get("world", locals_[0] if locals_ else None)
    if world not in machines:
        raise ScenarioError(
            source, "hosts.world", f"names no machine ({world!r}); machines: {', '.join(machines)}"
        )
    if not machines[world].local:
        raise ScenarioError(
            source,
            "hosts.world",
            f"the world runs beside the orchestrator: machine {world!r} must have local = true",
        )
    leader = raw.get("leader", world)
    if leader not in machines:
        raise ScenarioError(source, "hosts.leader", f"names no machine ({leader!r})")
    followers: dict[int, str] = {}
    placed = raw.get("followers", {})
    if not isinstance(placed, dict):
        raise ScenarioError(source, "hosts.followers", "expected a table of host = [follower ids]")
    for host, ids in placed.items():
        if host not in machines and host != MANUAL:
            raise ScenarioError(
                source,
                f"hosts.followers.{host}",
                f"names no machine (machines: {', '.join(machines)})",
            )
        if not isinstance(ids, list) or any(
            isinstance(i, bool) or not isinstance(i, int) or not 1 <= i <= n for i in ids
        ):
            raise ScenarioError(
                source, f"hosts.followers.{host}", f"expected a list of follower ids in 1..{n}"
            )
        for i in ids:
            if i in followers:
                raise ScenarioError(
                    source, f"hosts.followers.{host}", f"follower {i} is placed twice"
                )
            followers[i] = host
    port = raw.get("port")
    if port is not None and (
        isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536
    ):
        raise ScenarioError(source, "hosts.port", f"expected a TCP port, got {port!r}")
    return Inventory(machines=machines, world=world, leader=leader, followers=followers, port=port)


def _host(name: str, item: Any, source: str) -> Host:
    key = f"hosts.machines.{name}"
    if not isinstance(item, dict):
        raise ScenarioError(source, key, "expected a table")
    allowed = {"address", "local", "user", "venv", "python", "ssh_options", "manual"}
    for k in item:
        if k not in allowed:
            raise ScenarioError(
                source, f"{key}.{k}", f"unknown key (allowed: {', '.join(sorted(allowed))})"
            )
    address = item.get("address")
    if not isinstance(address, str) or not address:
        raise ScenarioError(
            source, f"{key}.address", "missing key (the address the other hosts reach it at)"
        )
    local = item.get("local", False)
    if not isinstance(local, bool):
        raise ScenarioError(source, f"{key}.local", "expected true or false")
    python = item.get("python")
    venv = item.get("venv")
    if venv is not None:
        if python is not None:
            raise ScenarioError(source, f"{key}.venv", "give venv or python, not both")
        python = str(Path(venv) / "bin" / "python")
    opts = item.get("ssh_options", [])
    if not isinstance(opts, list) or not all(isinstance(o, str) for o in opts):
        raise ScenarioError(source, f"{key}.ssh_options", "expected a list of strings")
    user = item.get("user")
    if user is not None and not isinstance(user, str):
        raise ScenarioError(source, f"{key}.user", "expected a string")
    manual = item.get("manual", False)
    if not isinstance(manual, bool):
        raise ScenarioError(source, f"{key}.manual", "expected true or false")
    return Host(
        name=name,
        address=address,
        local=local,
        user=user,
        python=python,
        ssh_options=tuple(opts),
        manual=manual,
    )


def load_inventory(path: str, n: int) -> Inventory:
    """A ``--hosts FILE``: TOML with a [hosts] table (or the table's keys at the top level)."""
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ScenarioError(path, "(file)", f"cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(path, "(toml)", f"not valid TOML: {exc}") from None
    return parse_hosts(data.get("hosts", data), n, path)
