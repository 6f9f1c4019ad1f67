"""Who may publish what in a TLS run, and which certificate each process presents: the access
control of the run's hubs (:func:`publish_acl`) and the TLS naming (:func:`tls_name`,
:func:`tls_names`), beside the certificates ``formation certs`` makes (``orchestrator/certs.py``).

A process presents its host's certificate (subject CN = the host's name, docs/multi-host.md):
a process of the inventory its machine's, every other one (the world, the recorder, a follower
started by hand on a machine the inventory does not know, a run without inventory) the
orchestrator's host's (``local`` without an inventory).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import secrets
from collections.abc import Iterable, Sequence
from pathlib import Path

from formation.contract.keys import PUBLISHES, follower_publishes
from formation.orchestrator.placement import Placement


def tls_name(placement: Placement, role: str, fid: int | None = None) -> str:
    """The name of the certificate the process presents ('orchestrator' too)."""
    host = placement.host(role, fid)
    return host.name if host is not None else placement.home.name


def tls_names(tls_dir: str) -> list[str]:
    """The hosts with a bundle in ``--tls DIR`` (``DIR/NAME/NAME.pem``, as ``formation certs``
    writes them; the certificate's CN is NAME)."""
    base = Path(tls_dir)
    return (
        sorted(d.name for d in base.iterdir() if (d / f"{d.name}.pem").is_file())
        if base.is_dir()
        else []
    )


# The key of guest_session_id: this process's own, never written anywhere.
_GUEST_KEY = secrets.token_bytes(16)
# Zenoh's link protocols (an access-control subject by protocol matches every session on it).
LINK_PROTOCOLS = (
    "tcp",
    "udp",
    "tls",
    "quic",
    "ws",
    "serial",
    "unixsock-stream",
    "unixpipe",
    "vsock",
)


def _hex_id(raw: str) -> str:
    """32 hex digits that do not start with 0 (Zenoh prints an id without leading zeros)."""
    return ("1" if raw[0] == "0" else raw[0]) + raw[1:32]


def session_ids(followers: Sequence[int], recorder: bool) -> dict[str, str]:
    """A Zenoh session id for each process of a run without TLS or a password ('orchestrator',
    'world', 'leader', 'recorder' when recorded, 'agent/<i>'): 32 random hex digits each, new
    for every run."""
    names = ["orchestrator", "world", "leader", *(["recorder"] if recorder else [])]
    names += [f"agent/{fid}" for fid in followers]
    return {name: _hex_id(secrets.token_hex(16)) for name in names}


def guest_session_id(run_id: str) -> str:
    """One more session id the run's listeners let publish: only the orchestrator's own process
    can compute it (a notebook's ``run()``, a test that injects messages into a run it started),
    from a key it never writes down."""
    return _hex_id(hmac.new(_GUEST_KEY, run_id.encode(), hashlib.sha256).hexdigest())


def run_sessions_acl(zids: Iterable[str]) -> str:
    """The access control of a listener of a run without TLS or a password (JSON5 of
    ``access_control``): the sessions with the run's ids (:func:`session_ids`, and the
    orchestrator's guest, :func:`guest_session_id`) may do anything; any other session may only
    watch: subscribe, query, subscribe to liveliness, and receive, but not publish (put, delete,
    declare a liveliness token), declare a queryable or reply. A peer brokers for its clients
    (it passes a client's puts on to its other peers: docs/architecture.md, "Threat model"), and
    Zenoh refuses no client session; this policy drops a stranger's puts at the listener
    instead, so they reach no subscriber of the listener nor of its peers. The ids are not
    secrets a stranger could not learn (any process on the host can read a command line; the
    handshake does not prove them): this is not authentication, only ``--tls`` is."""
    everything = [*PUBLISHING, *OTHERS]
    watching = [
        "declare_subscriber",
        "query",
        "declare_liveliness_subscriber",
        "liveliness_query",
    ]
    return json.dumps(
        {
            "enabled": True,
            "default_permission": "deny",
            "rules": [
                {
                    "id": "the-run",
                    "permission": "allow",
                    "flows": ["ingress", "egress"],
                    "messages": everything,
                    "key_exprs": ["**"],
                },
                {
                    "id": "watch",
                    "permission": "allow",
                    "flows": ["ingress"],
                    "messages": watching,
                    "key_exprs": ["**"],
                },
                {
                    "id": "be-watched",
                    "permission": "allow",
                    "flows": ["egress"],
                    "messages": everything,
                    "key_exprs": ["**"],
                },
            ],
            "subjects": [
                {"id": "sessions-of-the-run", "zids": sorted(zids)},
                {"id": "any-session", "link_protocols": list(LINK_PROTOCOLS)},
            ],
            "policies": [
                {"id": "the-run", "rules": ["the-run"], "subjects": ["sessions-of-the-run"]},
                {"id": "strangers", "rules": ["watch", "be-watched"], "subjects": ["any-session"]},
            ],
        }
    )


# Zenoh's access-control messages (zenoh 1.10, ``AclMessage``): those that publish, which a host
# may send only on its own keys, and the others, allowed on every key.
PUBLISHING = ("put", "delete", "liveliness_token")
OTHERS = (
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "declare_liveliness_subscriber",
    "liveliness_query",
)


def publish_acl(
    placement: Placement,
    home: str,
    names: Sequence[str],
    followers: Sequence[int],
) -> str | None:
    """A Zenoh access-control policy for the hubs of a TLS run (JSON5 of ``access_control``): a
    peer presenting host NAME's certificate (its CN) may publish (put, delete, liveliness token)
    only the keys of the processes that run on NAME: follower j's only from j's host, the
    leader's only from the leader's; the orchestrator's host (``home``) publishes anything (the
    world, the orchestrator and the recorder run there). The keys of a follower started by hand
    may come from any host of the run (the inventory's, or one with a bundle in --tls DIR): the
    run does not know where a person starts it. Every other message (subscribing, querying,
    replying, liveliness subscriptions) is allowed from every host of the run, and everything
    towards them (egress); a certificate of no host of the run is denied everything.

    Why an allow list with ``default_permission = "deny"``, not deny rules: Zenoh matches a
    message's key expression against a rule's only when the rule's *includes* it (zenoh's
    ``policy_decision_point``: ``nodes_including``). A deny of ``formation/*/agent/2/nbr`` does
    not include a put on ``formation/<run>/agent/*/nbr``, ``.../agent/$*2/nbr`` or
    ``formation/<run>/**``, which all reach a subscriber of agent/2/nbr. An allow of
    ``formation/*/agent/1/**`` includes none of them either: so a host may put only key
    expressions that lie within its own keys, and any wildcard that intersects another host's
    keys is denied (docs/multi-host.md, "TLS")."""
    hosts = sorted({*names, *placement.machines} - {home})
    if not hosts:  # one host only: nothing to tell apart
        return None
    rules: list[dict[str, object]] = [
        {
            "id": "anything-from-home",
            "permission": "allow",
            "flows": ["ingress", "egress"],
            "messages": [*PUBLISHING, *OTHERS],
            "key_exprs": ["**"],
        },
        {
            "id": "anything-to-the-run",
            "permission": "allow",
            "flows": ["egress"],
            "messages": [*PUBLISHING, *OTHERS],
            "key_exprs": ["**"],
        },
        {
            "id": "no-publishing-from-the-run",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": list(OTHERS),
            "key_exprs": ["**"],
        },
    ]
    subjects: list[dict[str, object]] = [{"id": f"host-{home}", "cert_common_names": [home]}]
    policies: list[dict[str, object]] = [
        {"id": f"policy-{home}", "rules": ["anything-from-home"], "subjects": [f"host-{home}"]}
    ]
    for name in hosts:
        own = {
            fid for fid in followers if placement.used and placement.host_name("agent", fid) == name
        }
        own |= set(placement.manual)  # started by hand: wherever a person starts them
        allowed = [k for fid in sorted(own) for k in follower_publishes(fid)]
        if placement.used and placement.inventory.leader == name:
            allowed += PUBLISHES["leader"]
        rule = f"own-keys-of-{name}"
        names_rules = ["anything-to-the-run", "no-publishing-from-the-run"]
        if allowed:
            rules.append(
                {
                    "id": rule,
                    "permission": "allow",
                    "flows": ["ingress"],
                    "messages": list(PUBLISHING),
                    "key_exprs": [f"formation/*/{k}" for k in allowed],
                }
            )
            names_rules.append(rule)
        subjects.append({"id": f"host-{name}", "cert_common_names": [name]})
        policies.append(
            {"id": f"policy-{name}", "rules": names_rules, "subjects": [f"host-{name}"]}
        )
    return json.dumps(
        {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        }
    )
