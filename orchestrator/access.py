"""Who may publish what in a TLS run, and which certificate each process presents: the access
control of the run's hubs (:func:`publish_acl`) and the TLS naming (:func:`tls_name`,
:func:`tls_names`), beside the certificates ``formation certs`` makes (``orchestrator/certs.py``).

A process presents its host's certificate (subject CN = the host's name, docs/multi-host.md):
a process of the inventory its machine's, every other one (the world, the recorder, a follower
started by hand on a machine the inventory does not know, a run without inventory) the
orchestrator's host's (``local`` without an inventory).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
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


def publish_acl(
    placement: Placement,
    home: str,
    names: Sequence[str],
    followers: Sequence[int],
) -> str | None:
    """A Zenoh access-control policy for the hubs of a TLS run (JSON5 of ``access_control``): a
    peer presenting host NAME's certificate (its CN) may publish (put, delete, liveliness token)
    only the keys of the processes that run on NAME: follower j's only from j's host, the
    leader's only from the leader's, the world's, the orchestrator's and the recorder's only from
    the orchestrator's host (``home``, unrestricted). The keys of a follower started by hand may
    come from any host of the run (the inventory's, or one with a bundle in --tls DIR): the run
    does not know where a person starts it. Every other message, and every other certificate,
    is allowed (the CA signs only the run's hosts). Zenoh applies a deny over any allow, so each
    host gets one rule listing what it may not publish."""
    hosts = sorted({*names, *placement.machines} - {home})
    rules, subjects, policies = [], [], []
    for name in hosts:
        own = {
            fid for fid in followers if placement.used and placement.host_name("agent", fid) == name
        }
        own |= set(placement.manual)  # started by hand: wherever a person starts them
        denied = [k for fid in followers if fid not in own for k in follower_publishes(fid)]
        for role, keys in PUBLISHES.items():
            if not (role == "leader" and placement.used and placement.inventory.leader == name):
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
