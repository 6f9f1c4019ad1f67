"""A node loop's queue that costs little per message: the hot inputs of a tick sit in Zenoh's own
ring channels, and the process's main thread takes them out itself.

Why (docs/benchmarks.md, "The receive path"): with a Python callback per subscriber, every sample
takes the GIL on one of Zenoh's threads, runs Python there, and wakes the main thread through a
queue; at N = 50 that is most of a follower's CPU. Here no Python runs on Zenoh's threads for a
hot input: the sample waits in a :class:`zenoh.handlers.RingChannel` until the main thread
``try_recv()``\\s it, or ``recv()``\\s it while blocked inside Rust without the GIL.

The main thread waits on one channel at a time: the one the role says its next step needs
(``expect``, a function giving a subscription's tag: a follower's inbox, then each neighbour it
still waits for; the world's outs, then the leader's state). Everything else that must end such
a wait reaches it as a **wake-up**, an empty sample put on the key being waited on with
``allowed_destination=SESSION_LOCAL`` (it never leaves the process):

* a deadline (the wait's own, a timer of the loop): a waker thread sleeps until it and puts the
  wake-up; no polling;
* an item of a cold subscription (the run's events, byes, faults: rare) or of liveliness: their
  Python callbacks push the item onto the control queue, then ask the waker to wake the main
  thread;
* a signal (SIGTERM, SIGINT): a thread blocked in Rust runs no Python signal handler, so the
  signal's byte on ``signal.set_wakeup_fd`` wakes the waker, which wakes the main thread; the
  handler then runs there and pushes its stop item.

Wake-ups carry no data: an empty payload is never a message of the run (every message is a
msgpack map), and one that arrives late, on a channel no longer waited on, is skipped unseen.

A full ring drops its oldest sample instead of blocking Zenoh's receive thread, so a flood from a
stranger cannot stall the process or its liveliness; a message of the run lost so is a lost
message, which the lockstep reports (a stall naming its path). ``DEPTH`` is far above what one
tick holds (the world's outs channel holds N outs a tick).
"""

from __future__ import annotations

import collections
import math
import os
import queue
import select
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from formation.transport.events import Item
from formation.transport.session import (
    declare_liveliness_subscriber,
    declare_ring_subscriber,
    declare_subscriber,
    put_local,
)

if TYPE_CHECKING:
    import zenoh

DEPTH = 4096  # samples a hot subscription holds before its oldest is dropped


def wake_key(key_expr: str) -> str:
    """A concrete key that ``key_expr`` matches, for its wake-ups: each wildcard chunk
    (``*``, ``**``, ``$*``) becomes ``_wake``."""
    return "/".join("_wake" if "*" in chunk else chunk for chunk in key_expr.split("/"))


@dataclass
class _Channel:
    tag: str
    sub: zenoh.Subscriber  # with a RingChannel handler: try_recv() / recv()
    wake_key: str


class ChannelQueue:
    """The node loop's queue over ring channels (the module's docstring says how it works).

    ``subscribe(..., hot=True)`` puts a subscription's samples in a ring channel of its own;
    the others, and liveliness, go through callbacks onto the control queue. ``expect`` (set by
    the role through :meth:`transport.node.NodeLoop.expect`) names the hot subscription to block
    on; without one, the first hot one (every wake-up reaches whichever is waited on).
    """

    def __init__(self, depth: int = DEPTH) -> None:
        self.depth = depth
        self.expect: Callable[[], str | None] = _nothing
        self._hot: list[_Channel] = []
        self._by_tag: dict[str, _Channel] = {}
        self._control: queue.SimpleQueue[Item] = queue.SimpleQueue()
        self._waker: _Waker | None = None
        self._taken: collections.deque[Item] = collections.deque()  # drained, not handed yet

    # ---- declaring -----------------------------------------------------------------------

    def subscribe(
        self, session: zenoh.Session, key_expr: str, tag: str, hot: bool = False
    ) -> zenoh.Subscriber:
        self._start(session)
        if not hot:
            return declare_subscriber(session, key_expr, self._callback(tag))
        sub = declare_ring_subscriber(session, key_expr, self.depth)
        channel = _Channel(tag, sub, wake_key(key_expr))
        self._hot.append(channel)
        self._by_tag[tag] = channel
        return sub

    def subscribe_liveliness(
        self, session: zenoh.Session, key_expr: str, tag: str
    ) -> zenoh.Subscriber:
        self._start(session)
        put, wake = self._control.put, self._wake_main

        def on_token(sample: zenoh.Sample) -> None:
            kind = b"put" if str(sample.kind).upper().endswith("PUT") else b"delete"
            put((tag, str(sample.key_expr), kind))
            wake()

        return declare_liveliness_subscriber(session, key_expr, on_token, history=True)

    def _callback(self, tag: str) -> Callable[[zenoh.Sample], None]:
        put, wake = self._control.put, self._wake_main

        def on_sample(sample: zenoh.Sample) -> None:
            put((tag, str(sample.key_expr), sample.payload.to_bytes()))
            wake()

        return on_sample

    def _start(self, session: zenoh.Session) -> None:
        if self._waker is None:
            self._waker = _Waker(session, lambda: self._control.put(_SIGNALLED))

    def _wake_main(self) -> None:
        if self._waker is not None:
            self._waker.kick()

    def push(self, tag: str, key: str, payload: bytes) -> None:
        """For the process itself (a signal handler asking the loop to stop)."""
        self._control.put((tag, key, payload))
        self._wake_main()

    def close(self) -> None:
        """Stop the waker thread (the loop's subscribers are undeclared by the loop)."""
        if self._waker is not None:
            self._waker.stop()
            self._waker = None

    # ---- taking --------------------------------------------------------------------------

    def _scan(self) -> Item | None:
        """The next sample the hot channels hold (wake-ups skipped), without waiting: every
        channel is drained at once, in the order they were declared, and the samples handed
        out one by one (one pass over the channels per wake-up, not one per sample)."""
        taken = self._taken
        if not taken:
            for channel in self._hot:
                recv, tag = channel.sub.try_recv, channel.tag
                while (sample := recv()) is not None:
                    payload = sample.payload.to_bytes()
                    if payload:
                        taken.append((tag, str(sample.key_expr), payload))
            if not taken:
                return None
        return taken.popleft()

    def get(self, timeout: float | None) -> Item | None:
        """The next item within ``timeout`` seconds (None: until one comes), or None."""
        control = self._control
        end = math.inf if timeout is None else time.monotonic() + max(timeout, 0.0)
        while True:
            if not control.empty():  # (only this thread takes from it: get_nowait cannot fail)
                got = control.get_nowait()
                if got is not _SIGNALLED:
                    return got
                continue  # the signal's handler has run by now: its stop item is queued
            item = self._scan()
            if item is not None:
                return item
            if time.monotonic() >= end:
                return None
            waker = self._waker
            if waker is None or not self._hot:  # cold inputs only: their callbacks feed control
                try:
                    got = control.get(timeout=None if end == math.inf else end - time.monotonic())
                except queue.Empty:
                    return None
                if got is not _SIGNALLED:
                    return got
                continue
            channel = self._by_tag.get(self.expect() or "") or self._hot[0]
            waker.arm(channel.wake_key, end)
            try:
                if not control.empty():  # pushed before the waker knew where to wake us
                    continue
                sample = channel.sub.recv()
            finally:
                waker.disarm()
            payload = sample.payload.to_bytes()
            if payload:
                return channel.tag, str(sample.key_expr), payload
            # a wake-up: look again at the control queue, the channels and the deadline


def _nothing() -> str | None:
    return None


# What the waker puts on the control queue on a signal: a main thread waiting on that queue (no
# hot input yet: the join) wakes, and the signal's handler, which the kernel may have delivered
# to another thread, runs there; the item itself is skipped.
_SIGNALLED: Item = ("signalled", "", b"")


class _Waker(threading.Thread):
    """The thread that ends the main thread's blocked ``recv()``: at the armed deadline, when
    kicked (a cold item, a stop) and on a signal (``signal.set_wakeup_fd``), it puts a wake-up
    on the key the main thread waits on, if it waits; on a signal also ``on_signal()`` (for a
    main thread that waits on the control queue)."""

    def __init__(self, session: zenoh.Session, on_signal: Callable[[], None]) -> None:
        super().__init__(name="formation-waker", daemon=True)
        self._session = session
        self._on_signal = on_signal
        self._lock = threading.Lock()
        self._key: str | None = None  # the key the main thread blocks on (None: not blocked)
        self._due = math.inf  # when to wake it
        self._sleeping_until = math.inf  # what the waker thread sleeps towards
        self._closed = False
        self._kick_r, self._kick_w = os.pipe()
        self._sig_r, sig_w = os.pipe()
        for fd in (self._kick_r, self._kick_w, self._sig_r, sig_w):
            os.set_blocking(fd, False)
        self._sig_w: int | None = sig_w
        self._previous_fd: int | None  # the wakeup fd before this loop's (None: not set here)
        try:  # only the main thread may; a loop made elsewhere (a test) does without
            self._previous_fd = signal.set_wakeup_fd(sig_w, warn_on_full_buffer=False)
        except ValueError:
            self._previous_fd = None
            os.close(sig_w)
            self._sig_w = None
        self.start()

    def arm(self, key: str, due: float) -> None:
        """The main thread blocks on ``key`` until ``due`` (time.monotonic()) at the latest."""
        with self._lock:
            self._key, self._due = key, due
            earlier = due < self._sleeping_until
        if earlier:  # the waker sleeps towards a later time: it must plan again
            self._signal(b"a")

    def disarm(self) -> None:
        """The main thread no longer blocks. The deadline stays planned: the next wait usually
        has the same one (the loop's next timer), and re-planning it costs a wake-up."""
        with self._lock:
            self._key = None

    def kick(self) -> None:
        """Wake the main thread if it is blocked (a cold item or a stop is in the queue). Not
        blocked: nothing to do, since it looks at the control queue after it arms and before it
        blocks."""
        if self._key is not None:
            self._signal(b"k")

    def _signal(self, what: bytes) -> None:
        try:
            os.write(self._kick_w, what)
        except BlockingIOError:  # the pipe is full already: the waker has plenty to read
            pass

    def stop(self) -> None:
        self._closed = True
        self._signal(b"k")
        self.join(timeout=2.0)
        if self._sig_w is not None:
            if self._previous_fd is not None:
                try:
                    signal.set_wakeup_fd(self._previous_fd)
                except ValueError:
                    pass
            os.close(self._sig_w)
        for fd in (self._kick_r, self._kick_w, self._sig_r):
            os.close(fd)

    def _wake(self, now: bool) -> None:
        """Put a wake-up on the key the main thread blocks on: ``now``, or once its deadline
        has passed (then the deadline is spent)."""
        with self._lock:
            key = self._key
            if not now:
                if time.monotonic() < self._due:
                    return
                self._due = math.inf
        if key is not None:
            put_local(self._session, key, b"")

    def run(self) -> None:
        kick_r, sig_r = self._kick_r, self._sig_r
        while not self._closed:
            with self._lock:
                due = self._sleeping_until = self._due
            wait = None if due == math.inf else max(due - time.monotonic(), 0.0)
            readable, _, _ = select.select([kick_r, sig_r], [], [], wait)
            if self._closed:
                return
            now = False
            for fd in readable:
                data = _read_all(fd)
                now = now or fd == sig_r or b"k" in data
                if fd == sig_r:
                    self._on_signal()
            self._wake(now)


def _read_all(fd: int) -> bytes:
    chunks = []
    try:
        while chunk := os.read(fd, 512):
            chunks.append(chunk)
    except BlockingIOError:
        pass
    return b"".join(chunks)
