"""What a receiver lets through: the one gate every per-tick message passes on its way in
(docs/architecture.md, "Threat model").

:func:`accept` is called by every receive path of the lockstep: a follower's inbox and each
neighbour's data (``agent/process.py``: ``AgentNode``), the world's outs and the leader's states
(``world/node.py``: ``WorldNode``). One :class:`Gate` per input holds what the checks need:

1. **the key**: the sample's key expression must be exactly one of the concrete keys this input
   expects (a put on ``agent/*/nbr`` or ``formation/<run>/**`` reaches a subscriber of
   ``agent/2/nbr``, with its own key expression): else cause ``key``;
2. **the message**: it decodes, of the right version and type, every number a finite float64
   where the law takes one (``contract/messages/wire.py``: causes ``undecodable``, ``version``,
   ``malformed``, ``bool``, ``int``, ``uint64``, ``nonfinite``);
3. **the sender**: its ``src`` is the one its key belongs to: else ``sender``;
4. **the tick**: only the ticks the protocol allows for this input, ``now - behind`` to
   ``now + ahead`` (``now`` the receiver's tick, None before its first): else ``early`` or
   ``stale`` (the receiver may say better for an older one, ``old``: ``late``, data its law
   already went without, with network links; or nothing, data of a tick whose link was down,
   which may come after its tick and is let go);
5. **one message per (sender, tick)**: the same again is a ``duplicate`` (not counted when it
   says it is sent again: ``again``); a different one is a ``conflict``, also when the first was
   already used and its tick is over (the gate remembers ``memory`` ticks back). Never first
   come, first served: the receiver is told (``on_conflict``), and a run with emulated links
   stops on it (docs/faults.md).

Each drop is counted by cause (``drop``). The gate costs a dictionary look-up or two and a few
comparisons per message (tests/test_accept.py measures it).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from formation.contract.messages.wire import MessageError

KEY = "key"  # the sample's key expression is not one this input expects
SENDER = "sender"  # src is not the sender of its key
EARLY = "early"  # a tick the receiver is not at yet (beyond now + ahead)
STALE = "stale"  # a tick it is past (before now - behind)
LATE = "late"  # a datum its law already went without (network links)
DUPLICATE = "duplicate"  # the same message for (sender, tick) again
CONFLICT = "conflict"  # a different message for a (sender, tick) it already has
CAUSES = (KEY, SENDER, EARLY, STALE, LATE, DUPLICATE, CONFLICT)

M = TypeVar("M")
# What a gate reads of a decoded message: its sender (None: not checked), its tick (None: no
# tick window nor memory, e.g. a hello), what two messages must share to be the same, and
# whether a repeat of it is expected (not counted).
Ident = tuple[Any, int | None, Hashable | Any, bool]


@dataclass(frozen=True, slots=True)
class Conflict:
    """Two different messages for one (sender, tick) on ``key``."""

    key: str
    sender: Any
    tick: int


class Gate(Generic[M]):
    """One input of one receiver: which keys it takes, from whom, for which ticks, and the
    messages it already has (by sender and tick, ``memory`` ticks back).

    ``senders``: each concrete key this input accepts -> the sender its messages must name.
    ``decode(payload)`` raises MessageError; ``ident(msg, payload)`` -> (sender, tick, content,
    quiet). ``old(sender, tick)``: the cause of a message older than the window (default
    ``stale``), or None to let it go uncounted (remembered all the same). ``drop(cause)`` counts;
    ``on_conflict`` is told of each conflict (it may raise: a run with emulated links stops
    there).
    """

    __slots__ = (
        "ahead",
        "behind",
        "decode",
        "drop",
        "ident",
        "memory",
        "old",
        "on_conflict",
        "pruned",
        "seen",
        "senders",
    )

    def __init__(
        self,
        senders: Mapping[str, Any],
        decode: Callable[[bytes], M],
        ident: Callable[[M, bytes], Ident],
        drop: Callable[[str], None],
        *,
        behind: int = 0,
        ahead: int = 0,
        memory: int = 8,
        old: Callable[[Any, int], str | None] | None = None,
        on_conflict: Callable[[Conflict], None] | None = None,
    ) -> None:
        if not 0 <= behind <= memory:
            raise ValueError(f"a gate remembers {memory} ticks, fewer than behind = {behind}")
        self.senders = dict(senders)
        self.decode = decode
        self.ident = ident
        self.drop = drop
        self.behind, self.ahead, self.memory = behind, ahead, memory
        self.old = old
        self.on_conflict = on_conflict
        self.seen: dict[tuple[Any, int], Any] = {}
        self.pruned = 0  # the oldest tick the memory may still hold

    def forget(self, now: int) -> None:
        """Forget the messages of ticks before ``now - memory`` (the gate does it as ``now``
        grows, every ``memory`` ticks)."""
        oldest = now - self.memory
        seen = self.seen
        for key in [key for key in seen if key[1] < oldest]:
            del seen[key]
        self.pruned = oldest


def accept(gate: Gate[M], key: str, payload: bytes, now: int | None) -> M | None:
    """The message of ``payload`` that arrived on ``key``, if it passes the gate's checks (the
    module's docstring); else None, its cause counted (``gate.drop``). ``now``: the receiver's
    tick for this input (None: no window yet, e.g. a follower before its first inbox)."""
    sender = gate.senders.get(key)
    if sender is None:
        gate.drop(KEY)
        return None
    try:
        msg = gate.decode(payload)
    except MessageError as exc:
        gate.drop(exc.cause)
        return None
    src, k, content, quiet = gate.ident(msg, payload)
    if src is not None and src != sender:
        gate.drop(SENDER)
        return None
    if k is None:
        return msg
    seen = gate.seen
    slot = (sender, k)
    had = seen.get(slot)
    if had is not None:
        if had == content:
            if not quiet:
                gate.drop(DUPLICATE)
            return None
        gate.drop(CONFLICT)
        if gate.on_conflict is not None:
            gate.on_conflict(Conflict(key, sender, k))
        return None
    if now is not None:
        if k > now + gate.ahead:
            gate.drop(EARLY)
            return None
        if k < now - gate.behind:
            cause = STALE if gate.old is None else gate.old(sender, k)
            if cause is not None:
                gate.drop(cause)
                return None
            seen[slot] = content  # let go: it reaches nothing, but a second one is a conflict
            return None
        if now - gate.pruned > 2 * gate.memory:
            gate.forget(now)
    seen[slot] = content
    return msg
