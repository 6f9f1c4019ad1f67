"""``formation agent --id I``: one follower as its own OS process.

config -> session -> subscribe (its inbox, the run's events, liveliness) -> token -> hello ->
loop: one inbox for tick k in, one out for tick k back (u_i(k) and the tick k+1 estimates).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from typing import Any

from agent.core import AgentCore
from contract import messages
from contract.errors import UserError
from contract.keys import Keys
from transport.net import Inbox, declare_publisher, declare_token, track_liveliness
from transport.runtime import DropCounter, StopRequested, add_node_args, node_main, node_session

PROG = "formation agent"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="One follower of a formation run.")
    p.add_argument("--id", type=int, required=True, dest="fid", help="the follower id (1-based)")
    p.add_argument("--idle-timeout", type=float, default=30.0, metavar="S",
                   help="give up when the world sends nothing for this long (default 30 s)")
    p.add_argument("--rejoin", action="store_true",
                   help="join a run already under way (after a crash): fresh estimator, the world's tick")
    p.add_argument("--wait-recorder", action="store_true",  # recording
                   help="publish nothing before the recorder's token is seen (a recorded run)")
    add_node_args(p)
    return p


class AgentNode:
    """The follower's message handling around an AgentCore; no Zenoh inside (testable)."""

    def __init__(self, core: AgentCore, publish: Any) -> None:
        self.core = core
        self.publish = publish
        self.drops = DropCounter()
        self.seq = 0
        self.done = False
        self.lost_at: int | None = None
        self.started = False  # has an inbox of the run arrived yet?

    def hello(self) -> None:
        c = self.core
        tick = -1 if c.tick is None else c.tick
        self.publish(messages.encode_hello(tick, self._next(), c.fid, c.p0hat, c.v0hat, os.getpid()))

    def _next(self) -> int:
        self.seq += 1
        return self.seq - 1

    def on_inbox(self, payload: bytes) -> None:
        try:
            inbox = messages.decode_inbox(payload, self.core.dim)
        except messages.MessageError as exc:
            self.drops.drop(exc.cause)
            return
        if self.core.tick is not None and inbox.k != self.core.tick:
            self.drops.drop("tick")
            return
        self.started = True
        c = self.core
        out = c.step(inbox)
        self.publish(messages.encode_out(inbox.k, self._next(), c.fid, out.u, out.p0hat_next, out.v0hat_next))

    def on_event(self, payload: bytes) -> None:
        try:
            event = messages.decode_event(payload)
        except messages.MessageError as exc:
            self.drops.drop(exc.cause)
            return
        if event["event"] in ("end", "abort"):
            self.done = True
        elif event["event"] == "lost" and event.get("follower") == self.core.fid:
            # The world gave up on us (we were frozen past the deadline): leave; a restart
            # brings a fresh process.
            self.done = True
            self.lost_at = event["k"]


def body(args: argparse.Namespace) -> int:
    with node_session(args) as ctx:
        session, keys, inbox, present, scenario = ctx.session, ctx.keys, ctx.inbox, ctx.present, ctx.scenario
        if not 1 <= args.fid <= scenario.n:
            raise UserError(f"--id {args.fid}: the scenario has followers 1..{scenario.n}")
        fid = args.fid
        subs = [
            session.declare_subscriber(keys.world_to(fid), inbox.callback("inbox")),
            session.declare_subscriber(keys.events, inbox.callback("event")),
        ]
        pub = declare_publisher(session, keys.agent_out(fid))
        bye_pub = declare_publisher(session, keys.bye("agent", fid))
        token = declare_token(session, keys.alive("agent", fid))
        ctx.wait_for_peers(["world"], f"agent {fid}: waiting for the world")
        node = AgentNode(AgentCore(scenario, fid, start_tick=None if args.rejoin else 0), pub.put)
        node.hello()
        code = loop(node, inbox, keys, present, args.idle_timeout, args.join_timeout)
        if node.lost_at is not None:
            print(f"{PROG} {fid}: the world declared this follower lost at tick {node.lost_at}; exiting",
                  file=sys.stderr, flush=True)
        tick = -1 if node.core.tick is None else node.core.tick
        sent_out = node.seq  # recording: messages published on agent/<i>/out (hello + outs)
        bye_pub.put(messages.encode_bye(tick, node._next(), fid,
                                        {"dropped": node.drops.as_dict(), "sent": node.seq + 1,
                                         "sent_by_key": {f"agent/{fid}/out": sent_out}}))
        del token, subs
    return code


def loop(node: AgentNode, inbox: Inbox, keys: Keys, present: set[str], idle_timeout: float,
         join_timeout: float = 0.0) -> int:
    """Until the run ends. The first inbox may take the others' join on top of the idle
    deadline (the world starts tick 0 only when the last follower has joined)."""
    fid = node.core.fid
    watched = [k for k in (keys.alive("world"), keys.alive("orchestrator")) if k in present]
    while not node.done:
        wait = idle_timeout if node.started else idle_timeout + join_timeout
        item = inbox.get(wait)
        if item is None:
            print(f"{PROG} {fid}: waited {wait:g} s for tick {node.core.tick} from the world; "
                  "giving up", flush=True, file=sys.stderr)
            return 3
        tag, _key, payload = item
        if tag == "inbox":
            node.on_inbox(payload)
        elif tag == "event":
            node.on_event(payload)
        elif tag == "alive":
            track_liveliness(item, present)
            gone = [k.rsplit("/", 1)[-1] for k in watched if k not in present]
            if gone:
                print(f"{PROG} {fid}: the {gone[0]} left at tick {node.core.tick}; exiting",
                      flush=True, file=sys.stderr)
                return 1
        elif tag == "stop":
            raise StopRequested(int(payload))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return node_main(PROG, argv, build_parser, body)
