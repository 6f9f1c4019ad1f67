"""``formation replay --verify``, reading and pairing: the log's streams decoded and numbered,
paired, and held to their publishers' final counts.

:class:`RunRecord` reads every message of the run's keys once: it numbers each publisher's
stream (the messages of one key from one ``src``, numbered from 0, a restarted follower's from
0 again: ``sequence``), keeps each follower's inboxes and outs, the world's states and events,
the leader's batches and every bye. Then it works out the run's last tick and who was active at
each tick (the world's events against world/state's active flags: ``states``), pairs every out
with the inbox it answers (``pairing``), finds every step the run is made of in the log
(``coverage``), and holds each publisher's bye and the recorder's counts against the log
(``ends``, ``recording``). The law's and the world's checks (``verify/law.py``,
``verify/world.py``) read what it keeps.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from formation.analysis.logfile import LogError, RunLog
from formation.analysis.verify.checks import Tally
from formation.contract.keys import EVENTS, LEADER_STATE, WORLD_RELAY, WORLD_STATE, rel_bye
from formation.contract.messages.control import Bye, Event
from formation.contract.messages.lockstep import (
    HELLO,
    Inbox,
    LeaderState,
    Out,
    decode_inbox,
    decode_leader,
    decode_nbr,
    decode_out,
)
from formation.contract.messages.recording import WorldState
from formation.contract.messages.wire import MessageError, unpack


@dataclass
class Stream:
    """One publisher process's messages on one key: how many, its last seq and tick."""

    count: int = 0
    last: int = -1
    last_k: int = -1


def _seqs(a: int, b: int) -> str:
    return f"seq {a}" if a == b else f"seq {a}-{b} ({b - a + 1} messages)"


class RunRecord:
    """The run's messages as the log holds them, and the run's extent, steps and pairs."""

    def __init__(self, log: RunLog, tally: Tally) -> None:
        self.log = log
        self.sc = log.scenario
        self.n = self.sc.n
        self.dim = self.sc.dim
        self.ids = list(self.sc.ids)
        self.tally = tally
        self.counts: dict[str, int] = {}  # messages in the log, per key (relative)
        self.streams: dict[tuple[str, Any], list[Stream]] = {}
        self.inboxes: dict[int, dict[int, tuple[bytes, int]]] = {i: {} for i in self.ids}
        # per follower, (its process: 0 the first, seq, out) in the log's order
        self.outs: dict[int, list[tuple[int, int, Out]]] = {i: [] for i in self.ids}
        self.states: dict[int, WorldState] = {}
        self.leader_batches: list[tuple[int, list[LeaderState]]] = []
        self.events: list[Event] = []  # the world's, in its order
        self.byes: list[tuple[str, Bye]] = []
        # what the checks work out
        self.K = 0  # the run's last tick
        self.aborted = False
        # (follower, tick) -> 'lost' / 'rejoin', in order
        self.evs: dict[tuple[int, int], list[str]] = {}
        self.rejoins: dict[int, list[int]] = {i: [] for i in self.ids}
        self.midlost = np.zeros((1, self.n), dtype=bool)  # [k, i]: lost during tick k
        # [k, i]: a step of the run (the world took its out)
        self.used = np.zeros((0, self.n), dtype=bool)
        self.out_at: dict[tuple[int, int], Out] = {}
        self.unpaired = 0  # outs that answer no inbox, inboxes without an answer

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
            insts.append(Stream())
            if seq != 0:
                wrong = (
                    f"{rel}: message {_seqs(0, seq - 1)} missing ({who}, before its message "
                    f"of tick {k})"
                )
        else:
            cur = insts[-1]
            if seq > cur.last + 1:
                wrong = (
                    f"{rel}: message {_seqs(cur.last + 1, seq - 1)} missing ({who}, between "
                    f"its messages of tick {cur.last_k} and tick {k})"
                )
            elif seq <= cur.last:
                wrong = (
                    f"{rel}: message seq {seq} after seq {cur.last} ({who}, tick {k}): "
                    "repeated or out of order"
                )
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
        self.used = np.zeros((K, self.n), dtype=bool)  # the (follower, tick) steps of the run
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

    # ---- the streams' ends and the pairs ---------------------------------------------------

    def check_streams(self) -> None:
        """Every publisher's final count (its bye) against its messages in the log, and the
        recorder's counts per key against the log's."""
        t = self.tally
        got = {rel.removeprefix(rel_bye("")): bye for rel, bye in self.byes}
        world = got.get("world")
        # The orchestrator says bye once the run has ended; a run that aborted is stopped
        # without it.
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
