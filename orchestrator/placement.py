"""Where each process of a run runs, and at which address it is reached: the answers the run
draws from its inventory (the ``[hosts]`` table, ``contract/hosts.py``) and ``--manual``.

Without an inventory every process runs on this host; with one, the world (and the
orchestrator, and the recorder) run on its ``world`` machine (the home), the leader on its
``leader`` machine, and each follower on the machine that lists it (unlisted: the home). A
follower listed as ``manual``, or placed on a machine with ``manual = true``, or named by
``--manual``, is started by hand: the run does not start it, and waits for it up to the join
deadline (:func:`join_deadline`). What each process connects to and listens on is the network
plan's (``orchestrator/network.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from formation.contract.hosts import MANUAL, Host, Inventory


@dataclass(frozen=True)
class Placement:
    """Which host runs each process (``role``: 'world', 'leader', 'agent', 'recorder'; ``fid``:
    a follower's id), from the inventory and the followers ``--manual`` names (as given)."""

    inventory: Inventory = field(default_factory=Inventory)
    manual_flag: tuple[int, ...] = ()

    @property
    def used(self) -> bool:
        """Whether an inventory places the processes (else all run on this host)."""
        return bool(self.inventory.machines)

    @property
    def machines(self) -> dict[str, Host]:
        return self.inventory.machines

    @property
    def home(self) -> Host:
        """The orchestrator's (and the world's) host."""
        inv = self.inventory
        return inv.machines[inv.world] if inv.world else Host("local", "127.0.0.1", local=True)

    @property
    def manual(self) -> tuple[int, ...]:
        """The followers started by hand: ``--manual``, listed as ``manual``, or placed on a
        ``manual`` machine."""
        inv = self.inventory
        listed = (
            i
            for i, h in inv.followers.items()
            if h == MANUAL or (h in inv.machines and inv.machines[h].manual)
        )
        return tuple(sorted(set(self.manual_flag) | set(listed)))

    def host_name(self, role: str, fid: int | None = None) -> str | None:
        """The inventory's name of the machine that runs the process (``manual``: started by
        hand on a machine it does not know). The world, the orchestrator and the recorder run on
        the home."""
        inv = self.inventory
        if role == "agent":
            return inv.followers.get(fid or 0, inv.world)
        return inv.leader if role == "leader" else inv.world

    def host(self, role: str, fid: int | None = None) -> Host | None:
        """The machine that runs the process; None: this host (no inventory), or started by
        hand on a machine the inventory does not know."""
        if not self.used:
            return None
        name = self.host_name(role, fid)
        return None if name in (None, MANUAL) else self.machines[name]

    def address(self, role: str, fid: int | None = None) -> str | None:
        """The address the process is reached at: its machine's, or the home's for one started
        by hand on a machine the inventory does not know; None without an inventory (this
        host)."""
        if not self.used:
            return None
        name = self.host_name(role, fid)
        return self.machines[name].address if name in self.machines else self.home.address

    def remote(self, role: str, fid: int | None = None) -> bool:
        """Whether the process runs on another machine of the inventory than this one."""
        name = self.host_name(role, fid) if self.used else None
        return name in self.machines and not self.machines[name].local

    def unknown_machine(self, fid: int) -> bool:
        """Whether follower ``fid`` is started by hand on a machine the inventory does not know
        (listed as ``manual``): nobody knows its address before it joins."""
        return self.used and self.inventory.followers.get(fid) == MANUAL

    def where(self, role: str, fid: int | None = None, reported_host: str | None = None) -> str:
        """Where a process runs, for a message: 'on lab2 (10.0.0.2)', 'on this host', or
        'started by hand (on <the host name it gave>)'."""
        if role == "agent" and fid in self.manual:
            return "started by hand" + (f" (on {reported_host})" if reported_host else "")
        return where(self.host(role, fid))


def where(host: Host | None) -> str:
    """'on lab2 (10.0.0.2)' for a host of the inventory, 'on this host' for None (local)."""
    return "on this host" if host is None or host.local else f"on {host.name} ({host.address})"


MANUAL_JOIN_TIMEOUT_S = 120.0  # a person copies a command to another machine and starts it


def join_deadline(
    given: float | None, scenario_default: float, explicit: bool, manual: tuple[int, ...]
) -> float:
    """The run's join deadline: ``--join-timeout`` (``given``), else ``run.join_timeout_s``; when
    followers are started by hand and neither was given (``explicit``: the scenario sets it), at
    least MANUAL_JOIN_TIMEOUT_S."""
    if given is not None:
        return given
    if manual and not explicit:
        return max(scenario_default, MANUAL_JOIN_TIMEOUT_S)
    return scenario_default
