"""``formation replay LOG``: republish a recorded run on Zenoh.

Every message of the run's keys (not the derived Foxglove or liveliness channels) goes out again
on its key, in the order it was recorded, byte for byte, through publishers with
CongestionControl.BLOCK (so none is dropped on the way), at the recorded pace (simulated time)
times ``speed``; speed 0 is as fast as possible. ``prefix`` moves the messages under another
run prefix. ``wait_for`` (a liveliness key expression) makes the replay wait, with a deadline,
until a listener's token is there before the first message, and after the last one until that
token is gone (the listener has what it needs): the lossless hand-shake the tests use.

``formation replay LOG --verify`` checks the log offline instead: ``analysis/verify/``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from formation.analysis.logfile import LogError, RunLog, open_log
from formation.contract.errors import UserError
from formation.contract.keys import check_run_id
from formation.transport.events import EventQueue
from formation.transport.options import ZenohOptions
from formation.transport.session import declare_publisher, open_session

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def new_prefix(log: RunLog, prefix: str | None) -> str:
    """The key prefix to publish under: the recorded one, ``formation/<P>`` for a run id P, or
    P itself when it holds a '/'."""
    if prefix is None:
        return log.prefix
    if "/" in prefix.strip("/"):
        p = prefix.strip("/")
        if any(ch in p for ch in "*$?#"):
            raise UserError(f"--prefix {prefix!r}: a key prefix has no wildcards")
        return p
    return f"formation/{check_run_id(prefix.strip('/'), '--prefix')}"


def replay(
    path: str,
    zenoh: ZenohOptions | None = None,
    speed: float = 0.0,
    loop: bool = False,
    prefix: str | None = None,
    wait_for: str | None = None,
    wait_timeout_s: float = 10.0,
    say: Callable[[str], None] = print,
    stop: Callable[[], bool] = lambda: False,
) -> dict[str, Any]:
    """Republish the run messages of a log; returns how many went out on how many keys."""
    if speed < 0:
        raise UserError(f"--speed {speed:g}: must be >= 0 (0: as fast as possible)")
    log = open_log(path)
    topics = {c.topic for c in log.run_channels}
    if not topics:
        raise LogError(f"{log.path}: no run messages to replay")
    target = new_prefix(log, prefix)
    zenoh = zenoh or ZenohOptions()
    if not zenoh.connect and not zenoh.listen and not zenoh.config_file:
        zenoh = ZenohOptions(
            listen=(DEFAULT_LISTEN,),
            multicast=zenoh.multicast,
            mode=zenoh.mode,
            lease_ms=zenoh.lease_ms,
            extra=zenoh.extra,
        )

    def key_of(topic: str) -> str:
        return target + topic[len(log.prefix) :] if topic.startswith(log.prefix) else topic

    sent = 0
    rounds = 0
    start = time.monotonic()
    with open_session(zenoh) as session:
        say(
            f"formation replay: {log.run_message_count:,} messages of {log.path} on "
            f"{len(topics)} keys under {target}/ (endpoints {zenoh.endpoints()}), speed "
            f"{'as fast as possible' if speed == 0 else f'{speed:g}x'}"
        )
        events = EventQueue()  # the listener's token: its 'alive' items, put or delete
        watch = None
        if wait_for:
            watch = events.subscribe_liveliness(session, wait_for, "alive")
            _wait_event(
                events,
                b"put",
                wait_timeout_s,
                f"no listener token {wait_for!r} within {wait_timeout_s:g} s",
            )
        pubs = {t: declare_publisher(session, key_of(t)) for t in sorted(topics)}
        while True:
            rounds += 1
            wall0 = time.monotonic()
            t0: int | None = None
            latest = 0
            for topic, log_ns, payload in log.messages(topics):
                if stop():
                    break
                if speed > 0:
                    if t0 is None:
                        t0 = latest = log_ns
                    latest = max(latest, log_ns)
                    ahead = wall0 + (latest - t0) / 1e9 / speed - time.monotonic()
                    if ahead > 0:
                        time.sleep(ahead)  # pacing, not synchronisation
                pubs[topic].put(payload)
                sent += 1
            if not loop or stop():
                break
        if watch is not None and not stop():
            _wait_event(events, b"delete", wait_timeout_s, None)
        del pubs, watch
    return {
        "log": str(log.path),
        "prefix": target,
        "messages": sent,
        "keys": len(topics),
        "rounds": rounds,
        "log_messages": log.run_message_count,
        "wall_s": round(time.monotonic() - start, 3),
    }


def _wait_event(events: EventQueue, want: bytes, timeout_s: float, error: str | None) -> bool:
    """Wait until a liveliness item of ``want`` (b"put", b"delete") comes, within the deadline;
    past it, raise ``error`` (or return False without one)."""
    end = time.monotonic() + timeout_s
    while True:
        remaining = end - time.monotonic()
        if remaining <= 0:
            if error:
                raise UserError(error)
            return False
        item = events.get(remaining)
        if item is not None and item[2] == want:
            return True
