"""``formation world``: integrates every body in lockstep and owns the tick.

Tick k: publish the clock (the leader answers with its tick k+1 state), publish one inbox per
follower, wait until every follower's out for tick k and the leader's tick k+1 state are in,
integrate, repeat. Two network hops per tick on the critical path: world -> followers -> world.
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
from contract.net import (
    Inbox,
    JoinTimeout,
    declare_publisher,
    declare_token,
    die_with_parent,
    open_session,
    options_from_args,
    track_liveliness,
)
from contract.runtime import (
    DropCounter,
    StopRequested,
    add_node_args,
    install_stop_signals,
    node_main,
    obtain_scenario,
    run_keys,
    watch_liveliness,
)
from contract.scenario import Scenario
from orchestrator.results import Trajectory
from world.core import WorldCore

PROG = "formation world"
EXIT_AGENT_LOST = 4


class AgentLost(Exception):
    """A follower died or missed a tick's deadline while the policy is 'abort' (exit 4)."""

    def __init__(self, fid: int, tick: int, cause: str) -> None:
        self.fid, self.tick, self.cause = fid, tick, cause
        super().__init__(f"follower {fid} lost at tick {tick}: {cause}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="The world of a formation run.")
    p.add_argument("--result", metavar="DIR", help="write result.npz and result.json here")
    add_node_args(p)
    return p


class WorldNode:
    """The world's lockstep and bookkeeping around a WorldCore; no Zenoh inside (testable).

    ``send(kind, i, payload)`` publishes: kind is 'inbox' (to follower i), 'clock', 'progress'
    or 'event'.
    """

    def __init__(self, scenario: Scenario, send: Callable[[str, int, bytes], None]) -> None:
        self.scenario = scenario
        self.core = WorldCore(scenario)
        self.n = scenario.n
        self.dim = scenario.dim
        self.ticks = scenario.run.ticks
        self.send = send
        self.drops = DropCounter()
        self.seq: dict[str, int] = {}
        self.traj = Trajectory.empty(self.ticks, self.n, self.dim, list(scenario.topology.edges))
        self.hellos: set[int] = set()
        self.leader: dict[int, messages.LeaderState] = {}
        self.outs: dict[int, messages.Out] = {}
        self.byes: dict[str, dict[str, Any]] = {}
        self.u = np.zeros((self.n, self.dim))
        self.wall_s: float | None = None
        self.aborted: str | None = None

    def _seq(self, stream: str) -> int:
        n = self.seq.get(stream, 0)
        self.seq[stream] = n + 1
        return n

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
            if msg.src in self.hellos or msg.k != self.core.k:
                self.drops.drop("tick")
                return
            self.hellos.add(msg.src)
            self.core.p0hat[msg.src - 1] = msg.p0hat
            self.core.v0hat[msg.src - 1] = msg.v0hat
            return
        if msg.k != self.core.k:
            self.drops.drop("tick")
            return
        if msg.src in self.outs:
            self.drops.drop("duplicate")
            return
        self.outs[msg.src] = msg

    def on_leader(self, payload: bytes) -> None:
        try:
            msg = messages.decode_leader(payload, self.dim)
        except messages.MessageError as exc:
            self.drops.drop(exc.cause)
            return
        if msg.k != self.core.k + (1 if self.leader else 0) or msg.k in self.leader:
            self.drops.drop("tick")
            return
        self.leader[msg.k] = msg

    def on_bye(self, key: str, payload: bytes) -> None:
        try:
            msg = messages.decode_bye(payload)
        except messages.MessageError as exc:
            self.drops.drop(exc.cause)
            return
        self.byes[key.rsplit("/bye/", 1)[-1]] = msg["counters"]

    # ---- the tick ----------------------------------------------------------------------------

    @property
    def joined(self) -> bool:
        return len(self.hellos) == self.n and 0 in self.leader

    @property
    def tick_complete(self) -> bool:
        return len(self.outs) == self.n and (self.core.k + 1) in self.leader

    def record(self) -> None:
        k = self.core.k
        c = self.core
        lead = self.leader[k]
        t = self.traj
        t.t[k] = k * self.scenario.run.dt
        t.p[k], t.v[k], t.p0hat[k], t.v0hat[k] = c.p, c.v, c.p0hat, c.v0hat
        t.p0[k], t.v0[k] = lead.p0, lead.v0
        if lead.u0_prev is not None and k > 0:
            t.u0[k - 1] = lead.u0_prev

    def start_tick(self) -> None:
        """Record tick k and send every follower its inbox (after the clock, for the leader)."""
        c = self.core
        k = c.k
        self.record()
        self.send("clock", 0, messages.encode_clock(k, self._seq("clock"), k * self.scenario.run.dt))
        lead = self.leader[k]
        for i, box in enumerate(c.inboxes(lead.p0, lead.v0), start=1):
            payload = messages.encode_inbox(
                k,
                self._seq(f"inbox/{i}"),
                box.p,
                box.v,
                box.nbrs.tolist(),
                box.sensed.tolist(),
                None if box.leader is None else box.leader.tolist(),
            )
            self.send("inbox", i, payload)
        self.traj.link_up[k] = c.edges_up

    def finish_tick(self) -> None:
        """All outs of tick k are in: integrate to k+1."""
        c = self.core
        p0hat = np.empty_like(c.p0hat)
        v0hat = np.empty_like(c.v0hat)
        for i in range(1, self.n + 1):
            out = self.outs[i]
            self.u[i - 1] = out.u
            p0hat[i - 1] = out.p0hat
            v0hat[i - 1] = out.v0hat
        self.traj.u[c.k] = self.u
        self.outs = {}
        self.leader.pop(c.k - 1, None)
        c.advance(self.u.copy(), p0hat, v0hat)

    def finish_run(self) -> None:
        """Record the last tick and tell everyone the run is over."""
        self.record()
        self.traj.link_up[self.core.k] = self.core.observe()
        k = self.core.k
        self.send("clock", 0, messages.encode_clock(k, self._seq("clock"), k * self.scenario.run.dt, end=True))
        self.send("event", 0, messages.encode_event(k, self._seq("event"), "world", "end"))

    def missing(self) -> list[int]:
        return [i for i in range(1, self.n + 1) if i not in self.outs]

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
        }


class Dispatcher:
    """Routes inbox items to the node; liveliness and stop requests are handled here."""

    def __init__(self, node: WorldNode, keys: Keys, present: set[str]) -> None:
        self.node = node
        self.keys = keys
        self.present = present
        self.running = False

    def __call__(self, item: tuple[str, str, bytes]) -> None:
        tag, key, payload = item
        if tag == "out":
            self.node.on_out(self.keys.parse_agent_out(key), payload)
        elif tag == "leader":
            self.node.on_leader(payload)
        elif tag == "bye":
            self.node.on_bye(key, payload)
        elif tag == "alive":
            track_liveliness(item, self.present)
            if self.running and payload == b"delete":
                parsed = self.keys.parse_alive(key)
                if parsed and parsed[0] == "agent" and parsed[1] is not None:
                    raise AgentLost(parsed[1], self.node.core.k, "its process is gone (liveliness token vanished)")
                if parsed and parsed[0] in ("leader", "orchestrator"):
                    raise RoleLost(parsed[0], self.node.core.k)
        elif tag == "stop":
            raise StopRequested(int(payload))


class RoleLost(Exception):
    def __init__(self, role: str, tick: int) -> None:
        self.role, self.tick = role, tick
        super().__init__(f"the {role} left at tick {tick}")


def wait_until(inbox: Inbox, dispatch: Dispatcher, done: Callable[[], bool], deadline_s: float,
               on_timeout: Callable[[], Exception]) -> None:
    """Feed inbox items to ``dispatch`` until ``done()``; raise ``on_timeout()`` at the deadline."""
    end = time.monotonic() + deadline_s
    while not done():
        item = inbox.get(end - time.monotonic())
        if item is None:
            raise on_timeout()
        dispatch(item)


def body(args: argparse.Namespace) -> int:
    if args.die_with_parent:
        die_with_parent()
    keys = run_keys(args)
    opts = options_from_args(args)
    inbox = Inbox()
    install_stop_signals(inbox)
    present: set[str] = set()
    with open_session(opts) as session:
        live = watch_liveliness(session, keys, inbox)
        scenario = obtain_scenario(session, keys, args, inbox, present, opts.endpoints())
        subs = [
            session.declare_subscriber(keys.agent_out_all, inbox.callback("out")),
            session.declare_subscriber(keys.leader_state, inbox.callback("leader")),
            session.declare_subscriber(keys.bye_all, inbox.callback("bye")),
        ]
        pubs = {i: declare_publisher(session, keys.world_to(i)) for i in scenario.ids}
        clock = declare_publisher(session, keys.world_clock)
        events = declare_publisher(session, keys.events)
        progress_pub = declare_publisher(session, f"{keys.prefix}/world/progress")

        def send(kind: str, i: int, payload: bytes) -> None:
            if kind == "inbox":
                pubs[i].put(payload)
            elif kind == "clock":
                clock.put(payload)
            elif kind == "event":
                events.put(payload)
            else:
                progress_pub.put(payload)

        node = WorldNode(scenario, send)
        dispatch = Dispatcher(node, keys, present)
        token = declare_token(session, keys.alive("world"))
        try:
            code = run_lockstep(node, inbox, dispatch, scenario, args, opts.endpoints(), send)
        finally:
            del token
        del subs, live
        if args.result:
            write_result(Path(args.result), node)
    return code


def run_lockstep(node: WorldNode, inbox: Inbox, dispatch: Dispatcher, scenario: Scenario,
                 args: argparse.Namespace, endpoints: str, send: Callable[[str, int, bytes], None]) -> int:
    deadline = scenario.run.loss_deadline_s

    def join_timeout() -> Exception:
        missing = [f"agent/{i}" for i in scenario.ids if i not in node.hellos]
        if 0 not in node.leader:
            missing.append("leader")
        return JoinTimeout(f"{PROG}: not joined after {args.join_timeout:g} s: {', '.join(missing)} "
                           f"(endpoints tried: {endpoints})")

    wait_until(inbox, dispatch, lambda: node.joined, args.join_timeout, join_timeout)
    dispatch.running = True
    start = time.monotonic()
    last_progress = 0.0
    ticks = node.ticks
    try:
        while node.core.k < ticks:
            now = time.monotonic()
            if now - last_progress >= 0.1:
                last_progress = now
                send("progress", 0, messages.encode_progress(node.core.k, node._seq("progress"), ticks, now - start))
            node.start_tick()
            wait_until(inbox, dispatch, lambda: node.tick_complete, deadline,
                       lambda: AgentLost(node.missing()[0] if node.missing() else 0, node.core.k,
                                         f"no control within the {deadline:g} s deadline"
                                         + ("" if node.missing() else " (the leader's state is missing)")))
            node.finish_tick()
        node.finish_run()
    except AgentLost as exc:
        node.send("event", 0, messages.encode_event(node.core.k, node._seq("event"), "world", "abort",
                                                    follower=exc.fid, cause=exc.cause))
        node.aborted = str(exc)
        print(f"{PROG}: {exc}; aborting the run (on_agent_loss = \"abort\")", file=sys.stderr, flush=True)
        return EXIT_AGENT_LOST
    except RoleLost as exc:
        print(f"{PROG}: {exc}; stopping", file=sys.stderr, flush=True)
        return 1
    dispatch.running = False  # from here on, processes leaving is the normal end
    wall = time.monotonic() - start
    node.wall_s = wall
    send("progress", 0, messages.encode_progress(node.core.k, node._seq("progress"), ticks, wall))
    expected = {f"agent/{i}" for i in scenario.ids} | {"leader"}
    try:
        wait_until(inbox, dispatch, lambda: expected <= set(node.byes), 2.0, lambda: TimeoutError())
    except TimeoutError:
        missing = sorted(expected - set(node.byes))
        print(f"{PROG}: no final counters from {', '.join(missing)} within 2 s", file=sys.stderr, flush=True)
    return 0


def write_result(directory: Path, node: WorldNode) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    node.traj.save(directory / "result.npz")
    info = node.counters()
    info["ticks_done"] = node.core.k
    info["loop_wall_s"] = node.wall_s
    info["aborted"] = node.aborted
    tmp = directory / "result.json.part"
    tmp.write_text(json.dumps(info, sort_keys=True))
    tmp.replace(directory / "result.json")


def main(argv: Sequence[str] | None = None) -> int:
    return node_main(PROG, argv, build_parser, body)
