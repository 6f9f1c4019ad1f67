"""A process's one event queue (``EventQueue``), fed by its Zenoh callbacks, and the join wait on
it: liveliness tokens as they come and go (``wait_for_tokens``, ``track_liveliness``)."""

from __future__ import annotations

import queue
import time
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Protocol

from formation.contract.keys import rel_alive
from formation.transport.lifetime import StopRequested
from formation.transport.session import declare_liveliness_subscriber, declare_subscriber

if TYPE_CHECKING:
    import zenoh


class JoinTimeout(Exception):
    """Some expected processes did not show up before the deadline (exit code 3)."""

    exit_code = 3


Item = tuple[str, str, bytes]  # (tag, key, payload): what a process's queue holds


class ItemSource(Protocol):
    """What :func:`wait_for_tokens` reads: an :class:`EventQueue`, or a
    ``transport.channels.ChannelQueue``."""

    def get(self, timeout: float | None) -> Item | None: ...


class EventQueue:
    """The one queue that every subscriber callback of a process feeds; its loop waits on it
    (``transport/node.py``; the orchestrator and the bench's floor read it directly).

    Zenoh callbacks only push (tag, key, payload bytes) and return: no decoding and never a
    close or undeclare inside a callback (docs/architecture.md, Zenoh pitfall 4). ``get`` always
    has a deadline.

    A subscription with ``stamp`` also notes, per key, when its latest sample arrived
    (``arrived_at``): the orchestrator judges a heartbeat's silence by when it came, not by when
    its own loop got round to it (orchestrator/monitor.py, ``RunMonitor.silent_for``).
    """

    def __init__(self) -> None:
        self._q: queue.SimpleQueue[Item] = queue.SimpleQueue()
        self._arrived: dict[str, float] = {}  # key -> time.monotonic() of its latest sample

    def callback(self, tag: str, stamp: bool = False) -> Callable[[zenoh.Sample], None]:
        q, arrived = self._q, self._arrived

        def on_sample(sample: zenoh.Sample) -> None:
            q.put((tag, str(sample.key_expr), sample.payload.to_bytes()))

        def on_stamped_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            arrived[key] = time.monotonic()
            q.put((tag, key, sample.payload.to_bytes()))

        return on_stamped_sample if stamp else on_sample

    def arrived_at(self, key: str) -> float | None:
        """When the latest sample on ``key`` of a ``stamp`` subscription arrived (handled or
        still queued), or None."""
        return self._arrived.get(key)

    def liveliness_callback(self, tag: str) -> Callable[[zenoh.Sample], None]:
        q = self._q

        def on_sample(sample: zenoh.Sample) -> None:
            kind = "put" if str(sample.kind).upper().endswith("PUT") else "delete"
            q.put((tag, str(sample.key_expr), kind.encode()))

        return on_sample

    def subscribe(
        self,
        session: zenoh.Session,
        key_expr: str,
        tag: str,
        hot: bool = False,
        stamp: bool = False,
    ) -> zenoh.Subscriber:
        """A callback subscriber (``hot`` means nothing here: every sample is pushed; ``stamp``:
        note each key's arrival times, :meth:`arrived_at`)."""
        return declare_subscriber(session, key_expr, self.callback(tag, stamp))

    def subscribe_liveliness(
        self, session: zenoh.Session, key_expr: str, tag: str
    ) -> zenoh.Subscriber:
        return declare_liveliness_subscriber(
            session, key_expr, self.liveliness_callback(tag), history=True
        )

    def push(self, tag: str, key: str, payload: bytes) -> None:
        """For the process itself (e.g. a signal handler asking the loop to stop)."""
        self._q.put((tag, key, payload))

    def get(self, timeout: float | None) -> Item | None:
        """The next item within ``timeout`` seconds (None: until one comes), or None."""
        try:
            return self._q.get(timeout=None if timeout is None else max(timeout, 0.0))
        except queue.Empty:
            return None


def wait_for_tokens(
    events: ItemSource,
    present: set[str],
    expected: Iterable[str],
    deadline_s: float,
    what: str,
    endpoints: str,
    on_other: Callable[[Item], None] | None = None,
) -> None:
    """Wait until every expected liveliness key is in ``present`` (kept up to date from the
    queue's 'alive' items), or raise :class:`JoinTimeout` naming the missing ones. (The nodes
    wait with ``NodeLoop.wait_for_tokens``; this is the bare floor's and the orchestrator's.)"""
    expected = set(expected)
    end = time.monotonic() + deadline_s
    while not expected <= present:
        item = events.get(end - time.monotonic())
        if item is None:
            missing = sorted(expected - present)
            raise JoinTimeout(
                f"{what}: not joined after {deadline_s:g} s: "
                f"{', '.join(short_key(k) for k in missing)} (endpoints tried: {endpoints})"
            )
        track_liveliness(item, present, on_other)


def track_liveliness(
    item: Item,
    present: set[str],
    on_other: Callable[[Item], None] | None = None,
) -> None:
    """Keep ``present`` up to date from a liveliness item; a stop request ends the wait."""
    tag, key, payload = item
    if tag == "stop":
        raise StopRequested(int(payload))
    if tag == "alive":
        if payload == b"put":
            present.add(key)
        else:
            present.discard(key)
    elif on_other is not None:
        on_other(item)


def short_key(key: str) -> str:
    """``agent/3`` from ``formation/<run>/alive/agent/3``."""
    marker = "/" + rel_alive("")
    return key.split(marker, 1)[1] if marker in key else key
