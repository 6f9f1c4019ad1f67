"""The network plan of a run: where the orchestrator (and the world, and the recorder) listen,
what every child connects to, and on which endpoint each follower listens for its graph
neighbours; which host runs what is the placement's (``orchestrator/placement.py``), and the
access control and TLS naming are ``orchestrator/access.py``'s.

Endpoints are explicit (multicast scouting stays off unless ``--multicast``). When the
orchestrator listens (the default: 127.0.0.1 on a free port; ``--listen``; or an inventory) the
run is a **star**: gossip is off everywhere; the world listens on its own endpoint on the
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
from formation.orchestrator.access import (
    guest_session_id,
    publish_acl,
    run_sessions_acl,
    session_ids,
    tls_name,
    tls_names,
)
from formation.orchestrator.placement import Placement
from formation.transport.options import ZenohOptions
from formation.transport.ports import bind_address, free_port_for, free_tcp_port, port_is_free
from formation.transport.tls import check_tls_dir

MANUAL_TLS_HOST = "HOST"  # the placeholder of an unknown machine's certificate name


@dataclass(frozen=True)
class NetworkPlan:
    own: ZenohOptions  # the orchestrator's session
    base: ZenohOptions  # what the followers and the leader get (connect endpoints, lease, security)
    placement: Placement  # which host runs each process, and who is started by hand
    world_listen: tuple[str, ...] = ()  # star: where the world listens (empty: not a star)
    recorder_listen: tuple[str, ...] = ()  # star and recorded: where the recorder listens
    hub_connect: tuple[
        str, ...
    ] = ()  # star: the orchestrator's endpoints as the children reach them
    # star: the listeners' access control (with TLS publish_acl, else run_sessions_acl)
    acl: tuple[tuple[str, str], ...] = ()
    # star without TLS: each process's Zenoh session id ('world', 'agent/3', ...), which
    # run_sessions_acl lets in (a restarted follower takes its first process's)
    zids: dict[str, str] = dataclasses.field(default_factory=dict)
    # star: follower -> the endpoint it listens on for its neighbours, and the ones it connects to
    neighbour_listen: dict[int, str] = dataclasses.field(default_factory=dict)
    neighbour_connect: dict[int, tuple[str, ...]] = dataclasses.field(default_factory=dict)

    @property
    def star(self) -> bool:
        return bool(self.world_listen)

    @property
    def connect(self) -> str:
        return ", ".join(self.base.connect)

    @property
    def manual(self) -> tuple[int, ...]:
        """The followers started by hand."""
        return self.placement.manual

    def options(self, role: str, fid: int | None = None) -> ZenohOptions:
        """The Zenoh options of one child ('world', 'leader', 'agent', 'recorder'), with its
        session id when the plan gives one (a star without TLS)."""
        opts = self._options(role, fid)
        zid = self.zids.get(role if fid is None or role != "agent" else f"agent/{fid}")
        if zid is None:
            return opts
        return dataclasses.replace(opts, extra=(*opts.extra, ("id", json.dumps(zid))))

    def _options(self, role: str, fid: int | None = None) -> ZenohOptions:
        """The Zenoh options of one child ('world', 'leader', 'agent', 'recorder').

        Star: the world listens on its endpoint and connects to the orchestrator; the recorder
        listens on its own and connects to the orchestrator and the world; the leader and the
        followers connect to all of those and listen nowhere. With TLS each presents its host's
        certificate (the world and the recorder: the orchestrator's host's).
        Not a star (``--connect``): every child connects where the orchestrator does; with TLS it
        listens on a TLS endpoint of its host's address, so that gossip peers can reach it."""
        tls_host = tls_name(self.placement, role, fid) if self.base.tls_dir else None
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
                # hubs' access control too, so a neighbour's host may publish only its own keys
                # there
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
        address = self.placement.address(role, fid) or self.placement.home.address
        return dataclasses.replace(self.base, tls_host=tls_host, listen=(f"tls/{address}:0",))

    def manual_tls_host(self, fid: int) -> str | None:
        """The certificate a hand-started follower presents (``--tls-host``) in its printed
        command: its machine's name when the inventory knows the machine (``manual = true``),
        else MANUAL_TLS_HOST, which the person replaces with that machine's bundle's name."""
        if not self.base.tls_dir:
            return None
        host = self.placement.host("agent", fid)
        return host.name if host is not None else MANUAL_TLS_HOST

    def manual_command(
        self, run_id: str, fid: int, join_timeout: float, extra: tuple[str, ...] = ()
    ) -> str:
        """What a person types on another machine to start follower fid by hand (one shell line:
        arguments quoted where they need it, e.g. a listening follower's access-control policy)."""
        opts = dataclasses.replace(
            self.options("agent", fid), lease_ms=None, tls_host=self.manual_tls_host(fid)
        )
        args = shlex.join([*opts.as_args(), *extra])
        head = f"formation agent --id {fid} --run {run_id} --join-timeout {join_timeout:g}"
        return f"{head} {args}".strip()


def plan_network(
    zenoh: ZenohOptions,
    placement: Placement,
    recorder: bool = False,
    followers: Sequence[int] = (),
    edges: Sequence[tuple[int, int]] = (),
    run_id: str = "",
) -> NetworkPlan:
    """Work out the endpoints from the flags and the placement (an inventory's, and the
    followers started by hand). ``run_id``: the run's, for the guest session id of a run
    without TLS or a password (``orchestrator/access.py: guest_session_id``).

    * ``--listen`` given: the orchestrator listens there; children connect to it
      (0.0.0.0 becomes 127.0.0.1 for local children).
    * ``--connect`` only: everyone connects there (e.g. a Zenoh router you run): no star.
    * an inventory: the orchestrator listens on its host's address, port ``hosts.port`` or free.
    * neither: 127.0.0.1 on a free port.

    The files of ``--tls``, ``--auth`` and ``--zenoh-config`` are passed on as absolute paths of
    this host (:func:`absolute_paths`): a relative one would be looked up in a remote home.

    A star with TLS and the run's ``followers`` given: the hubs (the orchestrator, the world, the
    recorder, and each follower that listens for its neighbours) get an access-control policy so
    that each host may publish only its own processes' keys (``orchestrator/access.py``:
    ``publish_acl``).

    ``--manual`` followers need an address other machines reach: ``--listen``, ``--connect`` or an
    inventory, else one clear error (127.0.0.1 would be silently unreachable).

    When the orchestrator listens (and ``--connect`` is not given, in peer mode) the plan is a
    star: the world listens on the orchestrator's host address, on the orchestrator's port + 1
    when that port is fixed (``hosts.port``, ``--listen ...:7447``) else a free one; a recorded
    run's recorder (``recorder``) on port + 2 or a free one. The followers' links to their graph
    neighbours (``edges``): :func:`neighbour_links`.
    """
    zenoh = absolute_paths(zenoh)
    proto = "tls" if zenoh.tls_dir else "tcp"
    if placement.manual_flag and not (zenoh.listen or zenoh.connect or placement.used):
        ids = ",".join(map(str, placement.manual_flag))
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
        home, port = placement.home.address, placement.inventory.port
        listen = (f"{proto}/{home}:{port or free_tcp_port(bind_address(home))}",)
    else:
        listen = (f"{proto}/127.0.0.1:{free_tcp_port()}",)
    home_tls = tls_name(placement, "orchestrator") if zenoh.tls_dir else None
    if zenoh.tls_dir:
        check_tls_dir(zenoh.tls_dir, zenoh.tls_host or home_tls)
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
        return NetworkPlan(own=own, base=base, placement=placement)
    fixed = bool(zenoh.listen) or bool(placement.used and placement.inventory.port)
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
        )
        if zenoh.tls_dir and followers
        else None
    )
    zids: dict[str, str] = {}
    if policy is not None:
        acl = (("access_control", policy),)
    elif not zenoh.tls_dir and not zenoh.auth_file and followers:
        # neither TLS nor a password: the listeners let in only the run's own sessions (a
        # stranger's, which a peer would broker for as a client, stays deaf and mute:
        # docs/architecture.md, "Threat model")
        zids = session_ids(followers, recorder)
        guest = guest_session_id(run_id) if run_id else None
        acl = (("access_control", run_sessions_acl([*zids.values(), *([guest] if guest else [])])),)
    own = dataclasses.replace(
        zenoh,
        listen=listen,
        tls_host=zenoh.tls_host or home_tls,
        connect_timeout_s=None,
        gossip=False,
        extra=(
            *zenoh.extra,
            *acl,
            *((("id", json.dumps(zids["orchestrator"])),) if zids else ()),
        ),
    )
    connect = (*hub, *_local(world_listen), *_local(recorder_listen))
    base = dataclasses.replace(
        zenoh, connect=connect, listen=(), tls_host=None, connect_timeout_s=None, gossip=False
    )
    listens, connects = neighbour_links(edges, placement, listen[0], fixed, taken)
    return NetworkPlan(
        own=own,
        base=base,
        placement=placement,
        world_listen=world_listen,
        recorder_listen=recorder_listen,
        hub_connect=hub,
        acl=acl,
        zids=zids,
        neighbour_listen=listens,
        neighbour_connect=connects,
    )


def neighbour_links(
    edges: Sequence[tuple[int, int]],
    placement: Placement,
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
    proto, hub_host, port = _split(hub)
    local = "127.0.0.1" if hub_host in ("0.0.0.0", "[::]") else hub_host

    def address(fid: int) -> str:
        return placement.address("agent", fid) or local

    listens: dict[int, str] = {}
    connects: dict[int, list[str]] = {}
    for a, b in sorted((min(e), max(e)) for e in edges):
        if placement.unknown_machine(a) and placement.unknown_machine(b):
            raise UserError(
                f"followers {a} and {b} are graph neighbours and both started by hand on machines "
                "the placement does not know: they cannot link to each other; place one of them "
                "on a machine of [hosts.machines] (docs/multi-host.md)"
            )
        server, client = (b, a) if placement.unknown_machine(a) else (a, b)
        if server not in listens:
            if fixed and port and placement.remote("agent", server):
                want = port + 2 + server
            else:
                while (want := free_port_for(address(server))) in taken:
                    pass
            taken.add(want)
            listens[server] = f"{proto}/{address(server)}:{want}"
        connects.setdefault(client, []).append(listens[server])
    return listens, {fid: tuple(eps) for fid, eps in connects.items()}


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


def announce_manual(
    plan: NetworkPlan, run_id: str, join_timeout: float, extra: tuple[str, ...] = ()
) -> None:
    for fid in plan.manual:
        print(
            f"formation run: waiting up to {join_timeout:g} s for follower {fid}, started by hand "
            "with:\n"
            f"  {plan.manual_command(run_id, fid, join_timeout, extra)}",
            file=sys.stderr,
            flush=True,
        )
