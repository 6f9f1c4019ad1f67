"""The one node loop of a run's processes: the agent, the leader, the world and the recorder.

The runtime owns the loop; a role only answers its inputs (dora's model: "the runtime owns the
loop, an operator only answers on_input"). A process declares once what it listens to and whom
it cannot live without, then waits for what its role needs:

* **inputs, by source**: ``loop.subscribe(key_expr, handler)`` declares a Zenoh subscriber whose
  samples reach ``handler(key, payload)`` (a wildcard's handler gets the concrete key). Every
  source has a handler of its own, so a role that waits on several sources a tick (the world's
  message and its neighbours') adds one ``subscribe`` per source and nothing else changes.
  ``loop.on(tag, handler)`` sets (or replaces) the handler later: items of a source without a
  handler yet are dropped unseen (a process still joining).
* **liveliness**: every token of the run is tracked in ``loop.present``. ``loop.watch(key, role)``
  makes a vanished token end the node with :class:`PeerLeft` naming the role (after ``grace_s``
  if given); ``loop.on_liveliness(key, alive)`` sees every change (the recorder logs them, the
  world loses a follower whose token vanished).
* **waits with deadlines**: ``loop.run_until(ready, deadline_s, waiting_for)`` hands every input to
  its handler until ``ready()`` holds. ``ready`` is a predicate of the role's own state ("every
  out of tick k and the leader's state of tick k + 1 are in", "the run has ended"), never "one
  message = one step". At the deadline the wait calls ``on_timeout()`` if given, or raises
  :class:`DeadlinePassed` saying how long it waited and for what.
* **timers**: ``loop.every(period_s, fn)`` calls ``fn`` between inputs at least that often (the
  recorder flushes its file so), and a time-dependent ``ready`` is looked at as often.
  ``loop.timer(fn)`` is a one-shot timer a handler arms (``.arm(delay_s)``) and disarms: a
  follower's wait for a neighbour's data of the tick (``run.link_timeout_ms``).
* **stop**: SIGTERM / SIGINT (``transport.lifetime.install_stop_signals``) put a stop item in the
  queue; it ends any wait with :class:`StopRequested`.

Items come from one queue: :class:`transport.events.EventQueue`, which Zenoh callbacks feed a
sample at a time, or :class:`BatchedQueue`, which takes what Zenoh's own FIFO handlers hold in
batches every few milliseconds (the recorder: one wake-up for many messages).

``orchestrator/bench/floor.py`` (the bench's bare floor) does not use this loop on purpose: it
measures Zenoh and the event queue without any of the runtime.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from formation.transport.channels import ChannelQueue
from formation.transport.events import EventQueue, Item, JoinTimeout, short_key
from formation.transport.lifetime import StopRequested

if TYPE_CHECKING:
    import zenoh

ALIVE = "alive"  # the tag of liveliness items (payload b"put" or b"delete")
STOP = "stop"  # the tag of a stop request (payload: the exit code)

Handler = Callable[[str, bytes], None]  # (key, payload)


class DeadlinePassed(Exception):
    """A wait reached its deadline: ``waiting_for`` says what it waited for."""

    def __init__(self, waiting_for: str, seconds: float) -> None:
        self.waiting_for, self.seconds = waiting_for, seconds
        super().__init__(f"waited {seconds:g} s for {waiting_for}")


class PeerLeft(Exception):
    """A watched process's liveliness token vanished: this node cannot go on."""

    def __init__(self, role: str, key: str) -> None:
        self.role, self.key = role, key
        super().__init__(f"the {role} left")


class Queue(Protocol):
    """Where a node loop's items come from."""

    def get(self, timeout: float | None) -> Item | None: ...

    def push(self, tag: str, key: str, payload: bytes) -> None: ...

    def subscribe(
        self, session: zenoh.Session, key_expr: str, tag: str, hot: bool = False
    ) -> zenoh.Subscriber: ...

    def subscribe_liveliness(
        self, session: zenoh.Session, key_expr: str, tag: str
    ) -> zenoh.Subscriber: ...


class NodeLoop:
    """A process's inputs, liveliness and waits (the module's docstring says how to use it)."""

    def __init__(self, session: zenoh.Session | None = None, events: Queue | None = None) -> None:
        self.session = session
        self.queue: Queue = events if events is not None else ChannelQueue()
        self.present: set[str] = set()
        self.handlers: dict[str, Handler] = {}
        self.watched: dict[str, tuple[str, float]] = {}  # token key -> (role, grace_s)
        self.on_liveliness: Callable[[str, bool], None] | None = None
        self.stopped: int | None = None  # the exit code of a stop request, once one came
        self._leaving: dict[str, float] = {}  # watched keys gone (with a grace): when they end it
        self._timers: list[_Timer] = []
        self._declared: list[zenoh.Subscriber] = []

    # ---- declaring -----------------------------------------------------------------------

    def subscribe(
        self,
        key_expr: str,
        handler: Handler | None = None,
        tag: str | None = None,
        *,
        hot: bool = False,
    ) -> str:
        """A Zenoh subscriber on ``key_expr`` whose samples reach ``handler(key, payload)``;
        returns its tag (``key_expr`` unless given), for :meth:`on`. ``hot``: an input of every
        tick, taken from Zenoh's channel by this thread (``transport/channels.py``); the others
        (rare: events, byes, faults) come through a callback."""
        if self.session is None:
            raise RuntimeError("a node loop without a session cannot subscribe")
        tag = key_expr if tag is None else tag
        if handler is not None:
            self.handlers[tag] = handler
        self._declared.append(self.queue.subscribe(self.session, key_expr, tag, hot=hot))
        return tag

    def expect(self, next_tag: Callable[[], str | None]) -> None:
        """Tell the queue which hot input the role's next step needs (the tag of its
        subscription, or None): the loop blocks on that one (``transport/channels.py``)."""
        if isinstance(self.queue, ChannelQueue):
            self.queue.expect = next_tag

    def subscribe_liveliness(self, key_expr: str) -> None:
        """Track the liveliness tokens under ``key_expr`` (those already there included)."""
        if self.session is None:
            raise RuntimeError("a node loop without a session cannot subscribe")
        self._declared.append(self.queue.subscribe_liveliness(self.session, key_expr, ALIVE))

    def on(self, tag: str, handler: Handler) -> None:
        """Hand the items tagged ``tag`` to ``handler(key, payload)`` from now on."""
        self.handlers[tag] = handler

    def watch(self, key: str, role: str, grace_s: float = 0.0) -> None:
        """From now on, token ``key`` vanishing (and staying away ``grace_s``) ends the node."""
        self.watched[key] = (role, grace_s)

    def watch_present(self, roles: dict[str, str]) -> None:
        """Watch those of these tokens (key -> role) that are present now."""
        for key, role in roles.items():
            if key in self.present:
                self.watch(key, role)

    def unwatch(self) -> None:
        """Peers leaving is the normal end from here on."""
        self.watched.clear()
        self._leaving.clear()

    def every(self, period_s: float, fn: Callable[[], None]) -> None:
        """Call ``fn()`` between inputs at least every ``period_s`` while waiting."""
        self._timers.append(_Timer(time.monotonic() + period_s, period_s, fn))

    def timer(self, fn: Callable[[], None]) -> OneShot:
        """A one-shot timer, disarmed: ``arm(delay_s)`` makes the loop call ``fn()`` once that
        much later (between inputs), ``disarm()`` takes it back. A handler may arm it."""
        timer = OneShot(math.inf, None, fn)
        self._timers.append(timer)
        return timer

    def drop(self, timer: OneShot) -> None:
        """Forget a one-shot timer (a wait's own: the loop's later waits go without it)."""
        self._timers = [t for t in self._timers if t is not timer]

    def close(self) -> None:
        """Undeclare the subscribers and stop the queue's waker (the session closes after)."""
        for sub in self._declared:
            sub.undeclare()
        self._declared.clear()
        if isinstance(self.queue, ChannelQueue):
            self.queue.close()

    # ---- one item ------------------------------------------------------------------------

    def handle(self, item: Item) -> None:
        tag, key, payload = item
        handler = self.handlers.get(tag)
        if handler is not None:
            handler(key, payload)
        elif tag == ALIVE:
            self._liveliness(key, payload == b"put")
        elif tag == STOP:
            self.stopped = int(payload)
            raise StopRequested(self.stopped)

    def _liveliness(self, key: str, alive: bool) -> None:
        if alive:
            self.present.add(key)
            self._leaving.pop(key, None)
        else:
            self.present.discard(key)
        if self.on_liveliness is not None:
            self.on_liveliness(key, alive)
        if not alive and key in self.watched:
            role, grace_s = self.watched[key]
            if grace_s <= 0.0:
                raise PeerLeft(role, key)
            self._leaving.setdefault(key, time.monotonic() + grace_s)

    # ---- waiting -------------------------------------------------------------------------

    def run_until(
        self,
        ready: Callable[[], bool],
        deadline_s: float | None,
        waiting_for: str | Callable[[], str],
        on_timeout: Callable[[], None] | None = None,
        *,
        idle: bool = False,
    ) -> None:
        """Hand every input to its handler until ``ready()``.

        ``deadline_s``: how long to wait, or with ``idle`` how long since the last input (a peer
        that "sends nothing for this long"). At the deadline: ``on_timeout()`` if given (it
        raises, or the wait ends there), else :class:`DeadlinePassed` with ``waiting_for`` (a
        string, or a function giving it then). ``None``: no deadline of its own, only for a loop
        that watches a peer: the wait ends at the latest when that peer's token goes.
        """
        if deadline_s is None and not self.watched:
            raise ValueError(
                f"waiting for {_text(waiting_for)} without a deadline and without a watched peer"
            )
        if self._timers or deadline_s is None or any(g > 0.0 for _r, g in self.watched.values()):
            self._run_timed(ready, deadline_s, waiting_for, on_timeout, idle)
            return
        get, handle, now = self.queue.get, self.handle, time.monotonic
        end = now() + deadline_s
        while not ready():
            item = get(end - now())
            if item is None:
                self._timed_out(deadline_s, waiting_for, on_timeout)
                return
            handle(item)
            if idle:
                end = now() + deadline_s

    def _run_timed(
        self,
        ready: Callable[[], bool],
        deadline_s: float | None,
        waiting_for: str | Callable[[], str],
        on_timeout: Callable[[], None] | None,
        idle: bool,
    ) -> None:
        """:meth:`run_until` with timers, peers leaving after a grace, or no deadline."""
        now = time.monotonic
        end = math.inf if deadline_s is None else now() + deadline_s
        due = self._next_due()
        while not ready():
            t = now()
            if t >= due:
                self._fire_due(t)
                due = self._next_due()
                if ready():  # a time-dependent predicate: looked at as often as the timers run
                    return
            if t >= end:
                assert deadline_s is not None
                self._timed_out(deadline_s, waiting_for, on_timeout)
                return
            wake = min(end, due)
            item = self.queue.get(None if wake == math.inf else wake - t)
            if item is None:
                continue  # a timer, a grace or the deadline is due: looked at above
            self.handle(item)
            due = (
                self._next_due()
            )  # a watched peer may have started its grace, a handler armed a timer
            if idle and deadline_s is not None:
                end = now() + deadline_s

    def _next_due(self) -> float:
        """When the next timer or grace is due (inf: none)."""
        due = math.inf  # (no list built: it runs after every input)
        for timer in self._timers:
            if timer.due < due:
                due = timer.due
        for when in self._leaving.values():
            if when < due:
                due = when
        return due

    def fire_timers(self) -> None:
        """Run the timers that are due now (for a process that waits outside the loop, e.g. the
        world pacing its ticks with a sleep)."""
        self._fire_due(time.monotonic())

    def _fire_due(self, t: float) -> None:
        """Run the timers that are due; a watched peer whose grace ran out ends the node."""
        for timer in self._timers:
            if t >= timer.due:
                timer.due = math.inf if timer.period_s is None else t + timer.period_s
                timer.fn()
        for key, when in self._leaving.items():
            if t >= when:
                raise PeerLeft(self.watched[key][0], key)

    @staticmethod
    def _timed_out(
        deadline_s: float,
        waiting_for: str | Callable[[], str],
        on_timeout: Callable[[], None] | None,
    ) -> None:
        if on_timeout is None:
            raise DeadlinePassed(_text(waiting_for), deadline_s)
        on_timeout()

    def wait_for_tokens(
        self, expected: Iterable[str], deadline_s: float, what: str, endpoints: str
    ) -> None:
        """Until every expected liveliness key is present (other inputs go to their handlers),
        or :class:`JoinTimeout` naming the missing ones and the endpoints tried."""
        wanted = set(expected)

        def missing() -> None:
            names = ", ".join(short_key(k) for k in sorted(wanted - self.present))
            raise JoinTimeout(
                f"{what}: not joined after {deadline_s:g} s: {names} (endpoints tried: {endpoints})"
            )

        self.run_until(lambda: wanted <= self.present, deadline_s, what, on_timeout=missing)

    def drain(self) -> None:
        """Hand every input already queued to its handler without waiting (a process's last look
        before it closes). A stop request or a peer leaving ends nothing any more here."""
        while (item := self.queue.get(0.0)) is not None:
            try:
                self.handle(item)
            except (StopRequested, PeerLeft):
                pass


@dataclass
class _Timer:
    due: float  # time.monotonic() of the next call (inf: none)
    period_s: float | None  # None: one-shot
    fn: Callable[[], None]


class OneShot(_Timer):
    """A one-shot timer of a node loop (:meth:`NodeLoop.timer`)."""

    def arm(self, delay_s: float) -> None:
        self.due = time.monotonic() + delay_s

    def disarm(self) -> None:
        self.due = math.inf

    @property
    def armed(self) -> bool:
        return self.due != math.inf


def _text(waiting_for: str | Callable[[], str]) -> str:
    return waiting_for if isinstance(waiting_for, str) else waiting_for()


class BatchedQueue:
    """A node loop's queue that takes Zenoh's samples in batches: each subscriber has a FIFO
    handler of its own, and ``get`` empties them all every ``period_s`` (and at once when asked
    with no wait). A wake-up per message costs ~50 us of CPU in Python, more than writing the
    message; one wake-up for many is what keeps the recorder cheap (docs/logs.md).

    Stop requests (``push``) go through a queue of their own and wake a waiting ``get`` at once.
    """

    def __init__(self, period_s: float, depth: int, liveliness_depth: int = 4096) -> None:
        self.period_s = period_s
        self.depth = depth
        self.liveliness_depth = liveliness_depth
        self._sources: list[tuple[str, bool, zenoh.Subscriber]] = []  # (tag, liveliness?, sub)
        self._ready: deque[Item] = deque()
        self._control = EventQueue()

    def subscribe(
        self, session: zenoh.Session, key_expr: str, tag: str, hot: bool = False
    ) -> zenoh.Subscriber:
        import zenoh

        sub = session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(self.depth))
        self._sources.append((tag, False, sub))
        return sub

    def subscribe_liveliness(
        self, session: zenoh.Session, key_expr: str, tag: str
    ) -> zenoh.Subscriber:
        import zenoh

        sub = session.liveliness().declare_subscriber(
            key_expr, zenoh.handlers.FifoChannel(self.liveliness_depth), history=True
        )
        self._sources.insert(0, (tag, True, sub))  # liveliness first, as a batch is taken
        return sub

    def push(self, tag: str, key: str, payload: bytes) -> None:
        self._control.push(tag, key, payload)

    def _take(self) -> None:
        ready = self._ready
        for tag, liveliness, sub in self._sources:
            while (sample := sub.try_recv()) is not None:
                if liveliness:
                    kind = b"put" if str(sample.kind).upper().endswith("PUT") else b"delete"
                    ready.append((tag, str(sample.key_expr), kind))
                else:
                    ready.append((tag, str(sample.key_expr), sample.payload.to_bytes()))

    def get(self, timeout: float | None) -> Item | None:
        ready = self._ready
        if ready:
            return ready.popleft()
        end = math.inf if timeout is None else time.monotonic() + max(timeout, 0.0)
        while True:
            item = self._control.get(0.0)  # a stop request first, once per batch
            if item is not None:
                return item
            self._take()
            if ready:
                return ready.popleft()
            wait = min(self.period_s, end - time.monotonic())
            if wait <= 0.0:
                return None
            item = self._control.get(wait)
            if item is not None:
                return item
