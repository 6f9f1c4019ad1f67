"""The world's node: its messages in and out and its bookkeeping around a ``WorldCore``, and
its side of the one tick sequence (``world/tick.py``). No Zenoh inside: the world process
(``world/lockstep.py``) and the tests' in-memory lockstep (``tests/test_nodes.py``) drive it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np

from formation.contract.accept import KEY, Conflict, Gate, accept
from formation.contract.keys import (
    EVENTS,
    FAULT_REQUEST,
    LEADER_STATE,
    WORLD_CLOCK,
    WORLD_PROGRESS,
    WORLD_RELAY,
    WORLD_STATE,
    Keys,
    rel_world_to,
    relative_key,
)
from formation.contract.messages.control import Bye, Event, Fault, FaultDone
from formation.contract.messages.lockstep import (
    CLOCK_EVERY,
    CONFLICT,
    HELLO,
    LEADER_AHEAD,
    STALL,
    Clock,
    Inbox,
    LeaderState,
    Out,
    decode_leader,
    decode_out,
    encode_inbox,
)
from formation.contract.messages.recording import WorldState
from formation.contract.messages.wire import MessageError
from formation.contract.radio import LINKS_EMULATED
from formation.contract.scenario import Scenario
from formation.contract.trajectory import Trajectory, TrajectorySink
from formation.transport.runtime import DropCounter
from formation.world.core import WorldCore
from formation.world.tick import Answers, TickSteps

Send = Callable[[str, int, bytes], None]


class AgentLost(Exception):
    """A follower died or missed a tick's deadline while the policy is 'abort' (exit 4)."""

    def __init__(self, fid: int, tick: int, cause: str) -> None:
        self.fid, self.tick, self.cause = fid, tick, cause
        super().__init__(f"follower {fid} lost at tick {tick}: {cause}")


class PathFailed(Exception):
    """With emulated links, a follower never got a neighbour's data of the tick: a path between
    two followers failed, and no timeout can end it deterministically (exit 1)."""

    def __init__(self, receiver: int, senders: tuple[int, ...], tick: int, waited_s: float) -> None:
        self.receiver, self.senders, self.tick = receiver, senders, tick
        paths = ", ".join(f"{j} -> {receiver}" for j in senders)
        super().__init__(
            f"tick {tick}: follower {receiver} got no data from its "
            f"neighbour{'s' if len(senders) > 1 else ''} {', '.join(map(str, senders))} within "
            f"{waited_s:g} s: the path{'s' if len(senders) > 1 else ''} {paths} failed (with "
            "emulated links a real network fault has no timeout; run.links = "
            '"network" counts it as a network drop)'
        )


class Conflicting(Exception):
    """Two different messages for one (sender, tick) reached a process of a run with emulated
    links: a forgery, or a second process publishing as the sender (docs/architecture.md,
    "Threat model"). A deterministic run cannot tell which one is true: it stops (exit 1)."""

    def __init__(self, receiver: str, key: str, tick: int, at: int) -> None:
        self.receiver, self.key, self.tick = receiver, key, tick
        super().__init__(
            f"tick {at}: {receiver} got two different messages on {key} for tick {tick} (a "
            "forged message, or a second process publishing as its sender: with emulated links "
            'a conflict stops the run; docs/architecture.md, "Threat model")'
        )


class RoleLost(Exception):
    """The leader or the orchestrator left: the run cannot go on (exit 1)."""

    def __init__(self, role: str, tick: int, cause: str = "its process is gone") -> None:
        self.role, self.tick = role, tick
        super().__init__(f"the {role} left at tick {tick} ({cause})")


def _out_ident(msg: Out, _payload: bytes) -> tuple[int, int | None, tuple[Any, ...], bool]:
    """What the world's gate reads of an out: a hello or a conflict has no tick window (a hello
    is checked by :meth:`WorldNode.on_hello`, a conflict stops the run whatever its tick); two
    outs are the same when all but their message number is."""
    k = None if msg.type in (HELLO, CONFLICT) else msg.k
    return msg.src, k, (msg.type, msg.u, msg.p0hat, msg.v0hat, msg.p, msg.v, msg.unheard), False


def _leader_content(states: list[LeaderState]) -> tuple[Any, ...]:
    """A leader batch as two batches that are the same share it (all but the message number)."""
    return tuple((s.k, s.p0, s.v0, s.u0_prev) for s in states)


class WorldNode(TickSteps):
    """The world's messages and bookkeeping around a WorldCore, and its steps of the tick
    sequence; no Zenoh inside (testable).

    ``send(kind, i, payload)`` publishes: kind is 'inbox' (to follower i), 'clock', 'progress',
    'event', 'fault' or 'state'. How the followers' outs come back is the caller's
    (:meth:`wait_for_answers`). ``traj``: what the run is recorded into; default a
    ``Trajectory`` in memory (the world process streams it to a file instead:
    ``contract.trajectory_stream.TrajectoryStream``, ``world/lockstep.py``).
    """

    def __init__(
        self,
        scenario: Scenario,
        send: Send,
        traj: TrajectorySink | None = None,
        keys: Keys | None = None,
    ) -> None:
        self.scenario = scenario
        self.core = WorldCore(scenario)
        self.n = scenario.n
        self.dim = scenario.dim
        self.ticks = scenario.run.ticks
        self.dt = scenario.run.dt
        self.abort = scenario.run.on_agent_loss == "abort"
        self.send = send
        self.drops = DropCounter()
        self.seq: dict[str, int] = {}
        self.traj: TrajectorySink = (
            Trajectory.empty(self.ticks, self.n, self.dim, list(scenario.topology.edges))
            if traj is None
            else traj
        )
        self.hellos: set[int] = set()
        self.pending_rejoin: dict[int, Out] = {}
        self.leader: dict[int, LeaderState] = {}
        self.leader_next = 0  # the first tick whose leader state has not arrived
        self.ids = list(scenario.ids)
        self._inbox_streams = {i: f"inbox/{i}" for i in scenario.ids}
        self.outs: dict[int, Out] = {}
        self.expected: set[int] = set()
        self.fault_done: list[FaultDone] = []
        self.byes: dict[str, dict[str, Any]] = {}
        self.events: list[dict[str, Any]] = []
        self.wall_s: float | None = None
        self.aborted: str | None = None
        self.started = False
        self.faulted: dict[
            int, str
        ] = {}  # follower -> the loss cause of the fault acting on it now
        # network links: (receiver, sender) -> ticks the receiver's law went without the sender's
        # data
        self.network_drops: dict[tuple[int, int], int] = {}
        self.tick_network_drops = 0  # network links: the current tick's, as its outs report them
        # recording: publish world/state of every tick (off: nothing on the hot path but a test)
        self.publish_state = False
        self.state_sent = -1  # the last tick whose state went out
        # what it accepts of the followers and the leader, on which keys (contract/accept.py);
        # a conflict stops a run with emulated links, and is listed with network links
        self.keys = keys if keys is not None else Keys("local")
        self.emulated = scenario.run.links == LINKS_EMULATED
        self.conflicts: list[dict[str, Any]] = []
        dim = self.dim
        self.out_keys = {i: self.keys.agent_out(i) for i in scenario.ids}
        self.out_gate: Gate[Out] = Gate(
            {key: i for i, key in self.out_keys.items()},
            lambda payload: decode_out(payload, dim),
            _out_ident,
            self.drops.drop,
            on_conflict=self.on_conflict,
        )
        self.leader_key = self.keys.at(LEADER_STATE)
        self.leader_gate: Gate[list[LeaderState]] = Gate(
            {self.leader_key: "leader"},
            lambda payload: decode_leader(payload, dim),
            lambda states, _payload: (None, states[0].k, _leader_content(states), False),
            self.drops.drop,
            memory=4 * LEADER_AHEAD,
            on_conflict=self.on_conflict,
        )
        self.bye_keys = {
            self.keys.bye(role, i)
            for role, i in [("leader", None), ("orchestrator", None), ("recorder", None)]
            + [("agent", i) for i in scenario.ids]
        }

    def _seq(self, stream: str) -> int:
        n = self.seq.get(stream, 0)
        self.seq[stream] = n + 1
        return n

    # recording: the state of a tick, and what was sent on which key ---------------------------

    _STREAM_KEYS: ClassVar[dict[str, str]] = {
        "clock": WORLD_CLOCK,
        "event": EVENTS,
        "progress": WORLD_PROGRESS,
        "fault": FAULT_REQUEST,
        "state": WORLD_STATE,
        "relay": WORLD_RELAY,
    }

    def send_state(self, k: int) -> None:
        """Publish row k of the trajectory (as recorded) on world/state, once per tick."""
        if k == self.state_sent:
            return
        self.state_sent = k
        row = self.traj.row(k)
        self.send(
            "state",
            0,
            WorldState(
                k,
                self._seq("state"),
                row.t,
                row.p,
                row.v,
                row.p0hat,
                row.v0hat,
                row.p0,
                row.v0,
                row.link_state,
                row.leader_up,
                row.active,
                row.u_prev,
                row.u0_prev,
            ).encode(),
        )

    def sent_by_key(self) -> dict[str, int]:
        """Messages published per key (relative to the run prefix), for the recorder's check."""
        out = {}
        for stream, count in self.seq.items():
            if stream.startswith("inbox/"):
                out[rel_world_to(stream.split("/", 1)[1])] = count
            else:
                out[self._STREAM_KEYS.get(stream, stream)] = count
        return dict(sorted(out.items()))

    # ---- messages in -----------------------------------------------------------------------

    def on_out(self, key_id: int | None, payload: bytes, key: str | None = None) -> None:
        """Follower ``key_id``'s out, hello, stall or conflict, on ``key`` (None: its key)."""
        if key is None:
            key = self.out_keys.get(key_id, "") if key_id is not None else ""
        msg = accept(self.out_gate, key, payload, self.core.k)
        if msg is None:
            return
        if msg.type == HELLO:
            self.on_hello(msg)
            return
        if msg.type == CONFLICT:
            raise Conflicting(f"follower {msg.src}", msg.key, msg.conflict_tick, self.core.k)
        if msg.src not in self.expected:
            self.drops.drop("tick")  # a lost follower's
            return
        if msg.type == STALL:
            raise PathFailed(msg.src, msg.unheard, msg.k, msg.waited)
        if msg.src in self.outs:  # (a second message of the tick is the gate's conflict)
            self.drops.drop("duplicate")
            return
        self.outs[msg.src] = msg
        self.tick_network_drops += len(msg.unheard)
        for j in msg.unheard:  # network links: the receiver's law went without j's data
            self.network_drops[(msg.src, j)] = self.network_drops.get((msg.src, j), 0) + 1

    def on_hello(self, msg: Out) -> None:
        fid = msg.src
        if not self.started:
            if fid in self.hellos or msg.k != 0:
                self.drops.drop("tick")
                return
            self.hellos.add(fid)
            self.core.p0hat[fid - 1] = msg.p0hat
            self.core.v0hat[fid - 1] = msg.v0hat
        elif self.core.active[fid - 1] or fid in self.pending_rejoin:
            self.drops.drop("duplicate")  # a second process claiming an active follower's id
        else:
            self.pending_rejoin[fid] = msg

    def on_conflict(self, conflict: Conflict) -> None:
        """Two different messages for one (sender, tick) came in (``contract/accept.py``)."""
        rel = relative_key(self.keys, conflict.key) or conflict.key
        if self.emulated:
            raise Conflicting("the world", rel, conflict.tick, self.core.k)
        self.conflicts.append({"receiver": "world", "key": rel, "tick": conflict.tick})

    def on_leader(self, payload: bytes, key: str | None = None) -> None:
        """A batch of the leader's states: it must start at the first tick not held yet."""
        states = accept(
            self.leader_gate, self.leader_key if key is None else key, payload, self.leader_next
        )
        if states is None:
            return
        for state in states:
            self.leader[state.k] = state
        self.leader_next = states[-1].k + 1

    def on_fault_done(self, payload: bytes, key: str | None = None) -> None:
        if key is not None and key != self.keys.fault_done:
            self.drops.drop(KEY)
            return
        try:
            self.fault_done.append(FaultDone.decode(payload))
        except MessageError as exc:
            self.drops.drop(exc.cause)

    def on_bye(self, key: str, payload: bytes) -> None:
        if key not in self.bye_keys:
            self.drops.drop(KEY)  # e.g. a put on bye/** itself
            return
        try:
            msg = Bye.decode(payload)
        except MessageError as exc:
            self.drops.drop(exc.cause)
            return
        self.byes[key.rsplit("/bye/", 1)[-1]] = msg.counters

    def on_agent_gone(self, fid: int) -> None:
        """Follower fid's liveliness token vanished (its process is gone, or its lease ran out)."""
        if self.core.active[fid - 1]:
            self.lose(fid, self.faulted.get(fid, "its process is gone (liveliness token vanished)"))

    # ---- losses and rejoins ----------------------------------------------------------------

    def lose(self, fid: int, cause: str) -> None:
        """Follower fid is lost at the current tick (abort: the run ends here)."""
        k = self.core.k
        if self.abort:
            raise AgentLost(fid, k, cause)
        self.core.lose(fid)
        self.expected.discard(fid)
        self.outs.pop(fid, None)
        self.event("lost", follower=fid, cause=cause)

    def event(self, name: str, **fields: Any) -> None:
        k = self.core.k
        self.events.append({"k": k, "event": name, **fields})
        self.send("event", 0, Event(k, self._seq("event"), name, **fields).encode())

    def apply_rejoins(self) -> None:
        """Lost followers that said hello come back at this tick, with the estimates they bring."""
        for fid in sorted(self.pending_rejoin):
            msg = self.pending_rejoin.pop(fid)
            self.faulted.pop(fid, None)
            self.core.rejoin(fid, msg.p0hat, msg.v0hat)
            self.event("rejoin", follower=fid)

    def request_fault(self, action: str, role: str, fid: int | None, duration: float) -> None:
        self.send(
            "fault",
            0,
            Fault(self.core.k, self._seq("fault"), action, role, fid, duration).encode(),
        )

    # ---- the tick (world/tick.py): this node's steps -----------------------------------------

    @property
    def joined(self) -> bool:
        return len(self.hellos) == self.n and 0 in self.leader

    @property
    def tick_complete(self) -> bool:
        # outs only ever holds expected followers (on_out, lose): counting them is enough
        return len(self.outs) == len(self.expected) and (self.core.k + 1) in self.leader

    def awaits_leader(self) -> bool:
        """Whether the tick waits for the leader's state only (every out is in): the input the
        loop blocks on (``NodeLoop.expect``); else the outs."""
        return len(self.outs) == len(self.expected) and (self.core.k + 1) not in self.leader

    def leader_at(self, k: int) -> LeaderState:
        return self.leader[k]

    def process_changes(self, k: int) -> None:
        """From the first tick on a hello is a rejoin: the faults due, then the rejoins."""
        self.started = True
        self.apply_faults(k)
        self.apply_rejoins()

    def apply_faults(self, k: int) -> None:
        """The process faults due at tick k: the world process executes them through the
        orchestrator (``world/lockstep.py``); without one, none."""

    def answers(self, k: int, inboxes: list[Inbox | None]) -> Answers:
        self.send_tick(k, inboxes)
        self.wait_for_answers()
        return self.take_answers()

    def wait_for_answers(self) -> None:
        """Until :attr:`tick_complete` (or the tick's deadline): the caller's transport."""
        raise NotImplementedError("a WorldNode needs a transport to wait for the followers' outs")

    def send_tick(self, k: int, inboxes: list[Inbox | None]) -> None:
        """Send the clock (every CLOCK_EVERY ticks), then every active follower its inbox of tick
        k, then (recording) the state of tick k."""
        if k % CLOCK_EVERY == 0:  # the leader sends what is due (LEADER_AHEAD)
            self.send("clock", 0, Clock(k, self._seq("clock"), k * self.dt).encode())
        expected = self.expected = set()
        self.tick_network_drops = 0
        streams, send, encode = self._inbox_streams, self.send, encode_inbox
        for i, box in enumerate(inboxes, start=1):
            if box is None:
                continue
            expected.add(i)
            send("inbox", i, encode(box, self._seq(streams[i])))
        if self.publish_state:  # recording
            self.send_state(k)

    def missed_deadline(self, deadline_s: float) -> None:
        """The tick's deadline passed: every follower whose out is missing is lost."""
        if (self.core.k + 1) not in self.leader:
            raise RoleLost(
                "leader",
                self.core.k,
                f"no state for tick {self.core.k + 1} within {deadline_s:g} s",
            )
        for fid in sorted(self.expected - set(self.outs)):
            self.lose(
                fid, self.faulted.get(fid, f"no control within the {deadline_s:g} s deadline")
            )

    def take_answers(self) -> Answers:
        """The outs of tick k as rows in id order (a lost follower's u is 0), and a fresh tick."""
        c = self.core
        if len(self.outs) == self.n:  # every follower answered (the usual tick): rows in id order
            outs = [self.outs[i] for i in self.ids]
            u = np.array([out.u for out in outs])
            p0hat = np.array([out.p0hat for out in outs])
            v0hat = np.array([out.v0hat for out in outs])
        else:
            u = np.zeros((self.n, self.dim))
            p0hat = c.p0hat.copy()
            v0hat = c.v0hat.copy()
            if self.outs:
                rows = np.fromiter(self.outs, dtype=np.intp, count=len(self.outs)) - 1
                got = self.outs.values()
                u[rows] = [out.u for out in got]
                p0hat[rows] = [out.p0hat for out in got]
                v0hat[rows] = [out.v0hat for out in got]
        self.outs = {}
        self.expected = set()
        self.leader.pop(c.k - 1, None)
        return Answers(u, p0hat, v0hat)

    def end_run(self) -> None:
        """The last tick is recorded (``world/tick.py: close_run``): tell everyone it is over."""
        k = self.core.k
        if self.publish_state:  # recording
            self.send_state(k)
        self.send("clock", 0, Clock(k, self._seq("clock"), k * self.dt, end=True).encode())
        self.event("end")

    def lateness(self) -> dict[str, dict[str, float]]:
        """Per path "j->i", as follower i measured it (its bye's ``late_ms``): how many of j's
        data came after i's inbox of their tick, and how late at most and on average, in ms."""
        out: dict[str, dict[str, float]] = {}
        for who, counters in sorted(self.byes.items()):
            role, _, i = who.partition("/")
            late = counters.get("late_ms") if role == "agent" else None
            if not isinstance(late, dict):
                continue
            for j, cell in late.items():
                if (
                    isinstance(cell, list)
                    and len(cell) == 3
                    and all(isinstance(x, int | float) and not isinstance(x, bool) for x in cell)
                ):
                    out[f"{j}->{i}"] = {"after_inbox": cell[0], "max": cell[1], "mean": cell[2]}
        return dict(sorted(out.items(), key=lambda kv: tuple(int(x) for x in kv[0].split("->"))))

    def all_conflicts(self) -> list[dict[str, Any]]:
        """Every conflict of the run (network links; with emulated links the first one stopped
        it): the world's, and each follower's as its bye lists them."""
        out = list(self.conflicts)
        for who, counters in sorted(self.byes.items()):
            listed = counters.get("conflicts")
            if not isinstance(listed, list):
                continue
            for item in listed:
                if (
                    isinstance(item, list)
                    and len(item) == 2
                    and isinstance(item[0], str)
                    and type(item[1]) is int
                ):
                    out.append({"receiver": who, "key": item[0], "tick": item[1]})
        return out

    def counters(self) -> dict[str, Any]:
        dropped: dict[str, int] = dict(self.drops.as_dict())
        unheard: dict[str, int] = {}
        for counters in self.byes.values():
            for cause, count in counters.get("dropped", {}).items():
                dropped[cause] = dropped.get(cause, 0) + int(count)
            for cause, count in counters.get("unheard", {}).items():
                unheard[cause] = unheard.get(cause, 0) + int(count)
        return {
            "messages_dropped": sum(dropped.values()),
            "messages_dropped_by_cause": dict(sorted(dropped.items())),
            "world_dropped": self.drops.as_dict(),
            # as the receivers counted them: the link-ticks a neighbour's data did not reach a law,
            # by cause (each link twice, once per direction)
            "unheard_by_cause": dict(sorted(unheard.items())),
            # network links: per path sender -> receiver, the ticks its data did not reach the law
            "network_drops": {f"{j}->{i}": n for (i, j), n in sorted(self.network_drops.items())},
            # per path: the data that came after the inbox of their tick, how late (ms)
            "neighbour_lateness_ms": self.lateness(),
            # network links: two different messages for one (sender, tick), where they came in
            "conflicts": self.all_conflicts(),
            "byes": sorted(self.byes),
            "events": self.events,
        }
