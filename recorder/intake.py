"""What the recorder lets into its books: the one accept function (``contract/accept.py``) on
every sample that reaches it (docs/architecture.md, "Threat model": the recorder).

The recorder keeps evidence, not a law's inputs, so its gate is the accept function with what
fits a log:

1. **the key**: exactly one of the concrete keys of the run that reach its subscriptions
   (``expected_keys``: the relay, the events, the faults, the world's progress and heartbeat,
   the builds and each process's bye; with ``--direct`` every key of the run's processes). A
   put on a key expression (``bye/*``, ``formation/<run>/**``), which reaches every subscriber
   it intersects with its own key expression, or on a key of no process of the run, is
   dropped, cause ``key``: it is not written (no channel of the log is named by a wildcard).
2. **the message**: a msgpack map of this schema version with an integer tick and ``seq``
   (else ``undecodable``, ``version``, ``malformed``);
3. **the sender**: its ``src`` is the process its key belongs to (``bye/agent/3`` and
   ``agent/3/out``: 3; ``events``: the world; ``builds``: the orchestrator; ...): else
   ``sender``.

A sample on one of those keys that fails 2 or 3 is still written to its channel, as it came
(the log is the evidence of what arrived on the run's keys), but it does not enter the books:
no stream of sequence numbers, no bye counts, no relay (``recorder/core.py``). No tick window:
the recorder records every tick, and it tells messages apart by their publisher's sequence
numbers, which already count a repeat (a restart) and a gap (a loss). What the gate drops is
counted by cause (the recorder's summary ``dropped_by_cause``; the row's
``recording_dropped_by_cause``, docs/results.md).

The messages inside a ``world/relay`` are the world's own copies of what it sent and accepted:
the relay passes the gate once, its messages are recorded as the world relays them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from formation.contract.accept import Gate
from formation.contract.keys import (
    BUILDS,
    EVENTS,
    FAULT_DONE,
    FAULT_REQUEST,
    LEADER_STATE,
    WORLD_CLOCK,
    WORLD_PROGRESS,
    WORLD_RELAY,
    WORLD_STATE,
    Keys,
    rel_agent_nbr,
    rel_agent_out,
    rel_bye,
    rel_failed,
    rel_heartbeat,
    rel_world_to,
)
from formation.contract.messages.wire import unpack

ROLES = ("world", "orchestrator", "leader", "recorder")  # the run's processes but the followers


def expected_keys(ids: tuple[int, ...] | list[int], direct: bool) -> dict[str, Any]:
    """Every key (after the run's prefix) that reaches the recorder's subscriptions, and the
    ``src`` of the process it belongs to. ``direct``: it subscribes to the whole run."""
    keys: dict[str, Any] = {
        WORLD_RELAY: "world",
        EVENTS: "world",
        FAULT_REQUEST: "world",
        FAULT_DONE: "orchestrator",
        WORLD_PROGRESS: "world",
        BUILDS: "orchestrator",
        rel_heartbeat("world"): "world",
    }
    for role in ROLES:
        keys[rel_bye(role)] = role
    for i in ids:
        keys[rel_bye("agent", i)] = i
    if direct:
        keys.update({WORLD_CLOCK: "world", WORLD_STATE: "world", LEADER_STATE: "leader"})
        keys[rel_heartbeat("recorder")] = "recorder"
        for i in ids:
            keys[rel_world_to(i)] = "world"
            keys[rel_agent_out(i)] = i
            keys[rel_agent_nbr(i)] = i
            keys[rel_failed("agent", i)] = i  # UTF-8 text: written, counted undecodable
    return keys


def _envelope(payload: bytes) -> dict[str, Any]:
    """The message's map, its schema version, integer tick and ``seq`` checked (MessageError by
    cause: ``undecodable``, ``malformed``, ``version``); of any type: the recorder writes every
    kind."""
    return unpack(payload, None)


def recorder_gate(
    keys: Keys, ids: tuple[int, ...] | list[int], direct: bool, drop: Callable[[str], None]
) -> Gate[dict[str, Any]]:
    """The recorder's gate (the module's docstring): its keys in full, their senders, no tick
    window and no memory (``ident`` gives no tick)."""
    senders = {keys.at(rel): src for rel, src in expected_keys(ids, direct).items()}
    return Gate(senders, _envelope, lambda obj, _payload: (obj.get("src"), None, None, False), drop)
