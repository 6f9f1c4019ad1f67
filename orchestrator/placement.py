"""The network plan of a run: where the orchestrator (and the world, and the recorder) listen,
what every child connects to, on which host each child runs, and which followers are started by
hand.

Endpoints are explicit (multicast scouting stays off unless ``--multicast``). When the
orchestrator listens (the default: 127.0.0.1 on a free port; ``--listen``; or a placement) the run
is a **star**: gossip is off everywhere; the world listens on its own endpoint on the
orchestrator's host; the leader and every follower connect to the orchestrator and to the world
only (and, in a recorded run, to the recorder, which listens too): ``docs/architecture.md``,
start-up. In a star the followers are also linked to their graph neighbours, directly: for each
edge one end listens on an endpoint of its host (the lower id when both ends are placed; never a
follower started by hand on an unknown machine) and the other connects to it, so a neighbour's
message never passes through a third process or host (docs/architecture.md). With ``--connect``
(e.g. your own Zenoh router) everyone connects there and gossip stays as configured.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from formation.contract.errors import UserError
from formation.contract.hosts import MANUAL, Host, Placement
from formation.contract.keys import PUBLISHES, follower_publishes
from formation.transport.options import ZenohOptions
from formation.transport.ports import bind_address, free_port_for, free_tcp_port, port_is_free
from formation.transport.tls import check_tls_dir


@dataclass(frozen=True)
class NetworkPlan:
    own: ZenohOptions  # the orchestrator's session
    base: ZenohOptions  # what every follower and the leader get (connect endpoints, lease, security...)
    placement: Placement
    manual: tuple[int, ...]
    world_listen: tuple[str, ...] = ()  # star: where the world listens (empty: not a star)
    recorder_listen: tuple[str, ...] = ()  # star and recorded: where the recorder listens
    hub_connect: tuple[
        str, ...
    ] = ()  # star: the orchestrator's endpoints as the children reach them
    acl: tuple[tuple[str, str], ...] = ()  # star with TLS: the hubs' access control (publish_acl)
    # star: follower -> the endpoint it listens on for its neighbours, and the ones it connects to
    neighbour_listen: dict[int, str] = dataclasses.field(default_factory=dict)
    neighbour_connect: dict[int, tuple[str, ...]] = dataclasses.field(default_factory=dict)

    @property
    def star(self) -> bool:
        return bool(self.world_listen)

    @property
    def connect(self) -> str:
        return ", ".join(self.base.connect)

    def host(self, role: str, fid: int | None = None) -> Host | None:
        if not self.placement.used:
            return None
        name = self.placement.host_of(role, fid)
        return None if name in (None, MANUAL) else self.placement.machines[name]

    def where(self, role: str, fid: int | None = None, reported_host: str | None = None) -> str:
        """Where a process runs, for a message: 'on lab2 (10.0.0.2)', 'on this host', or
        'started by hand (on <the host name it gave>)'."""
        if role == "agent" and fid in self.manual:
            return "started by hand" + (f" (on {reported_host})" if reported_host else "")
        return where(self.host(role, fid))

    def _tls_name(self, host: Host | None) -> str:
        return (
            host.name
            if host is not None
            else (self.placement.home.name if self.placement.used else "local")
        )

    def options(self, role: str, fid: int | None = None) -> ZenohOptions:
        """The Zenoh options of one child ('world', 'leader', 'agent', 'recorder').

        Star: the world listens on its endpoint and connects to the orchestrator; the recorder
        listens on its own and connects to the orchestrator and the world; the leader and the
        followers connect to all of those and listen nowhere. With TLS each presents its host's
        certificate (the world and the recorder: the orchestrator's host's).
        Not a star (``--connect``): every child connects where the orchestrator does; with TLS it
        listens on a TLS endpoint of its host's address, so that gossip peers can reach it."""
        host = self.host(role, fid)
        tls_host = self._tls_name(host) if self.base.tls_dir else None
        if self.star:
            if role == "world":
                return dataclasses.replace(
                    self.base,
                    connect=self.hub_connect,
                    listen=self.world_listen,
                    tls_host=tls_host,
                    extra=(*self.base.extra, *self.acl),
                )
            if role == "recorder":
                return dataclasses.replace(
                    self.base,
                    connect=(*self.hub_connect, *_local(self.world_listen)),
                    listen=self.recorder_listen,
                    tls_host=tls_host,
                    extra=(*self.base.extra, *self.acl),
                )
            if role == "agent" and fid is not None:
                # a follower that listens for its neighbours is a hub of those links: it gets the
                # hubs' access control too, so a neighbour's host may publish only its own keys there
                listen = self.neighbour_listen.get(fid)
                return dataclasses.replace(
                    self.base,
                    tls_host=tls_host,
                    listen=(listen,) if listen else (),
                    connect=(*self.base.connect, *self.neighbour_connect.get(fid, ())),
                    extra=(*self.base.extra, *self.acl) if listen else self.base.extra,
                )
            return dataclasses.replace(self.base, tls_host=tls_host)
        if not self.base.tls_dir:
            return self.base
        address = host.address if host is not None else self.placement.home.address
        return dataclasses.replace(self.base, tls_host=tls_host, listen=(f"tls/{address}:0",))

    def manual_command(
        self, run_id: str, fid: int, join_timeout: float, extra: tuple[str, ...] = ()
    ) -> str:
        """What a person types on another machine to start follower fid by hand (one shell line:
        arguments quoted where they need it, e.g. a listening follower's access-control policy)."""
        opts = dataclasses.replace(self.options("agent", fid), lease_ms=None, tls_host=None)
        args = shlex.join([*opts.as_args(), *extra])
        return f"formation agent --id {fid} --run {run_id} --join-timeout {join_timeout:g} {args}".strip()


def plan_network(
    zenoh: ZenohOptions,
    placement: Placement,
    manual: tuple[int, ...] = (),
    recorder: bool = False,
    followers: Sequence[int] = (),
    edges: Sequence[tuple[int, int]] = (),
) -> NetworkPlan:
    """Work out the endpoints from the flags and the placement.

    * ``--listen`` given: the orchestrator listens there; children connect to it
      (0.0.0.0 becomes 127.0.0.1 for local children).
    * ``--connect`` only: everyone connects there (e.g. a Zenoh router you run): no star.
    * a placement: the orchestrator listens on its host's address, port ``hosts.port`` or free.
    * neither: 127.0.0.1 on a free port.

    The files of ``--tls``, ``--auth`` and ``--zenoh-config`` are passed on as absolute paths of
    this host (:func:`absolute_paths`): a relative one would be looked up in a remote home.

    A star with TLS and the run's ``followers`` given: the hubs (the orchestrator, the world, the
    recorder, and each follower that listens for its neighbours) get an access-control policy so that each host may publish only its own
    processes' keys (:func:`publish_acl`).

    ``--manual`` followers need an address other machines reach: ``--listen``, ``--connect`` or a
    placement, else one clear error (127.0.0.1 would be silently unreachable).

    When the orchestrator listens (and ``--connect`` is not given, in peer mode) the plan is a
    star: the world listens on the orchestrator's host address, on the orchestrator's port + 1
    when that port is fixed (``hosts.port``, ``--listen ...:7447``) else a free one; a recorded
    run's recorder (``recorder``) on port + 2 or a free one. The followers' links to their graph
    neighbours (``edges``): :func:`neighbour_links`.
    """
    zenoh = absolute_paths(zenoh)
    proto = "tls" if zenoh.tls_dir else "tcp"
    if manual and not (zenoh.listen or zenoh.connect or placement.used):
        ids = ",".join(map(str, manual))
        raise UserError(
            f"--manual {ids}: without --listen the run listens on 127.0.0.1 only, which no other "
            f"machine reaches: give --listen {proto}/ADDRESS:PORT with this host's address (or "
            f"{proto}/127.0.0.1:PORT for followers on this machine), or an inventory (--hosts)"
        )
    if zenoh.listen:
        listen = zenoh.listen
    elif zenoh.connect:
        listen = ()
    elif placement.used:
        listen = (
            f"{proto}/{placement.home.address}:{placement.port or free_tcp_port(bind_address(placement.home.address))}",
        )
    else:
        listen = (f"{proto}/127.0.0.1:{free_tcp_port()}",)
    home_tls = (placement.home.name if placement.used else "local") if zenoh.tls_dir else None
    if zenoh.tls_dir:
        check_tls_dir(zenoh.tls_dir, zenoh.tls_host or home_tls)
    manual_ids = tuple(sorted(set(manual) | set(placement.manual())))
    hub = tuple(_local(listen))
    star = bool(listen) and not zenoh.connect and zenoh.mode == "peer"
    if not star:
        own = dataclasses.replace(
            zenoh, listen=listen, tls_host=zenoh.tls_host or home_tls, connect_timeout_s=None
        )
        connect = zenoh.connect or hub
        base = dataclasses.replace(
            zenoh, connect=connect, listen=(), tls_host=None, connect_timeout_s=None
        )
        return NetworkPlan(own=own, base=base, placement=placement, manual=manual_ids)
    fixed = bool(zenoh.listen) or bool(placement.used and placement.port)
    taken: set[int] = set()
    world_listen = (_beside(listen[0], 1, "world's", fixed, taken),)
    recorder_listen = (_beside(listen[0], 2, "recorder's", fixed, taken),) if recorder else ()
    acl: tuple[tuple[str, str], ...] = ()
    policy = (
        publish_acl(
            placement,
            zenoh.tls_host or home_tls or "local",
            tls_names(zenoh.tls_dir),
            followers,
            manual_ids,
        )
        if zenoh.tls_dir and followers
        else None
    )
    if policy is not None:
        acl = (("access_control", policy),)
    own = dataclasses.replace(
        zenoh,
        listen=listen,
        tls_host=zenoh.tls_host or home_tls,
        connect_timeout_s=None,
        gossip=False,
        extra=(*zenoh.extra, *acl),
    )
    connect = (*hub, *_local(world_listen), *_local(recorder_listen))
    base = dataclasses.replace(
        zenoh, connect=connect, listen=(), tls_host=None, connect_timeout_s=None, gossip=False
    )
    listens, connects = neighbour_links(edges, placement, manual_ids, listen[0], fixed, taken)
    return NetworkPlan(
        own=own,
        base=base,
        placement=placement,
        manual=manual_ids,
        world_listen=world_listen,
        recorder_listen=recorder_listen,
        hub_connect=hub,
        acl=acl,
        neighbour_listen=listens,
        neighbour_connect=connects,
    )


def neighbour_links(
    edges: Sequence[tuple[int, int]],
    placement: Placement,
    manual: tuple[int, ...],
    hub: str,
    fixed: bool,
    taken: set[int],
) -> tuple[dict[int, str], dict[int, tuple[str, ...]]]:
    """Who listens for whom: for each graph edge (a, b), a < b, a listens and b connects to it,
    unless a is started by hand on a machine the placement does not know (then b listens); two such
    neighbours cannot link (one clear error). A listener's endpoint is on its host's address (this
    host's for a local run), on the orchestrator's protocol: on another host at the
    orchestrator's port + 2 + id when that port is fixed (predictable, for firewalls), else on a
    port that is free here (on this host: free when the plan is made)."""
    proto, _host, port = _split(hub)
    # started by hand on a machine the placement does not know (a manual machine it knows)
    unknown = (
        {i for i in manual if placement.followers.get(i) == MANUAL} if placement.used else set()
    )

    def address(fid: int) -> str:
        if not placement.used:
            return "127.0.0.1" if _host in ("0.0.0.0", "[::]") else _host
        name = placement.host_of("agent", fid)
        return (
            placement.machines[name].address
            if name in placement.machines
            else placement.home.address
        )

    def remote(fid: int) -> bool:
        name = placement.host_of("agent", fid) if placement.used else None
        return name in placement.machines and not placement.machines[name].local

    listens: dict[int, str] = {}
    connects: dict[int, list[str]] = {}
    for a, b in sorted((min(e), max(e)) for e in edges):
        if a in unknown and b in unknown:
            raise UserError(
                f"followers {a} and {b} are graph neighbours and both started by hand on machines "
                "the placement does not know: they cannot link to each other; place one of them "
                "on a machine of [hosts.machines] (docs/multi-host.md)"
            )
        server, client = (b, a) if a in unknown else (a, b)
        if server not in listens:
            if fixed and port and remote(server):
                want = port + 2 + server
            else:
                while (want := free_port_for(address(server))) in taken:
                    pass
            taken.add(want)
            listens[server] = f"{proto}/{address(server)}:{want}"
        connects.setdefault(client, []).append(listens[server])
    return listens, {fid: tuple(eps) for fid, eps in connects.items()}


def where(host: Host | None) -> str:
    """'on lab2 (10.0.0.2)' for a host of the inventory, 'on this host' for None (local)."""
    return "on this host" if host is None or host.local else f"on {host.name} ({host.address})"


def tls_names(tls_dir: str) -> list[str]:
    """The hosts with a bundle in ``--tls DIR`` (``DIR/NAME/NAME.pem``, as ``formation certs``
    writes them; the certificate's CN is NAME)."""
    base = Path(tls_dir)
    return (
        sorted(d.name for d in base.iterdir() if (d / f"{d.name}.pem").is_file())
        if base.is_dir()
        else []
    )


def publish_acl(
    placement: Placement,
    home: str,
    names: Sequence[str],
    followers: Sequence[int],
    manual: Sequence[int],
) -> str | None:
    """A Zenoh access-control policy for the hubs of a TLS run (JSON5 of ``access_control``): a
    peer presenting host NAME's certificate (its CN) may publish (put, delete, liveliness token)
    only the keys of the processes that run on NAME: follower j's only from j's host, the
    leader's only from the leader's, the world's, the orchestrator's and the recorder's only from
    the orchestrator's host (``home``, unrestricted). The keys of a follower started by hand may
    come from any host of the run (the inventory's, or one with a bundle in --tls DIR): the run
    does not know where a person starts it. Every other message, and every other certificate, is allowed
    (the CA signs only the run's hosts). Zenoh applies a deny over any allow, so each host gets
    one rule listing what it may not publish."""
    hosts = sorted({*names, *placement.machines} - {home})
    rules, subjects, policies = [], [], []
    for name in hosts:
        own = {
            fid for fid in followers if placement.used and placement.host_of("agent", fid) == name
        }
        own |= set(manual)  # started by hand: wherever a person starts them
        denied = [k for fid in followers if fid not in own for k in follower_publishes(fid)]
        for role, keys in PUBLISHES.items():
            if not (role == "leader" and placement.used and placement.leader == name):
                denied += keys
        rule = f"not-of-{name}"
        rules.append(
            {
                "id": rule,
                "permission": "deny",
                "flows": ["ingress"],
                "messages": ["put", "delete", "liveliness_token"],
                "key_exprs": [f"formation/*/{k}" for k in denied],
            }
        )
        subjects.append({"id": f"host-{name}", "cert_common_names": [name]})
        policies.append({"id": f"policy-{name}", "rules": [rule], "subjects": [f"host-{name}"]})
    if not hosts:  # one host only: nothing to tell apart
        return None
    return json.dumps(
        {
            "enabled": True,
            "default_permission": "allow",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        }
    )


def absolute_paths(zenoh: ZenohOptions) -> ZenohOptions:
    """The options with ``--tls DIR``, ``--auth FILE`` and ``--zenoh-config FILE`` made absolute
    (resolved here, before any child is started): every child gets the same path, on this host
    and on every other (docs/multi-host.md: each host keeps its files at that path)."""

    def absolute(path: str | None) -> str | None:
        return None if path is None else str(Path(path).expanduser().resolve())

    return dataclasses.replace(
        zenoh,
        tls_dir=absolute(zenoh.tls_dir),
        auth_file=absolute(zenoh.auth_file),
        config_file=absolute(zenoh.config_file),
    )


def _local(endpoints: tuple[str, ...] | list[str]) -> list[str]:
    """The endpoints as a process on the same host connects to them (0.0.0.0 -> 127.0.0.1)."""
    return [ep.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]") for ep in endpoints]


def _split(endpoint: str) -> tuple[str, str, int]:
    """``tcp/10.0.0.1:7447`` -> ('tcp', '10.0.0.1', 7447); one clear error otherwise."""
    proto, sep, rest = endpoint.partition("/")
    host, colon, port = rest.partition("#")[0].rpartition(":")
    if not sep or not colon or not host or not port.isdigit():
        raise UserError(
            f"--listen {endpoint}: expected PROTOCOL/ADDRESS:PORT, e.g. tcp/127.0.0.1:7447"
        )
    return proto, host, int(port)


def _beside(endpoint: str, offset: int, whose: str, fixed: bool, taken: set[int]) -> str:
    """Another listen endpoint on the same protocol and address as the orchestrator's: its port
    + ``offset`` when that port was given (predictable, for firewalls), else a free port (none of
    ``taken``, the ports this plan already chose)."""
    proto, host, port = _split(endpoint)
    bind = bind_address(host.strip("[]"))
    taken.add(port)
    if not fixed or port == 0:
        while (other := free_tcp_port(bind)) in taken:
            pass
        taken.add(other)
        return f"{proto}/{host}:{other}"
    want = port + offset
    if not port_is_free(bind, want):
        raise UserError(
            f"port {want} (the {whose}, next to the orchestrator's {port} on {host}) is in use: "
            "free it, or choose another orchestrator port"
        )
    return f"{proto}/{host}:{want}"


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


def announce_manual(
    plan: NetworkPlan, run_id: str, join_timeout: float, extra: tuple[str, ...] = ()
) -> None:
    for fid in plan.manual:
        print(
            f"formation run: waiting up to {join_timeout:g} s for follower {fid}, started by hand with:\n"
            f"  {plan.manual_command(run_id, fid, join_timeout, extra)}",
            file=sys.stderr,
            flush=True,
        )
