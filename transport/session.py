"""Zenoh sessions: opening one, and declaring publishers, subscribers, liveliness tokens,
liveliness subscribers and queryables on it, and querying.

Above the transport, zenoh's session API is called only through these functions
(``tests/test_architecture.py`` walks the code for it). Inside the transport, the node loop's
``BatchedQueue`` (``transport/node.py``) declares its FIFO-channel subscribers itself.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any

from formation.transport.diagnosis import EndpointWatch, diagnose, say_refused
from formation.transport.lifetime import StopRequested, interruptible
from formation.transport.options import ZenohOptions, build_config

if TYPE_CHECKING:
    import zenoh
    from zenoh import Session as Session  # for the type hints of the layers above

ENCODING = "application/msgpack"
DEFAULT_LEASE_MS = 10_000  # Zenoh's transport/link/tx/lease


def open_session(opts: ZenohOptions) -> SessionScope:
    """Open a Zenoh session, turning Zenoh's errors into one clear line naming the endpoint."""
    import zenoh

    conf = build_config(opts)
    # Zenoh's error is the same "Timeout!" for a listener that refused the session and for none
    # at all, so watch the endpoints with plain TCP connects while it tries (diagnose).
    watch = (
        EndpointWatch(opts.connect, say_refused(opts))
        if opts.connect and opts.connect_timeout_s
        else None
    )
    try:
        # zenoh.open retries the endpoints until its deadline in Rust, where no signal handler
        # runs: a SIGTERM (the run's end: its world died) ends it at once (transport/lifetime.py)
        session = interruptible(lambda: zenoh.open(conf), abandon=_close_quietly)
    except StopRequested:
        raise
    except Exception as exc:  # noqa: BLE001  any failure to open: one line naming the endpoint
        answered = watch.stop() if watch is not None else []
        raise ConnectFailed(diagnose(opts, str(exc), answered)) from None
    finally:
        if watch is not None:
            watch.stop()
    lease_s = (opts.lease_ms or DEFAULT_LEASE_MS) / 1000
    return SessionScope(session, close_wait_s=lease_s)


def _close_quietly(session: zenoh.Session) -> None:
    """A session that opened after its process gave up waiting for it (a stop signal)."""
    try:
        session.close()
    except Exception:  # noqa: BLE001, S110  the process is ending anyway
        pass


class SessionScope:
    """``with open_session(opts) as session``: closes the session at the end, and a close that
    times out (Zenoh gives up after a while with many peers leaving at once) is said in one
    line instead of replacing whatever ended the block.

    The close is bounded too (``close_wait_s``: the lease, else Zenoh's default 10 s): Zenoh's
    close says goodbye on every link, and one to a stopped process (SIGSTOP) whose socket no
    longer drains blocks it until that process runs again, however long; measured here, the
    world and the leader of a run whose orchestrator alone was stopped stayed in close for as
    long as it was (docs/faults.md). Past the bound the process says so and exits without it."""

    def __init__(self, session: zenoh.Session, close_wait_s: float = 10.0) -> None:
        self.session = session
        self.close_wait_s = close_wait_s

    def __enter__(self) -> zenoh.Session:
        return self.session

    def __getattr__(self, name: str) -> Any:  # usable as the session itself, too
        return getattr(self.session, name)

    def __exit__(self, *exc_info: object) -> None:
        import sys
        import threading

        failed: list[str] = []

        def close() -> None:
            try:
                self.session.close()
            except Exception as exc:  # noqa: BLE001  zenoh.ZError: "close operation timed out!"
                failed.append(str(exc).split(" at /")[0])

        closing = threading.Thread(target=close, name="zenoh-close", daemon=True)
        closing.start()
        closing.join(self.close_wait_s)
        if closing.is_alive():
            failed.append(
                f"not done after {self.close_wait_s:g} s (a peer that stopped reading: a stopped "
                "process?); exiting without it"
            )
        if failed:
            print(f"formation: closing the Zenoh session: {failed[0]}", file=sys.stderr, flush=True)


class ConnectFailed(Exception):
    """A process could not reach (or was refused by) its endpoint: exit code 3, with why."""

    exit_code = 3


def declare_publisher(
    session: zenoh.Session,
    key: str,
    drop: bool = False,
    express: bool = False,
    encoding: str | None = ENCODING,
    remote_only: bool = False,
) -> zenoh.Publisher:
    """A publisher with CongestionControl.BLOCK (nothing is dropped on the way), or with
    ``drop`` DROP: a link that does not drain drops the message instead of blocking the put (a
    follower's data for its neighbours: docs/architecture.md). ``express``: not batched, sent at
    once. ``encoding`` None: none is declared. ``remote_only``: never delivered to this process's
    own subscribers. (``drop=True, encoding=None``: Zenoh's defaults.)"""
    import zenoh

    cc = zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK
    return session.declare_publisher(
        key,
        congestion_control=cc,
        encoding=encoding,
        express=express,
        allowed_destination=zenoh.Locality.REMOTE if remote_only else None,
    )


def declare_subscriber(
    session: zenoh.Session, key_expr: str, callback: Callable[[zenoh.Sample], Any]
) -> zenoh.Subscriber:
    """A subscriber that calls ``callback`` with each sample, on Zenoh's thread: it only hands the
    sample on (docs/architecture.md, Zenoh pitfall 4)."""
    return session.declare_subscriber(key_expr, callback)


def declare_ring_subscriber(session: zenoh.Session, key_expr: str, depth: int) -> zenoh.Subscriber:
    """A subscriber whose samples wait in a ring channel of ``depth`` (the oldest dropped when
    full, never blocking Zenoh's receive thread) until this process takes them:
    ``sub.try_recv()``, or ``sub.recv()`` blocking without the GIL (``transport/channels.py``)."""
    import zenoh

    return session.declare_subscriber(key_expr, zenoh.handlers.RingChannel(depth))


def put_local(session: zenoh.Session, key: str, payload: bytes) -> None:
    """A put that reaches only this session's own subscribers (a wake-up: never on the wire)."""
    import zenoh

    session.put(key, payload, allowed_destination=zenoh.Locality.SESSION_LOCAL)


def declare_liveliness_subscriber(
    session: zenoh.Session,
    key_expr: str,
    callback: Callable[[zenoh.Sample], Any],
    history: bool = True,
) -> zenoh.Subscriber:
    """A subscriber to the liveliness tokens under ``key_expr``: ``callback`` gets a PUT sample
    when one appears and a DELETE when it goes; with ``history``, also one PUT for each token
    already there."""
    return session.liveliness().declare_subscriber(key_expr, callback, history=history)


def declare_token(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """A liveliness token: this process is there, until the token or the session goes."""
    return session.liveliness().declare_token(key)


def declare_queryable(
    session: zenoh.Session, key_expr: str, callback: Callable[[zenoh.Query], Any]
) -> zenoh.Queryable:
    """A queryable that calls ``callback`` with each query, on Zenoh's thread."""
    return session.declare_queryable(key_expr, callback)


def query(
    session: zenoh.Session, key_expr: str, payload: bytes, timeout_s: float
) -> Iterable[zenoh.Reply]:
    """The replies to one query, as they come, until ``timeout_s`` (``session.get``)."""
    return session.get(key_expr, timeout=timeout_s, payload=payload)
