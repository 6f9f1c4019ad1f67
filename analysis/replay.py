"""``formation replay LOG``: republish a recorded run on Zenoh, or re-check its law offline.

Republishing: every message of the run's keys (not the derived Foxglove or liveliness channels)
goes out again on its key, in the order it was recorded, byte for byte, through publishers with
CongestionControl.BLOCK (so none is dropped on the way), at the recorded pace (simulated time)
times ``speed``; speed 0 is as fast as possible. ``prefix`` moves the messages under another
run prefix. ``wait_for`` (a liveliness key expression) makes the replay wait, with a deadline,
until a listener's token is there before the first message, and after the last one until that
token is gone (the listener has what it needs): the lossless hand-shake the tests use.

Verifying: each follower's law runs again on its recorded inputs: for its out of tick k, the
inbox of tick k it received and its estimator state as it reported it (its previous out's
p0hat, v0hat for tick k, or its hello). The largest difference from the recorded controls and
estimates is 0 for an unchanged law.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from analysis.logfile import LogError, RunLog, open_log
from contract import messages
from contract.errors import UserError
from contract.keys import check_run_id
from transport.net import ZenohOptions, declare_publisher, open_session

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
    return f"formation/{check_run_id(prefix.strip('/'))}"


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
        zenoh = ZenohOptions(listen=(DEFAULT_LISTEN,), multicast=zenoh.multicast, mode=zenoh.mode,
                             lease_ms=zenoh.lease_ms, extra=zenoh.extra)

    def key_of(topic: str) -> str:
        return target + topic[len(log.prefix):] if topic.startswith(log.prefix) else topic

    sent = 0
    rounds = 0
    start = time.monotonic()
    with open_session(zenoh) as session:
        say(f"formation replay: {log.run_message_count:,} messages of {log.path} on {len(topics)} keys under "
            f"{target}/ (endpoints {zenoh.endpoints()}), speed "
            f"{'as fast as possible' if speed == 0 else f'{speed:g}x'}")
        import queue

        events: queue.SimpleQueue[str] = queue.SimpleQueue()
        watch = None
        if wait_for:
            def on_token(sample: Any) -> None:
                events.put("put" if str(sample.kind).upper().endswith("PUT") else "delete")

            watch = session.liveliness().declare_subscriber(wait_for, on_token, history=True)
            _wait_event(events, "put", wait_timeout_s, f"no listener token {wait_for!r} within {wait_timeout_s:g} s")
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
            _wait_event(events, "delete", wait_timeout_s, None)
        del pubs, watch
    return {"log": str(log.path), "prefix": target, "messages": sent, "keys": len(topics), "rounds": rounds,
            "log_messages": log.run_message_count, "wall_s": round(time.monotonic() - start, 3)}


def _wait_event(events: Any, want: str, timeout_s: float, error: str | None) -> bool:
    import queue

    end = time.monotonic() + timeout_s
    while True:
        remaining = end - time.monotonic()
        if remaining <= 0:
            if error:
                raise UserError(error)
            return False
        try:
            if events.get(timeout=remaining) == want:
                return True
        except queue.Empty:
            continue


# --------------------------------------------------------------------------------------------
# --verify
# --------------------------------------------------------------------------------------------


def verify(path: str, tolerance: float = 0.0) -> dict[str, Any]:
    """Re-run every follower's law on its recorded inputs; the largest differences."""
    from agent.core import AgentCore

    log = open_log(path)
    sc = log.scenario
    dim = sc.dim
    head = log.prefix + "/"
    topics = {c.topic for c in log.run_channels
              if c.topic.startswith(head + "world/to/") or (c.topic.startswith(head + "agent/")
                                                            and c.topic.endswith("/out"))}
    cores = {i: AgentCore(sc, i) for i in sc.ids}
    # An out can reach the recorder before the inbox it answers (two senders): pair them by tick.
    inboxes: dict[int, dict[int, bytes]] = {i: {} for i in sc.ids}
    outs: dict[int, list[messages.Out]] = {i: [] for i in sc.ids}
    for topic, _ns, payload in log.messages(topics):
        rel = topic[len(head):]
        parts = rel.split("/")
        try:
            if parts[0] == "world":
                i = int(parts[2])
                if i in inboxes:
                    inboxes[i][messages.unpack(payload, messages.INBOX)["k"]] = payload
            else:
                i = int(parts[1])
                if i in outs:
                    outs[i].append(messages.decode_out(payload, dim))
        except (messages.MessageError, ValueError, IndexError) as exc:
            raise LogError(f"{log.path}: a {rel} message does not decode ({exc})") from None
    per: dict[int, dict[str, float]] = {i: {"u": 0.0, "p0hat": 0.0, "v0hat": 0.0, "ticks": 0} for i in sc.ids}
    worst: dict[str, Any] = {"diff": 0.0, "follower": None, "tick": None, "what": None}
    unpaired = 0
    for i in sc.ids:
        core = cores[i]
        state: tuple[np.ndarray, np.ndarray] | None = None
        for out in outs[i]:  # in the follower's own order: hello, out 0, out 1, ...
            if out.type == messages.HELLO:
                state = (out.p0hat, out.v0hat)
                continue
            inbox_payload = inboxes[i].get(out.k)
            if inbox_payload is None or state is None:
                unpaired += 1
                state = (out.p0hat, out.v0hat)
                continue
            core.tick = out.k
            core.p0hat, core.v0hat = state
            res = core.step(messages.decode_inbox(inbox_payload, dim))
            assert out.u is not None
            for what, a, b in (("u", res.u, out.u), ("p0hat", res.p0hat_next, out.p0hat),
                               ("v0hat", res.v0hat_next, out.v0hat)):
                d = float(np.max(np.abs(np.subtract(a, b)))) if len(a) else 0.0
                if not np.isfinite(d):
                    d = float("inf")
                if d > per[i][what]:
                    per[i][what] = d
                if d > worst["diff"]:
                    worst = {"diff": d, "follower": i, "tick": out.k, "what": what}
            per[i]["ticks"] += 1
            state = (out.p0hat, out.v0hat)
    checked = sum(int(p["ticks"]) for p in per.values())
    if checked == 0:
        raise LogError(f"{log.path}: no follower output with its inbox in the log: nothing to verify")
    return {"log": str(log.path), "checked": checked, "unpaired": unpaired, "max_diff": worst["diff"],
            "worst": worst, "tolerance": tolerance, "ok": worst["diff"] <= tolerance,
            "per_follower": {str(i): p for i, p in per.items()}}
