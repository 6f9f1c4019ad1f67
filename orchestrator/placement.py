"""The network plan of a run: where the orchestrator listens, what every child connects to, on
which host each child runs, and which followers are started by hand.

Endpoints are explicit: the orchestrator's host listens, the others connect (multicast scouting
stays off unless ``--multicast``). Without a placement everything is on 127.0.0.1.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass

from contract.hosts import MANUAL, Host, Placement
from contract.net import ZenohOptions, check_tls_dir, free_tcp_port


@dataclass(frozen=True)
class NetworkPlan:
    own: ZenohOptions  # the orchestrator's session
    base: ZenohOptions  # what every child gets (connect endpoints, lease, security...)
    placement: Placement
    manual: tuple[int, ...]

    @property
    def connect(self) -> str:
        return ", ".join(self.base.connect)

    def host(self, role: str, fid: int | None = None) -> Host | None:
        if not self.placement.used:
            return None
        name = self.placement.host_of(role, fid)
        return None if name in (None, MANUAL) else self.placement.machines[name]

    def options(self, role: str, fid: int | None = None) -> ZenohOptions:
        """The Zenoh options of one child: with TLS it presents its host's certificate and
        listens only on a TLS endpoint of its host's address."""
        host = self.host(role, fid)
        if not self.base.tls_dir:
            return self.base
        name = host.name if host is not None else (self.placement.home.name if self.placement.used else "local")
        address = host.address if host is not None else self.placement.home.address
        return dataclasses.replace(self.base, tls_host=name, listen=(f"tls/{address}:0",))

    def manual_command(self, run_id: str, fid: int, join_timeout: float, extra: tuple[str, ...] = ()) -> str:
        """What a person types on another machine to start follower fid by hand."""
        opts = dataclasses.replace(self.base, lease_ms=None, listen=())
        args = " ".join([*opts.as_args(), *extra])
        return f"formation agent --id {fid} --run {run_id} --join-timeout {join_timeout:g} {args}".strip()


def plan_network(zenoh: ZenohOptions, placement: Placement, manual: tuple[int, ...] = ()) -> NetworkPlan:
    """Work out the endpoints from the flags and the placement.

    * ``--listen`` given: the orchestrator listens there; children connect to it
      (0.0.0.0 becomes 127.0.0.1 for local children).
    * ``--connect`` only: everyone connects there (e.g. a Zenoh router you run).
    * a placement: the orchestrator listens on its host's address, port ``hosts.port`` or free.
    * neither: 127.0.0.1 on a free port.
    """
    proto = "tls" if zenoh.tls_dir else "tcp"
    if zenoh.listen:
        listen = zenoh.listen
    elif zenoh.connect:
        listen = ()
    elif placement.used:
        listen = (f"{proto}/{placement.home.address}:{placement.port or free_tcp_port(_bind(placement))}",)
    else:
        listen = (f"{proto}/127.0.0.1:{free_tcp_port()}",)
    home_tls = (placement.home.name if placement.used else "local") if zenoh.tls_dir else None
    if zenoh.tls_dir:
        check_tls_dir(zenoh.tls_dir, zenoh.tls_host or home_tls)
    own = dataclasses.replace(zenoh, listen=listen, tls_host=zenoh.tls_host or home_tls, connect_timeout_s=None)
    connect = zenoh.connect or tuple(ep.replace("0.0.0.0", "127.0.0.1") for ep in listen)
    base = dataclasses.replace(zenoh, connect=connect, listen=(), tls_host=None, connect_timeout_s=None)
    manual_ids = tuple(sorted(set(manual) | set(placement.manual())))
    return NetworkPlan(own=own, base=base, placement=placement, manual=manual_ids)


def _bind(placement: Placement) -> str:
    address = placement.home.address
    return address if address[0].isdigit() else "0.0.0.0"


def announce_manual(plan: NetworkPlan, run_id: str, join_timeout: float, extra: tuple[str, ...] = ()) -> None:
    for fid in plan.manual:
        print(f"formation run: waiting up to {join_timeout:g} s for follower {fid}, started by hand with:\n"
              f"  {plan.manual_command(run_id, fid, join_timeout, extra)}", file=sys.stderr, flush=True)
