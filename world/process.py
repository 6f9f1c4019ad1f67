"""``formation world``: integrates every body in lockstep and owns the tick.

Tick k: apply the process faults due (asking the orchestrator to execute them), let lost
followers that said hello back in, publish the clock (the leader answers with its tick k+1
state) and one inbox per active follower, wait until every active follower's out for tick k
and the leader's tick k+1 state are in, integrate, repeat. Two network hops per tick on the
critical path: world -> followers -> world. ``docs/architecture.md``, ``docs/faults.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from contract import messages
from contract.keys import Keys
from contract.scenario import Scenario
from contract.trajectory import Trajectory
from transport.net import (
    Inbox,
    JoinTimeout,
    declare_publisher,
    declare_token,
    track_liveliness,
    wait_for_tokens,
)
from transport.runtime import DropCounter, StopRequested, add_node_args, node_main, node_session
from world.core import WorldCore

PROG = "formation world"
EXIT_AGENT_LOST = 4

Send = Callable[[str, int, bytes], None]


class AgentLost(Exception):
    """A follower died or missed a tick's deadline while the policy is 'abort' (exit 4)."""

    def __init__(self, fid: int, tick: int, cause: str) -> None:
        self.fid, self.tick, self.cause = fid, tick, cause
        super().__init__(f"follower {fid} lost at tick {tick}: {cause}")


class RoleLost(Exception):
    """The leader or the orchestrator left: the run cannot go on (exit 1)."""

    def __init__(self, role: str, tick: int, cause: str = "its process is gone") -> None:
        self.role, self.tick = role, tick
        super().__init__(f"the {role} left at tick {tick} ({cause})")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="The world of a formation run.")
    p.add_argument("--result", metavar="DIR", help="write result.npz and result.json here")
    # recording: publish world/state every tick (for the recorder / live view); pace the ticks
    p.add_argument("--publish-state", action="store_true",
                   help="publish the whole state of every tick on world/state (recorded or live runs)")
    p.add_argument("--pace", type=float, default=0.0, metavar="X",
                   help="run at most X simulated seconds per wall second (0: as fast as possible); "
                        "it only delays ticks, never changes a number")
    p.add_argument("--relay", action="store_true",  # recording
                   help="send the recorder one world/relay message a tick with copies of the tick's "
                        "inboxes, clock, state, outs and leader state (instead of it subscribing to each)")
    p.add_argument("--wait-recorder", action="store_true",  # recording
                   help="publish nothing before the recorder's token is seen (a recorded run)")
    add_node_args(p)
    return p


class WorldNode:
    """The world's lockstep and bookkeeping around a WorldCore; no Zenoh inside (testable).

    ``send(kind, i, payload)`` publishes: kind is 'inbox' (to follower i), 'clock', 'progress',
    'event' or 'fault'.
    """

    def __init__(self, scenario: Scenario, send: Send) -> None:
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
        self.traj = Trajectory.empty(self.ticks, self.n, self.dim, list(scenario.topology.edges))
        self.hellos: set[int] = set()
        self.pending_rejoin: dict[int, messages.Out] = {}
        self.leader: dict[int, messages.LeaderState] = {}
        self.leader_next = 0  # the first tick whose leader state has not arrived
        self.ids = list(scenario.ids)
        self._inbox_streams = {i: f"inbox/{i}" for i in scenario.ids}
        self.outs: dict[int, messages.Out] = {}
        self.expected: set[int] = set()
        self.fault_done: list[dict[str, Any]] = []
        self.byes: dict[str, dict[str, Any]] = {}
        self.events: list[dict[str, Any]] = []
        self.u = np.zeros((self.n, self.dim))
        self.wall_s: float | None = None
        self.aborted: str | None = None
        self.started = False
        self.faulted: dict[int, str] = {}  # follower -> the loss cause of the fault acting on it now
        # recording: publish world/state of every tick (off: nothing on the hot path but a test)
        self.publish_state = False
        self.state_sent = -1  # the last tick whose state went out

    def _seq(self, stream: str) -> int:
        n = self.seq.get(stream, 0)
        self.seq[stream] = n + 1
        return n

    # recording: the state of a tick, and what was sent on which key ---------------------------

    _STREAM_KEYS = {"clock": "world/clock", "event": "events", "progress": "world/progress",
                    "fault": "faults/request", "state": "world/state", "relay": "world/relay"}

    def send_state(self, k: int) -> None:
        """Publish row k of the trajectory (as recorded) on world/state, once per tick."""
        if k == self.state_sent:
            return
        self.state_sent = k
        tr = self.traj
        self.send("state", 0, messages.encode_world_state(
            k, self._seq("state"), float(tr.t[k]), tr.p[k], tr.v[k], tr.p0hat[k], tr.v0hat[k], tr.p0[k],
            tr.v0[k], tr.link_state[k], tr.leader_up[k], tr.active[k],
            tr.u[k - 1] if k > 0 else None, tr.u0[k - 1] if k > 0 else None))

    def sent_by_key(self) -> dict[str, int]:
        """Messages published per key (relative to the run prefix), for the recorder's check."""
        out = {}
        for stream, count in self.seq.items():
            if stream.startswith("inbox/"):
                out["world/to/" + stream.split("/", 1)[1]] = count
            else:
                out[self._STREAM_KEYS.get(stream, stream)] = count
        return dict(sorted(out.items()))

    # ---- messages in -----------------------------------------------------------------------

    def on_out(self, key_id: int | None, payload: bytes) -> None:
        try:
            msg = messages.decode_out(payload, self.dim)
        except messages.MessageError as exc:
            self.drops.drop(exc.cause)
            return
        if key_id is None or msg.src != key_id or not 1 <= msg.src <= self.n:
            self.drops.drop("sender")
            return
        if msg.type == messages.HELLO:
            self.on_hello(msg)
            return
        if msg.k != self.core.k or msg.src not in self.expected:
            self.drops.drop("tick")
            return
        if msg.src in self.outs:
            self.drops.drop("duplicate")
            return
        self.outs[msg.src] = msg

    def on_hello(self, msg: messages.Out) -> None:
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

    def on_leader(self, payload: bytes) -> None:
        """A batch of the leader's states: it must start at the first tick not held yet."""
        try:
            states = messages.decode_leader(payload, self.dim)
        except messages.MessageError as exc:
            self.drops.drop(exc.cause)
            return
        if states[0].k != self.leader_next:
            self.drops.drop("tick")
            return
        for state in states:
            self.leader[state.k] = state
        self.leader_next = states[-1].k + 1

    def on_fault_done(self, payload: bytes) -> None:
        try:
            self.fault_done.append(messages.decode_fault(payload, messages.FAULT_DONE))
        except messages.MessageError as exc:
            self.drops.drop(exc.cause)

    def on_bye(self, key: str, payload: bytes) -> None:
        try:
            msg = messages.decode_bye(payload)
        except messages.MessageError as exc:
            self.drops.drop(exc.cause)
            return
        self.byes[key.rsplit("/bye/", 1)[-1]] = msg["counters"]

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
        self.send("event", 0, messages.encode_event(k, self._seq("event"), "world", name, **fields))

    def apply_rejoins(self) -> None:
        """Lost followers that said hello come back at this tick, with the estimates they bring."""
        for fid in sorted(self.pending_rejoin):
            msg = self.pending_rejoin.pop(fid)
            self.faulted.pop(fid, None)
            self.core.rejoin(fid, msg.p0hat, msg.v0hat)
            self.event("rejoin", follower=fid)

    def request_fault(self, action: str, role: str, fid: int | None, duration: float) -> None:
        self.send("fault", 0, messages.encode_fault(self.core.k, self._seq("fault"), action, role, fid, duration))

    # ---- the tick ----------------------------------------------------------------------------

    @property
    def joined(self) -> bool:
        return len(self.hellos) == self.n and 0 in self.leader

    @property
    def tick_complete(self) -> bool:
        # outs only ever holds expected followers (on_out, lose): counting them is enough
        return len(self.outs) == len(self.expected) and (self.core.k + 1) in self.leader

    def record_tick(self) -> None:
        """Record the states of tick k (before any fault of this tick acts)."""
        self.started = True
        c = self.core
        k = c.k
        lead = self.leader[k]
        self.traj.record_state(k, k * self.dt, c, lead.p0, lead.v0)
        if lead.u0_prev is not None and k > 0:
            self.traj.u0[k - 1] = lead.u0_prev

    def start_tick(self) -> None:
        """Send the clock (every CLOCK_EVERY ticks), then every active follower its inbox for tick k."""
        c = self.core
        k = c.k
        lead = self.leader[k]
        if k % messages.CLOCK_EVERY == 0:  # the leader sends what is due (LEADER_AHEAD)
            self.send("clock", 0, messages.encode_clock(k, self._seq("clock"), k * self.dt))
        expected = self.expected = set()
        streams, send, encode = self._inbox_streams, self.send, messages.encode_inbox
        for i, box in enumerate(c.inboxes(lead.p0, lead.v0), start=1):
            if box is None:
                continue
            expected.add(i)
            send("inbox", i, encode(k, self._seq(streams[i]), box.p, box.v, box.nbrs, box.sensed, box.leader,
                                    box.delayed))
        self.traj.record_links(k, c.edge_state, c.leader_up, c.active)
        if self.publish_state:  # recording
            self.send_state(k)

    def missed_deadline(self, deadline_s: float) -> None:
        """The tick's deadline passed: every follower whose out is missing is lost."""
        if (self.core.k + 1) not in self.leader:
            raise RoleLost("leader", self.core.k, f"no state for tick {self.core.k + 1} within {deadline_s:g} s")
        for fid in sorted(self.expected - set(self.outs)):
            self.lose(fid, self.faulted.get(fid, f"no control within the {deadline_s:g} s deadline"))

    def finish_tick(self) -> None:
        """All outs of tick k are in: integrate to k+1 (a lost follower's u is 0)."""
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
        self.u = u
        self.traj.u[c.k] = u
        self.outs = {}
        self.expected = set()
        self.leader.pop(c.k - 1, None)
        c.advance(u, p0hat, v0hat)

    def finish_run(self) -> None:
        """Record the last tick and tell everyone the run is over."""
        c = self.core
        k = c.k
        self.record_tick()
        self.traj.record_links(k, c.observe(), c.leader_up, c.active)
        if self.publish_state:  # recording
            self.send_state(k)
        self.send("clock", 0, messages.encode_clock(k, self._seq("clock"), k * self.dt, end=True))
        self.event("end")

    def counters(self) -> dict[str, Any]:
        dropped: dict[str, int] = dict(self.drops.as_dict())
        for counters in self.byes.values():
            for cause, count in counters.get("dropped", {}).items():
                dropped[cause] = dropped.get(cause, 0) + int(count)
        return {
            "messages_dropped": sum(dropped.values()),
            "messages_dropped_by_cause": dict(sorted(dropped.items())),
            "world_dropped": self.drops.as_dict(),
            "byes": sorted(self.byes),
            "events": self.events,
        }


class Dispatcher:
    """Routes inbox items to the node; liveliness and stop requests are handled here."""

    def __init__(self, node: WorldNode, keys: Keys, present: set[str]) -> None:
        self.node = node
        self.keys = keys
        self.present = present
        self.running = False
        self.relay: list[tuple[str, bytes]] | None = None  # recording: copies for the recorder

    def __call__(self, item: tuple[str, str, bytes]) -> None:
        tag, key, payload = item
        if self.relay is not None and tag in ("out", "leader"):  # recording
            self.relay.append((key, payload))
        if tag == "out":
            self.node.on_out(self.keys.parse_agent_out(key), payload)
        elif tag == "leader":
            self.node.on_leader(payload)
        elif tag == "fault_done":
            self.node.on_fault_done(payload)
        elif tag == "bye":
            self.node.on_bye(key, payload)
        elif tag == "alive":
            track_liveliness(item, self.present)
            if self.running and payload == b"delete":
                parsed = self.keys.parse_alive(key)
                if parsed and parsed[0] == "agent" and parsed[1] is not None and 1 <= parsed[1] <= self.node.n:
                    self.node.on_agent_gone(parsed[1])
                elif parsed and parsed[0] in ("leader", "orchestrator"):
                    raise RoleLost(parsed[0], self.node.core.k)
        elif tag == "stop":
            raise StopRequested(int(payload))


def wait_until(inbox: Inbox, dispatch: Dispatcher, done: Callable[[], bool], deadline_s: float,
               on_timeout: Callable[[], None]) -> None:
    """Feed inbox items to ``dispatch`` until ``done()``; call ``on_timeout()`` at the deadline
    (it raises, or makes ``done()`` true)."""
    end = time.monotonic() + deadline_s
    while not done():
        item = inbox.get(end - time.monotonic())
        if item is None:
            on_timeout()
            return
        dispatch(item)


def body(args: argparse.Namespace) -> int:
    with node_session(args) as ctx:
        session, keys, opts, inbox, present, scenario = (
            ctx.session, ctx.keys, ctx.opts, ctx.inbox, ctx.present, ctx.scenario)
        subs = [
            session.declare_subscriber(keys.agent_out_all, inbox.callback("out")),
            session.declare_subscriber(keys.leader_state, inbox.callback("leader")),
            session.declare_subscriber(keys.bye_all, inbox.callback("bye")),
            session.declare_subscriber(keys.fault_done, inbox.callback("fault_done")),
        ]
        pubs = {i: declare_publisher(session, keys.world_to(i)) for i in scenario.ids}
        others = {
            "clock": declare_publisher(session, keys.world_clock),
            "event": declare_publisher(session, keys.events),
            "progress": declare_publisher(session, keys.world_progress),
            "fault": declare_publisher(session, keys.fault_request),
        }
        bye_pub = declare_publisher(session, keys.bye("world"))  # recording
        if args.publish_state:  # recording
            from contract.keys import world_state_key

            others["state"] = declare_publisher(session, world_state_key(keys))

        relay: list[tuple[str, bytes]] | None = [] if args.relay else None  # recording
        if relay is not None:
            relay_pub = declare_publisher(session, f"{keys.prefix}/world/relay")
            relayed = {"clock": keys.world_clock, "state": f"{keys.prefix}/world/state"}

            def flush_relay() -> None:
                if relay:
                    head = len(keys.prefix) + 1
                    relay_pub.put(messages.encode_relay(node.core.k, node._seq("relay"),
                                                        [(key[head:], data) for key, data in relay]))
                    relay.clear()

        def send(kind: str, i: int, payload: bytes) -> None:
            if relay is not None and kind == "clock":  # recording: one relay message a tick
                flush_relay()
            if kind == "inbox":
                pubs[i].put(payload)
                if relay is not None:
                    relay.append((keys.world_to(i), payload))
            else:
                others[kind].put(payload)
                if relay is not None and kind in relayed:
                    relay.append((relayed[kind], payload))

        node = WorldNode(scenario, send)
        node.publish_state = bool(args.publish_state)  # recording
        dispatch = Dispatcher(node, keys, present)
        dispatch.relay = relay  # recording
        token = declare_token(session, keys.alive("world"))
        try:
            if args.wait_recorder:  # recording: the recorder must hear this session's first message
                wait_for_tokens(inbox, present, [keys.alive("recorder")], args.join_timeout,
                                f"{PROG}: waiting for the recorder", opts.endpoints(), on_other=dispatch)
            code = run_lockstep(node, inbox, dispatch, args, opts.endpoints())
            if relay is not None:  # recording: the rest of the copies
                flush_relay()
            # recording: the world's own bye, last of its messages: what it sent on each key
            bye_pub.put(messages.encode_bye(node.core.k, 0, "world", {
                "dropped": node.drops.as_dict(), "sent_by_key": node.sent_by_key(),
                "byes": sorted(node.byes), "active": [i for i in scenario.ids if node.core.active[i - 1]]}))
        finally:
            del token
        del subs
        if args.result:
            write_result(Path(args.result), node)
    return code


def run_lockstep(node: WorldNode, inbox: Inbox, dispatch: Dispatcher, args: argparse.Namespace,
                 endpoints: str) -> int:
    scenario = node.scenario
    deadline = scenario.run.loss_deadline_s

    def join_timeout() -> None:
        missing = [f"agent/{i}" for i in scenario.ids if i not in node.hellos]
        if 0 not in node.leader:
            missing.append("leader")
        raise JoinTimeout(f"{PROG}: not joined after {args.join_timeout:g} s: {', '.join(missing)} "
                          f"(endpoints tried: {endpoints})")

    # While the peers are still meshing, Zenoh may report a token gone and back (seen with
    # --auth): only from tick 0 on is a vanished token a lost process; a process that really
    # dies while joining never says hello, and the join deadline names it.
    try:
        wait_until(inbox, dispatch, lambda: node.joined, args.join_timeout, join_timeout)
    except AgentLost as exc:  # a follower died while the others were still joining
        node.aborted = str(exc)
        print(f"{PROG}: {exc} (before tick 0); stopping the run", file=sys.stderr, flush=True)
        return EXIT_AGENT_LOST
    except RoleLost as exc:
        node.aborted = str(exc)
        print(f"{PROG}: {exc} (before tick 0); stopping", file=sys.stderr, flush=True)
        return 1
    dispatch.running = True  # from here on a vanished token is a lost process
    start = time.monotonic()
    last_progress = 0.0
    ticks = node.ticks
    faults = node.core.links.faults
    # recording: the run has joined (an event for the log; nobody acts on it)
    node.send("event", 0, messages.encode_event(0, node._seq("event"), "world", "join",
                                                followers=sorted(node.hellos)))
    pace = node.dt / args.pace if args.pace > 0 else 0.0  # recording: wall seconds per tick
    try:
        while node.core.k < ticks:
            if pace:  # recording (--live): delay tick k until start + k * pace; the numbers do not change
                ahead = start + node.core.k * pace - time.monotonic()
                if ahead > 0:
                    time.sleep(ahead)
            now = time.monotonic()
            if now - last_progress >= 0.1:
                last_progress = now
                node.send("progress", 0, messages.encode_progress(node.core.k, node._seq("progress"), ticks, now - start))
            node.record_tick()
            if faults.has_process_faults:
                apply_process_faults(node, inbox, dispatch, args)
            node.apply_rejoins()
            node.start_tick()
            wait_until(inbox, dispatch, lambda: node.tick_complete, deadline,
                       lambda: node.missed_deadline(deadline))
            node.finish_tick()
        node.finish_run()
    except AgentLost as exc:
        node.aborted = str(exc)
        if node.publish_state:  # recording: the last state (the truncated trajectory's last row)
            node.send_state(node.core.k)
        node.events.append({"k": exc.tick, "event": "lost", "follower": exc.fid, "cause": exc.cause})
        node.send("event", 0, messages.encode_event(exc.tick, node._seq("event"), "world", "abort",
                                                    follower=exc.fid, cause=exc.cause))
        print(f"{PROG}: {exc}; aborting the run (on_agent_loss = \"abort\")", file=sys.stderr, flush=True)
        return EXIT_AGENT_LOST
    except RoleLost as exc:
        node.aborted = str(exc)
        if node.publish_state:  # recording
            node.send_state(node.core.k)
        node.send("event", 0, messages.encode_event(exc.tick, node._seq("event"), "world", "abort",
                                                    role=exc.role, cause=str(exc)))
        print(f"{PROG}: {exc}; stopping", file=sys.stderr, flush=True)
        return 1
    dispatch.running = False  # from here on, processes leaving is the normal end
    node.wall_s = wall = time.monotonic() - start
    node.send("progress", 0, messages.encode_progress(node.core.k, node._seq("progress"), ticks, wall))
    expected = {f"agent/{i}" for i in scenario.ids if node.core.active[i - 1]} | {"leader"}

    def no_byes() -> None:
        missing = sorted(expected - set(node.byes))
        print(f"{PROG}: no final counters from {', '.join(missing)} within 2 s", file=sys.stderr, flush=True)
        expected.clear()

    wait_until(inbox, dispatch, lambda: expected <= set(node.byes), 2.0, no_byes)
    return 0


def apply_process_faults(node: WorldNode, inbox: Inbox, dispatch: Dispatcher, args: argparse.Namespace) -> None:
    """Execute the kill / freeze / restart faults due at this tick, through the orchestrator.

    The world waits for the orchestrator to confirm each one before it publishes the tick, so
    the fault acts at exactly this tick (``docs/faults.md``); a restart also waits for the new
    process's hello.
    """
    core = node.core
    for action in core.links.faults.process_actions(core.k):
        fid = action.fid
        if action.role == "agent" and fid is not None:
            if action.kind in ("kill", "freeze") and not core.active[fid - 1]:
                continue
            if action.kind == "restart" and core.active[fid - 1]:
                continue
        node.fault_done.clear()
        if action.role == "agent" and fid is not None and action.kind in ("kill", "freeze"):
            node.faulted[fid] = ("killed (fault)" if action.kind == "kill" else
                                 f"no control within the {node.scenario.run.loss_deadline_s:g} s deadline "
                                 "(frozen, fault)")
        node.request_fault(action.kind, action.role, fid, action.duration)
        if action.role == "world":
            continue  # the orchestrator executes it; nothing to wait for here
        wait_until(inbox, dispatch, lambda: bool(node.fault_done), 5.0,
                   lambda: _no_confirmation(action.kind, action.role, fid))
        done = node.fault_done[0]
        if not done.get("ok", False):
            print(f"{PROG}: fault {action.kind} of {action.role} {fid or ''} at tick {core.k} not done: "
                  f"{done.get('detail', '')}", file=sys.stderr, flush=True)
            continue
        if action.role == "agent" and fid is not None:
            if action.kind == "kill" and core.active[fid - 1]:
                node.lose(fid, "killed (fault)")
            elif action.kind == "restart":
                wait_until(inbox, dispatch, lambda: fid in node.pending_rejoin, args.join_timeout,
                           lambda: _no_rejoin(fid, args.join_timeout))


def _no_confirmation(kind: str, role: str, fid: int | None) -> None:
    raise RoleLost("orchestrator", -1, f"no confirmation of the {kind} of {role} {fid or ''} within 5 s")


def _no_rejoin(fid: int, timeout: float) -> None:
    raise JoinTimeout(f"{PROG}: restarted follower {fid} did not say hello within {timeout:g} s")


def write_result(directory: Path, node: WorldNode) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    traj = node.traj if node.aborted is None else node.traj.truncated(node.core.k)
    traj.save(directory / "result.npz")
    info = node.counters()
    info["ticks_done"] = node.core.k
    info["loop_wall_s"] = node.wall_s
    info["aborted"] = node.aborted
    tmp = directory / "result.json.part"
    tmp.write_text(json.dumps(info, sort_keys=True))
    tmp.replace(directory / "result.json")


def main(argv: Sequence[str] | None = None) -> int:
    return node_main(PROG, argv, build_parser, body)
