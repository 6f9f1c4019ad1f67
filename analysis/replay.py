"""``formation replay LOG``: republish a recorded run on Zenoh, or re-check its law offline.

Republishing: every message of the run's keys (not the derived Foxglove or liveliness channels)
goes out again on its key, in the order it was recorded, byte for byte, through publishers with
CongestionControl.BLOCK (so none is dropped on the way), at the recorded pace (simulated time)
times ``speed``; speed 0 is as fast as possible. ``prefix`` moves the messages under another
run prefix. ``wait_for`` (a liveliness key expression) makes the replay wait, with a deadline,
until a listener's token is there before the first message, and after the last one until that
token is gone (the listener has what it needs): the lossless hand-shake the tests use.

Verifying (``--verify``, docs/logs.md "Verifying a log"): the log is checked from end to end:
every message numbered without a gap and paired (an out with the inbox it answers), exactly the
steps the run was made of (every active follower at every tick), each follower's law re-run on
its recorded inputs, and the world's own code (``WorldCore``, ``LeaderCore``) re-run on the
recorded states: the inboxes, the link states, the step to the next state, the leader. Every
comparison is to the bit (the law's within ``tolerance``, default 0).

A follower's inputs of tick k are its inbox (world/to/<i>) and the data of each neighbour that
inbox lets through (its link codes, ``contract/radio.py``), less those its out says it did not
hear (``nw``, network links): neighbour j's data of tick t is what j's out of tick t - 1 carries
(``p``, ``v``, ``p0hat``, ``v0hat``), or, at j's first tick (0, or a rejoin), its inbox's sensed
state and its hello's estimates. The ``reports`` check holds every such datum to the state the
world sensed for j at that tick.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from formation.analysis.logfile import LogError, RunLog, open_log
from formation.contract.errors import UserError
from formation.contract.keys import (
    EVENTS,
    LEADER_STATE,
    WORLD_RELAY,
    WORLD_STATE,
    check_run_id,
    rel_bye,
)
from formation.contract.messages.control import Bye, Event
from formation.contract.messages.lockstep import (
    HELLO,
    OUT,
    STALL,
    Inbox,
    LeaderState,
    Out,
    decode_inbox,
    decode_leader,
    decode_nbr,
    decode_out,
    encode_inbox,
)
from formation.contract.messages.recording import WorldState
from formation.contract.messages.wire import SCHEMA_VERSION, MessageError, unpack
from formation.leader.core import LeaderCore
from formation.transport.options import ZenohOptions
from formation.transport.session import declare_publisher, open_session
from formation.world.core import WorldCore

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
            f"formation replay: {log.run_message_count:,} messages of {log.path} on {len(topics)} keys under "
            f"{target}/ (endpoints {zenoh.endpoints()}), speed "
            f"{'as fast as possible' if speed == 0 else f'{speed:g}x'}"
        )
        import queue

        events: queue.SimpleQueue[str] = queue.SimpleQueue()
        watch = None
        if wait_for:

            def on_token(sample: Any) -> None:
                events.put("put" if str(sample.kind).upper().endswith("PUT") else "delete")

            watch = session.liveliness().declare_subscriber(wait_for, on_token, history=True)
            _wait_event(
                events,
                "put",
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
            _wait_event(events, "delete", wait_timeout_s, None)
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


# The checks of --verify (docs/logs.md), in the order their failures are reported: the first
# failure is the earliest-tick failure of the first check in this order that failed.
CHECKS = (
    "pairing",
    "coverage",
    "sequence",
    "ends",
    "recording",
    "states",
    "law",
    "controls",
    "integration",
    "inboxes",
    "reports",
    "links",
    "leader",
)


class _Tally:
    """How many items each check looked at, how many failed, and each check's earliest failure."""

    def __init__(self) -> None:
        self.checked = dict.fromkeys(CHECKS, 0)
        self.failed = dict.fromkeys(CHECKS, 0)
        self.first: dict[str, tuple[int, str]] = {}

    def ok(self, check: str, n: int = 1) -> None:
        self.checked[check] += n

    def fail(self, check: str, tick: int, what: str) -> None:
        self.checked[check] += 1
        self.failed[check] += 1
        if check not in self.first or tick < self.first[check][0]:
            self.first[check] = (tick, what)

    def first_failure(self) -> tuple[str | None, str | None]:
        for check in CHECKS:
            if check in self.first:
                return check, self.first[check][1]
        return None, None


@dataclass
class _Instance:
    """One publisher process's messages on one key: how many, its last seq and tick."""

    count: int = 0
    last: int = -1
    last_k: int = -1


def _seqs(a: int, b: int) -> str:
    return f"seq {a}" if a == b else f"seq {a}-{b} ({b - a + 1} messages)"


def _diff(a: Any, b: Any) -> float:
    """The largest |a - b| (inf if either is not finite, or the shapes differ)."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.shape != y.shape:
        return float("inf")
    if x.size == 0:
        return 0.0
    d = float(np.max(np.abs(x - y)))
    return d if np.isfinite(d) else float("inf")


def _bits_differ(a: Any, b: Any) -> bool:
    """Not the same float64 values, to the bit (-0.0 and 0.0 differ; a shape change differs)."""
    x = np.ascontiguousarray(a, dtype="<f8")
    y = np.ascontiguousarray(b, dtype="<f8")
    return x.shape != y.shape or x.tobytes() != y.tobytes()


class _Verifier:
    """``formation replay --verify``: see :func:`verify`."""

    def __init__(self, log: RunLog, tolerance: float) -> None:
        self.log = log
        self.sc = log.scenario
        self.n = self.sc.n
        self.dim = self.sc.dim
        self.ids = list(self.sc.ids)
        self.tolerance = tolerance
        self.tally = _Tally()
        self.counts: dict[str, int] = {}  # messages in the log, per key (relative)
        self.streams: dict[tuple[str, Any], list[_Instance]] = {}
        self.inboxes: dict[int, dict[int, tuple[bytes, int]]] = {i: {} for i in self.ids}
        self.outs: dict[int, list[tuple[int, int, Out]]] = {
            i: [] for i in self.ids
        }  # (instance, seq, out)
        self.states: dict[int, WorldState] = {}
        self.leader_batches: list[tuple[int, list[LeaderState]]] = []
        self.events: list[Event] = []  # the world's, in its order
        self.byes: list[tuple[str, Bye]] = []
        # what the checks work out
        self.K = 0  # the run's last tick
        self.aborted = False
        self.evs: dict[
            tuple[int, int], list[str]
        ] = {}  # (follower, tick) -> 'lost' / 'rejoin', in order
        self.rejoins: dict[int, list[int]] = {i: [] for i in self.ids}
        self.midlost = np.zeros((1, self.n), dtype=bool)  # [k, i]: lost during tick k
        self.used = np.zeros(
            (0, self.n), dtype=bool
        )  # [k, i]: a step of the run (the world took its out)
        self.out_at: dict[tuple[int, int], Out] = {}
        self.unpaired = self.checked = self.late = 0
        self.per: dict[int, dict[str, float]] = {}
        self.worst: dict[str, Any] = {"diff": 0.0, "follower": None, "tick": None, "what": None}

    # ---- reading -------------------------------------------------------------------------

    def read(self) -> None:
        log = self.log
        head = log.prefix + "/"
        dim = self.dim
        for topic, _ns, payload in log.messages({c.topic for c in log.run_channels}):
            rel = topic.removeprefix(head)
            self.counts[rel] = self.counts.get(rel, 0) + 1
            parts = rel.split("/")
            try:
                obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
                if not isinstance(obj, dict) or not isinstance(obj.get("type"), str):
                    raise MessageError("malformed", "not a message of the run")
                obj = unpack(payload, obj["type"])
                k, seq, src = obj["k"], obj["seq"], obj.get("src")
                if parts[0] == "bye":
                    self.byes.append((rel, Bye.decode(payload)))
                    continue
                if len(parts) == 3 and parts[:2] == ["world", "to"]:
                    self.on_inbox(rel, int(parts[2]), payload, decode_inbox(payload, dim), src)
                elif len(parts) == 3 and parts[0] == "agent" and parts[2] == "out":
                    out = decode_out(payload, dim)
                    self.on_out(rel, int(parts[1]), out)
                    continue  # on_out numbers it (a restarted follower numbers from 0 again)
                elif len(parts) == 3 and parts[0] == "agent" and parts[2] == "nbr":  # --direct only
                    nbr = decode_nbr(payload, dim)
                    self.number(rel, src, seq, k, restart=nbr.seq == 0)
                    continue
                elif rel == WORLD_STATE:
                    st = WorldState.decode(payload)
                    if st.k in self.states:
                        self.tally.fail(
                            "states", st.k, f"world/state: two states of tick {st.k} (seq {seq})"
                        )
                    else:
                        self.states[st.k] = st
                elif rel == LEADER_STATE:
                    self.leader_batches.append((seq, decode_leader(payload, dim)))
                elif rel == EVENTS and src == "world":
                    self.events.append(Event.decode(payload))
                self.number(rel, src, seq, k, restart=False)
            except (MessageError, ValueError) as exc:
                raise LogError(f"{log.path}: a {rel} message does not decode ({exc})") from None

    def number(self, rel: str, src: Any, seq: int, k: int, restart: bool) -> int:
        """Check one message's number against its publisher's stream (messages of one key from
        one src, numbered from 0); a restarted follower's hello (seq 0) starts a new process's
        stream. Returns the index of the process (0: the first)."""
        insts = self.streams.setdefault(
            (rel, src if isinstance(src, (str, int)) else repr(src)), []
        )
        who = f"from {src}"
        wrong = None
        if not insts or (restart and seq == 0):
            insts.append(_Instance())
            if seq != 0:
                wrong = f"{rel}: message {_seqs(0, seq - 1)} missing ({who}, before its message of tick {k})"
        else:
            cur = insts[-1]
            if seq > cur.last + 1:
                wrong = (
                    f"{rel}: message {_seqs(cur.last + 1, seq - 1)} missing ({who}, between its messages "
                    f"of tick {cur.last_k} and tick {k})"
                )
            elif seq <= cur.last:
                wrong = f"{rel}: message seq {seq} after seq {cur.last} ({who}, tick {k}): repeated or out of order"
        if wrong:
            self.tally.fail("sequence", k, wrong)
        else:
            self.tally.ok("sequence")
        cur = insts[-1]
        cur.count += 1
        cur.last = max(cur.last, seq)
        cur.last_k = k
        return len(insts) - 1

    def on_inbox(self, rel: str, i: int, payload: bytes, box: Inbox, src: Any) -> None:
        if i not in self.inboxes:
            self.tally.fail(
                "sequence",
                box.k,
                f"{rel}: an inbox (tick {box.k}) to follower {i}, not a follower "
                f"of the scenario ({self.ids[0]}-{self.ids[-1]})",
            )
            return
        if src != "world":
            self.tally.fail(
                "sequence",
                box.k,
                f"{rel}: an inbox (tick {box.k}, seq {box.seq}) from {src!r}, not from the world",
            )
            return
        if box.k in self.inboxes[i]:
            self.tally.fail(
                "pairing",
                box.k,
                f"follower {i}, tick {box.k}: two inboxes ({rel} seq "
                f"{self.inboxes[i][box.k][1]} and {box.seq})",
            )
            return
        self.inboxes[i][box.k] = (payload, box.seq)

    def on_out(self, rel: str, i: int, out: Out) -> None:
        if i not in self.outs or out.src != i:
            self.tally.fail(
                "sequence",
                out.k,
                f"{rel}: a message (tick {out.k}, seq {out.seq}) from "
                f"{out.src!r}: not follower {i} of the scenario",
            )
            return
        inst = self.number(rel, i, out.seq, out.k, restart=out.type == HELLO)
        if out.seq == 0 and out.type != HELLO:
            self.tally.fail(
                "sequence",
                out.k,
                f"{rel}: follower {i}'s first message (tick {out.k}) is not a hello",
            )
        self.outs[i].append((inst, out.seq, out))

    # ---- the run's extent and who was active -----------------------------------------------

    def extent(self) -> int:
        """The last tick K of the run: the world's 'end' (= run.ticks) or 'abort' event."""
        t = self.tally
        ends = [e for e in self.events if e.name in ("end", "abort")]
        self.aborted = bool(ends) and ends[0].name == "abort"
        if not ends:
            last = max(self.states, default=0)
            t.fail(
                "states",
                last,
                "events: the world's end of the run ('end' or 'abort') is not in the log",
            )
            return last
        end = ends[0].k
        if not self.aborted and end != self.sc.run.ticks:
            t.fail(
                "states",
                end,
                f"events: the run ended at tick {end}, its scenario has {self.sc.run.ticks} ticks",
            )
        else:
            t.ok("states")
        return end

    def activity(self, K: int) -> None:
        """Who the world expected an answer from at each tick k < K, from world/state's active
        flags and the world's lost / rejoin events; and that the flags change only by an event."""
        t = self.tally
        evs = self.evs
        for e in sorted(self.events, key=lambda e: e.seq):
            fid = e.follower
            if e.name in ("lost", "rejoin", "abort") and fid in self.inboxes:
                kind = "rejoin" if e.name == "rejoin" else "lost"
                evs.setdefault((fid, e.k), []).append(kind)
                if kind == "rejoin":
                    self.rejoins[fid].append(e.k)
        # midlost: lost during tick k, after its inbox went out (frozen past the deadline, gone)
        self.midlost = np.zeros((K + 1, self.n), dtype=bool)
        self.used = np.zeros(
            (K, self.n), dtype=bool
        )  # the (follower, tick) steps the run is made of
        st0 = self.states.get(0)
        if st0 is not None and st0.active.shape == (self.n,):
            if st0.active.all():
                t.ok("states")
            else:
                t.fail(
                    "states",
                    0,
                    "world/state of tick 0: not every follower active (the run starts with all)",
                )
        for k in range(K + 1):
            st = self.states.get(k)
            if st is None:
                continue
            for idx, i in enumerate(self.ids):
                last = evs.get((i, k), [None])[-1]
                self.midlost[k, idx] = bool(st.active[idx]) and last == "lost"
            if k < K:
                self.used[k] = st.active & ~self.midlost[k]
            prev = self.states.get(k - 1)
            if prev is None or (self.aborted and k == K):
                continue
            before = prev.active & ~self.midlost[k - 1]
            for idx, i in enumerate(self.ids):
                kinds = evs.get((i, k), [])
                if before[idx] and not st.active[idx] and "lost" not in kinds:
                    t.fail(
                        "states",
                        k,
                        f"world/state of tick {k}: follower {i} is no longer active, and the "
                        f"world's events say no loss of it at tick {k}",
                    )
                elif not before[idx] and st.active[idx] and "rejoin" not in kinds:
                    t.fail(
                        "states",
                        k,
                        f"world/state of tick {k}: follower {i} is active again, and the "
                        f"world's events say no rejoin of it at tick {k}",
                    )
                else:
                    t.ok("states")

    # ---- the checks ------------------------------------------------------------------------

    def check_streams(self) -> None:
        """Every publisher's final count (its bye) against its messages in the log, and the
        recorder's counts per key against the log's."""
        t = self.tally
        got = {rel.removeprefix(rel_bye("")): bye for rel, bye in self.byes}
        world = got.get("world")
        # The orchestrator says bye once the run has ended; a run that aborted is stopped without it.
        want = ({"world"} if self.aborted else {"world", "orchestrator"}) | set(
            map(str, world.counters.get("byes", []) if world is not None else [])
        )
        end_k = max(self.states, default=0)
        for name in sorted(want):
            if name not in got:
                t.fail(
                    "ends", end_k, f"{rel_bye(name)}: the final counts of {name} are not in the log"
                )
        for rel, bye in self.byes:
            src = bye.src
            sent = bye.counters.get("sent_by_key") or {}
            if not isinstance(sent, dict):
                t.fail("ends", bye.k, f"{rel}: its 'sent_by_key' is not a map")
                continue
            for key, count in sorted(sent.items()):
                if key == WORLD_RELAY or not isinstance(count, int):
                    continue  # the relay is transport, not in the log (docs/logs.md)
                insts = self.streams.get((key, src), [])
                have = [inst.last + 1 for inst in insts]
                if count in have or (count == 0 and not have):
                    t.ok("ends")
                else:
                    held = have[-1] if have else 0
                    what = (
                        f"the last {_seqs(held, count - 1)} missing"
                        if count > held
                        else f"{held - count} more than it sent"
                    )
                    t.fail(
                        "ends",
                        bye.k,
                        f"{key}: its publisher ({src}) says in {rel} it sent {count}, the "
                        f"log holds {held}: {what}",
                    )
        rec = self.log.recording
        if rec is None:
            t.fail(
                "recording",
                end_k,
                "the recorder's final counts (metadata formation.recording) are not in "
                "the log: the recording did not finish",
            )
            return
        wrote = rec.get("received_by_key") or {}
        for rel in sorted(set(wrote) | set(self.counts)):
            a, b = self.counts.get(rel, 0), wrote.get(rel, 0)
            if a == b:
                t.ok("recording")
            else:
                t.fail(
                    "recording", end_k, f"{rel}: the log holds {a} messages, the recorder wrote {b}"
                )
        if rec.get("messages_lost"):
            t.fail(
                "recording",
                end_k,
                f"the recorder lost {rec['messages_lost']} messages: {rec.get('lost_by_key')}",
            )

    def check_states(self, K: int) -> None:
        """World states 0..K, each once, of the scenario's shape; tick 0 is the scenario's start."""
        t = self.tally
        n, m, edges = self.n, self.dim, len(self.sc.topology.edges)
        dt = self.sc.run.dt
        for k in range(K + 1):
            st = self.states.get(k)
            if st is None:
                t.fail("states", k, f"world/state of tick {k} is not in the log")
            elif st.p.shape != (n, m) or st.link_state.shape != (edges,):
                t.fail(
                    "states",
                    k,
                    f"world/state of tick {k}: {st.p.shape[0]} followers in {st.p.shape[1]}-D and "
                    f"{st.link_state.shape[0]} links; the scenario has {n}, {m}-D, {edges}",
                )
                del self.states[k]
            elif st.t != k * dt:
                t.fail("states", k, f"world/state of tick {k}: t = {st.t!r}, not k dt = {k * dt!r}")
            elif (k > 0) != (st.u_prev is not None):
                t.fail(
                    "states",
                    k,
                    f"world/state of tick {k}: u(k-1) {'missing' if k else 'at tick 0'}",
                )
            else:
                t.ok("states")
        for k in sorted(self.states):
            if k > K:
                t.fail("states", k, f"world/state of tick {k}: after the run's last tick {K}")
        st0 = self.states.get(0)
        if st0 is not None:
            start = WorldCore(self.sc)
            for name in ("p", "v"):
                if _bits_differ(getattr(st0, name), getattr(start, name)):
                    t.fail(
                        "states", 0, f"world/state of tick 0: {name} is not the scenario's start"
                    )
                else:
                    t.ok("states")

    def check_pairs(self, K: int) -> None:
        """Every out answers an inbox, every inbox is answered (unless its follower was lost during
        that tick, or the run stopped there), and every step the run is made of is in the log."""
        t = self.tally
        answered: dict[int, dict[int, int]] = {i: {} for i in self.ids}
        for i in self.ids:
            for _inst, seq, out in self.outs[i]:
                if out.type == HELLO:
                    continue
                if out.k in answered[i]:
                    t.fail(
                        "pairing",
                        out.k,
                        f"follower {i}, tick {out.k}: two outs (agent/{i}/out seq "
                        f"{answered[i][out.k]} and {seq})",
                    )
                    continue
                answered[i][out.k] = seq
                self.out_at[(i, out.k)] = out
                if out.k in self.inboxes[i]:
                    t.ok("pairing")
                else:
                    self.unpaired += 1
                    t.fail(
                        "pairing",
                        out.k,
                        f"follower {i}, tick {out.k}: its out (agent/{i}/out seq {seq}) "
                        f"answers no inbox: world/to/{i} of tick {out.k} is not in the log",
                    )
            for k, (_payload, seq) in sorted(self.inboxes[i].items()):
                if k > K:
                    t.fail(
                        "pairing",
                        k,
                        f"follower {i}, tick {k}: an inbox (world/to/{i} seq {seq}) after the "
                        f"run's last tick {K}",
                    )
                    continue
                excused = (k == K and self.aborted) or bool(self.midlost[k, i - 1])
                if k in answered[i]:
                    continue
                if excused:
                    t.ok("pairing")
                else:
                    self.unpaired += 1
                    t.fail(
                        "pairing",
                        k,
                        f"follower {i}, tick {k}: its inbox (world/to/{i} seq {seq}) has no "
                        f"answer: agent/{i}/out of tick {k} is not in the log",
                    )
        for k in range(K):
            st = self.states.get(k)
            if st is None:
                continue
            for idx, i in enumerate(self.ids):
                has_in, has_out = k in self.inboxes[i], k in answered[i]
                if self.used[k, idx]:
                    if has_in and has_out:
                        t.ok("coverage")
                    else:
                        missing = " and ".join(
                            what
                            for what, there in (
                                (f"its inbox (world/to/{i})", has_in),
                                (f"its out (agent/{i}/out)", has_out),
                            )
                            if not there
                        )
                        t.fail(
                            "coverage",
                            k,
                            f"follower {i}, tick {k}: active in world/state, but {missing} "
                            "not in the log",
                        )
                elif has_in and not st.active[idx]:
                    t.fail(
                        "coverage",
                        k,
                        f"follower {i}, tick {k}: an inbox (world/to/{i}) to a follower "
                        "world/state says is not active",
                    )

    def neighbour_data(self) -> dict[int, dict[int, tuple[Any, Any, Any, Any]]]:
        """Follower j's data of tick t as its neighbours got it: from its out of tick t - 1 (p, v,
        p0hat, v0hat), or at its first tick (0, a rejoin) its inbox's p, v and its hello's
        estimates."""
        data: dict[int, dict[int, tuple[Any, Any, Any, Any]]] = {i: {} for i in self.ids}
        for j in self.ids:
            hello: Out | None = None
            first_of: set[int] = set()
            for inst, _seq, out in self.outs[j]:
                if out.type == HELLO:
                    hello = out
                elif out.type == OUT:
                    data[j][out.k + 1] = (out.p, out.v, out.p0hat, out.v0hat)
                    if inst not in first_of and hello is not None and out.k in self.inboxes[j]:
                        first_of.add(inst)  # the first tick of this process: its data went at once
                        box = decode_inbox(self.inboxes[j][out.k][0], self.dim)
                        data[j][out.k] = (box.p, box.v, hello.p0hat, hello.v0hat)
        return data

    def heard(
        self,
        i: int,
        out: Out,
        box: Inbox,
        data: dict[int, dict[int, tuple[Any, Any, Any, Any]]],
    ) -> Inbox | str:
        """The inbox as follower i's law took it, or why it cannot be rebuilt from the log."""
        rows: list[list[float]] = []
        delayed: list[tuple[int, int]] = []
        lag = dict(box.delayed)
        neighbours = self.sc.topology.neighbours(i)
        if len(box.links) != len(neighbours):
            return f"its inbox has {len(box.links)} link states, the follower {len(neighbours)} neighbours"
        if out.unheard and self.sc.run.links != "network":
            return f"its out says it did not hear {list(out.unheard)}, in a run with emulated links"
        for j, code in zip(neighbours, box.links, strict=False):
            if code != 0 or j in out.unheard or j in out.gone:
                continue
            t = box.k - lag.get(j, 0)
            got = data[j].get(t)
            if got is None:
                return (
                    f"its inbox lets follower {j}'s data of tick {t} through, and no message in the log "
                    f"carries it (agent/{j}/out of tick {t - 1})"
                )
            rows.append([float(j), *got[0], *got[1], *got[2], *got[3]])
            if lag.get(j, 0):
                delayed.append((j, lag[j]))
        return dataclasses.replace(box, nbrs=rows, delayed=tuple(delayed))

    def check_law(self) -> None:
        """Each follower's law (AgentCore.step) on its recorded inputs: its inbox and the
        neighbours' data the inbox's link states let through, and its estimator state."""
        from formation.agent.core import AgentCore

        t = self.tally
        K = self.K
        data = self.neighbour_data()
        self.check_reports(data)
        for i in self.ids:
            core = AgentCore(self.sc, i)
            per = self.per[i] = {"u": 0.0, "p0hat": 0.0, "v0hat": 0.0, "ticks": 0}
            state: tuple[Any, Any] | None = None
            for _inst, seq, out in self.outs[
                i
            ]:  # in the follower's own order: hello, out 0, out 1, ...
                if out.type == HELLO:
                    state = (out.p0hat, out.v0hat)
                    continue
                if out.type == STALL:
                    continue  # no step: the run stopped at that tick (the path failed)
                box = self.inboxes[i].get(out.k)
                if box is None or state is None:
                    if state is None:
                        t.fail(
                            "law",
                            out.k,
                            f"follower {i}, tick {out.k} (agent/{i}/out seq {seq}): no hello "
                            "before it: no estimator state to re-run the law from",
                        )
                    state = (out.p0hat, out.v0hat)
                    continue  # (no inbox: the pairing check names it)
                heard = self.heard(i, out, decode_inbox(box[0], self.dim), data)
                if isinstance(heard, str):
                    t.fail(
                        "law",
                        out.k,
                        f"follower {i}, tick {out.k} (agent/{i}/out seq {seq}): {heard}",
                    )
                    state = (out.p0hat, out.v0hat)
                    continue
                core.tick = out.k
                core.p0hat, core.v0hat = state
                res = core.step(heard)
                assert out.u is not None
                bad = None
                for what, a, b in (
                    ("u", res.u, out.u),
                    ("p0hat", res.p0hat_next, out.p0hat),
                    ("v0hat", res.v0hat_next, out.v0hat),
                ):
                    d = _diff(a, b)
                    per[what] = max(per[what], d)
                    if d > self.worst["diff"]:
                        self.worst = {"diff": d, "follower": i, "tick": out.k, "what": what}
                    if d > self.tolerance and bad is None:
                        bad = (what, d)
                if bad:
                    t.fail(
                        "law",
                        out.k,
                        f"follower {i}, tick {out.k} (agent/{i}/out seq {seq}): {bad[0]} differs "
                        f"from the law's by {bad[1]:.3g} > tolerance {self.tolerance:g}",
                    )
                else:
                    t.ok("law")
                per["ticks"] += 1
                if out.k < K and self.used[out.k, i - 1]:
                    self.checked += 1
                else:
                    self.late += 1  # answered, but not used: the world had given up on it
                state = (out.p0hat, out.v0hat)

    def check_reports(self, data: dict[int, dict[int, tuple[Any, Any, Any, Any]]]) -> None:
        """Every follower's data of tick t + 1 (sent with its out of tick t) is its own state as
        the world sensed it at tick t + 1 (its inbox then), where it has one."""
        t = self.tally
        for j in self.ids:
            for _inst, seq, out in self.outs[j]:
                if out.type != OUT:
                    continue
                nxt = self.inboxes[j].get(out.k + 1)
                if nxt is None:
                    continue  # lost, or the end of the run
                box = decode_inbox(nxt[0], self.dim)
                if _bits_differ(out.p, box.p) or _bits_differ(out.v, box.v):
                    t.fail(
                        "reports",
                        out.k + 1,
                        f"follower {j}, tick {out.k} (agent/{j}/out seq {seq}): the p, v "
                        f"it sent its neighbours for tick {out.k + 1} are not its state as "
                        f"the world sensed it then (world/to/{j} seq {nxt[1]})",
                    )
                else:
                    t.ok("reports")

    def hellos(self) -> dict[tuple[int, int], Out]:
        """The hello each rejoin brought in: follower i's r-th rejoin is its (r+1)-th process."""
        firsts: dict[int, list[Out]] = {i: [] for i in self.ids}
        for i in self.ids:
            seen = set()
            for inst, _seq, out in self.outs[i]:
                if inst not in seen and out.type == HELLO:
                    seen.add(inst)
                    firsts[i].append(out)
        out: dict[tuple[int, int], Out] = {}
        for i in self.ids:
            for r, k in enumerate(self.rejoins[i], start=1):
                if r < len(firsts[i]):
                    out[(i, k)] = firsts[i][r]
                else:
                    self.tally.fail(
                        "states",
                        k,
                        f"follower {i}, tick {k}: it rejoined, but no hello of a new "
                        f"process on agent/{i}/out brought it in",
                    )
        st0 = self.states.get(0)
        if st0 is not None:
            for i in self.ids:
                if not firsts[i]:
                    continue  # (the sequence check names it)
                h = firsts[i][0]
                if _bits_differ(st0.p0hat[i - 1], h.p0hat) or _bits_differ(
                    st0.v0hat[i - 1], h.v0hat
                ):
                    self.tally.fail(
                        "states",
                        0,
                        f"world/state of tick 0: follower {i}'s estimates are not its "
                        f"hello's (agent/{i}/out seq 0)",
                    )
                else:
                    self.tally.ok("states")
        return out

    def check_world(self, K: int) -> None:
        """Drive the world's own core (WorldCore: sensing, link model, integrator) through the
        recorded states: tick k's inboxes and link states from world/state of tick k, and world
        state k+1 from state k, the followers' outs and the leader's state."""
        t = self.tally
        core = WorldCore(self.sc)
        hellos = self.hellos()
        for k in range(K + 1):
            st = self.states.get(k)
            if st is None:
                return  # (the states check names it); the link model's draws cannot continue
            core.k = k
            core.p, core.v = st.p.copy(), st.v.copy()
            core.p0hat, core.v0hat = st.p0hat.copy(), st.v0hat.copy()
            for (i, kk), h in hellos.items():
                if kk == k:  # the world applies a rejoin's estimates before it sends tick k
                    core.p0hat[i - 1], core.v0hat[i - 1] = h.p0hat, h.v0hat
            core.active = st.active.copy()
            if k == K:
                if not self.aborted:  # the world's last observation (formation run's last row)
                    self.compare_links(k, core.observe(), core.leader_up, st)
                return
            boxes = core.inboxes(st.p0, st.v0)
            self.compare_links(k, core.edge_state, core.leader_up, st)
            for idx, i in enumerate(self.ids):
                rec = self.inboxes[i].get(k)
                box = boxes[idx]
                if rec is None or box is None:
                    continue  # (pairing and coverage name it)
                want = encode_inbox(box, rec[1])
                if want == rec[0]:
                    t.ok("inboxes")
                    continue
                a, b = (
                    decode_inbox(want, self.dim),
                    decode_inbox(rec[0], self.dim),
                )
                field = next(
                    (
                        f
                        for f in (
                            "p",
                            "v",
                            "ca_rows",
                            "leader",
                            "links",
                            "delayed",
                            "true_p",
                            "true_v",
                            "noise_p",
                            "noise_v",
                        )
                        if getattr(a, f) != getattr(b, f)
                    ),
                    "encoding",
                )
                t.fail(
                    "inboxes",
                    k,
                    f"follower {i}, tick {k} (world/to/{i} seq {rec[1]}): its inbox is not "
                    f"what the world's sensing and link model give from world/state of tick "
                    f"{k} ({field} differs)",
                )
            nxt = self.states.get(k + 1)
            if nxt is None:
                return
            # u(k) and the estimates the world takes from the outs (world/node.py: take_answers)
            u = np.zeros((self.n, self.dim))
            p0hat, v0hat = core.p0hat.copy(), core.v0hat.copy()
            for idx, i in enumerate(self.ids):
                if not self.used[k, idx]:
                    continue
                out = self.out_at.get((i, k))
                if out is not None:
                    u[idx], p0hat[idx], v0hat[idx] = out.u, out.p0hat, out.v0hat
            bad = [
                idx
                for idx in range(self.n)
                if nxt.u_prev is not None and _bits_differ(nxt.u_prev[idx], u[idx])
            ]
            if bad:
                i = self.ids[bad[0]]
                whose = (
                    f"its out's (agent/{i}/out of tick {k})"
                    if self.used[k, bad[0]]
                    else f"0 (the world had no answer of it for tick {k})"
                )
                t.fail(
                    "controls",
                    k + 1,
                    f"world/state of tick {k + 1}: u(k) of follower {i} is not {whose}",
                )
            else:
                t.ok("controls")
            core.active = st.active & ~self.midlost[k]
            core.advance(u, p0hat, v0hat)
            bad_i = None
            for name in ("p", "v", "p0hat", "v0hat"):
                mine, theirs = getattr(core, name), getattr(nxt, name)
                rows = [idx for idx in range(self.n) if _bits_differ(mine[idx], theirs[idx])]
                if rows:
                    bad_i = (name, rows[0])
                    break
            if bad_i:
                name, idx = bad_i
                t.fail(
                    "integration",
                    k + 1,
                    f"world/state of tick {k + 1}: {name} of follower {self.ids[idx]} is "
                    f"not the world's step from tick {k} (differs by "
                    f"{_diff(getattr(core, name)[idx], getattr(nxt, name)[idx]):.3g})",
                )
            else:
                t.ok("integration")

    def compare_links(self, k: int, edge_state: Any, leader_up: Any, st: WorldState) -> None:
        if np.array_equal(edge_state, st.link_state) and np.array_equal(leader_up, st.leader_up):
            self.tally.ok("links")
            return
        edges = list(self.sc.topology.edges)
        bad = [e for e in range(len(edges)) if edge_state[e] != st.link_state[e]]
        what = (
            f"link {edges[bad[0]][0]}-{edges[bad[0]][1]} is {int(st.link_state[bad[0]])}, the link model says "
            f"{int(edge_state[bad[0]])}"
            if bad
            else "the leader links differ from the link model's"
        )
        self.tally.fail("links", k, f"world/state of tick {k}: {what}")

    def check_leader(self, K: int) -> None:
        """The leader's states as the world takes them (a batch must start at the first tick not
        held yet), re-stepped with the leader's own core, and world/state's p0, v0, u0 against them."""
        t = self.tally
        held: dict[int, LeaderState] = {}
        nxt = 0
        for seq, batch in self.leader_batches:
            if batch[0].k != nxt:
                t.fail(
                    "leader",
                    batch[0].k,
                    f"leader/state seq {seq}: starts at tick {batch[0].k}, the world "
                    f"held every tick before {nxt}",
                )
                continue
            for s in batch:
                held[s.k] = s
            nxt = batch[-1].k + 1
        lead = self.sc.leader
        for k in range(K + 1):
            s = held.get(k)
            if s is None:
                t.fail("leader", k, f"leader/state: no state of tick {k} in the log")
                return
            if k == 0:
                if (
                    _bits_differ(s.p0, lead.p)
                    or _bits_differ(s.v0, lead.v)
                    or s.u0_prev is not None
                ):
                    t.fail("leader", 0, "leader/state of tick 0: not the scenario's leader at rest")
                else:
                    t.ok("leader")
            if k < K and k + 1 in held:
                core = LeaderCore(self.sc)
                core.tick = k
                core.p0, core.v0 = (
                    np.array(s.p0, dtype=np.float64),
                    np.array(s.v0, dtype=np.float64),
                )
                u0 = core.advance()
                s1 = held[k + 1]
                if (
                    _bits_differ(core.p0, s1.p0)
                    or _bits_differ(core.v0, s1.v0)
                    or s1.u0_prev is None
                    or _bits_differ(u0, s1.u0_prev)
                ):
                    t.fail(
                        "leader",
                        k + 1,
                        f"leader/state of tick {k + 1}: not the leader's step from tick {k}",
                    )
                else:
                    t.ok("leader")
            st = self.states.get(k)
            if st is None:
                continue
            if (
                _bits_differ(st.p0, s.p0)
                or _bits_differ(st.v0, s.v0)
                or (
                    k > 0
                    and (
                        st.u0_prev is None
                        or s.u0_prev is None
                        or _bits_differ(st.u0_prev, s.u0_prev)
                    )
                )
            ):
                t.fail(
                    "leader",
                    k,
                    f"world/state of tick {k}: the leader's p0, v0 or u0 are not leader/state's",
                )
            else:
                t.ok("leader")

    # ---- all of it ---------------------------------------------------------------------------

    def run(self) -> dict[str, Any]:
        self.read()
        if not self.states and not any(self.outs.values()):
            raise LogError(
                f"{self.log.path}: no world states and no follower outputs in the log: nothing to verify"
            )
        K = self.K = self.extent()
        self.check_states(K)
        self.activity(K)
        self.check_streams()
        self.check_pairs(K)
        self.check_law()
        self.check_world(K)
        self.check_leader(K)
        t = self.tally
        expected = int(self.used.sum())
        if self.checked != expected and not any(t.failed.values()):  # (cannot happen: a guard)
            t.fail(
                "coverage", K, f"{self.checked} of the run's {expected} follower steps re-computed"
            )
        check, first = t.first_failure()
        failures = sum(t.failed.values())
        if first is not None and failures > 1:
            first += f" ({failures} failures in all: {', '.join(f'{c} {n}' for c, n in t.failed.items() if n)})"
        return {
            "log": str(self.log.path),
            "checked": self.checked,
            "expected": expected,
            "followers": self.n,
            "ticks": K,
            "late": self.late,
            "unpaired": self.unpaired,
            "max_diff": self.worst["diff"],
            "worst": self.worst,
            "tolerance": self.tolerance,
            "ok": first is None,
            "first_failure": first,
            "failed_check": check,
            "checks": t.checked,
            "failures": t.failed,
            "per_follower": {str(i): p for i, p in self.per.items()},
        }


def law_inputs(path: str) -> dict[int, list[Inbox | None]]:
    """Per tick, per follower (index id-1), the inbox as its law took it in a recorded run: the
    world's inbox with the rows of the neighbours' data it let through (and that was heard), as
    ``formation replay --verify`` rebuilds them; None where the log holds no step."""
    log = open_log(path)
    v = _Verifier(log, 0.0)
    v.read()
    data = v.neighbour_data()
    out: dict[int, list[Inbox | None]] = {}
    for i in v.ids:
        for _inst, _seq, step in v.outs[i]:
            box = v.inboxes[i].get(step.k)
            if step.type != OUT or box is None:
                continue
            heard = v.heard(i, step, decode_inbox(box[0], v.dim), data)
            if isinstance(heard, str):
                raise LogError(f"{log.path}: follower {i}, tick {step.k}: {heard}")
            out.setdefault(step.k, [None] * v.n)[i - 1] = heard
    return out


def verify(path: str, tolerance: float = 0.0) -> dict[str, Any]:
    """Check a run log from end to end (docs/logs.md, "Verifying a log"): every message numbered
    without a gap and paired (an out with the inbox it answers), exactly the steps the run was
    made of (every active follower at every tick), each follower's law re-run on its inputs,
    and the world re-run on the recorded states with its own code: inboxes, link states, the
    integration to the next state, the leader. ``ok`` is False on any failure; ``first_failure``
    names the first one (which follower, which tick, which key)."""
    if not tolerance >= 0:
        raise UserError(f"--tolerance {tolerance:g}: must be >= 0")
    log = open_log(path)
    ver = log.schema_version
    if ver != SCHEMA_VERSION:
        raise LogError(
            f"{log.path}: its messages are of schema version {ver}; formation replay --verify checks "
            f"version {SCHEMA_VERSION} logs only (version 1: the world relayed the neighbours' "
            "data), formation report and formation info read it"
        )
    return _Verifier(log, tolerance).run()
