"""``formation agent --id I``: one follower as its own OS process.

config -> session -> subscribe (its inbox, the run's events, liveliness) -> token -> hello ->
the node loop (``transport/node.py``) until the run ends: tick k's inputs in (today the world's
inbox), then one out for tick k back (u_i(k) and the tick k+1 estimates).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence

from agent.core import AgentCore
from contract import messages
from contract.errors import UserError
from contract.keys import Keys
from transport.net import declare_publisher, declare_token
from transport.node import DeadlinePassed, NodeLoop, PeerLeft
from transport.runtime import DropCounter, add_node_args, node_main, node_session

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
    """The follower's message handling around an AgentCore; no Zenoh inside (testable).

    A message only delivers an input of tick k; the node steps when it holds everything tick k
    needs (:meth:`ready`; today that is the world's inbox alone, a neighbour's message will be
    another input of the same tick).
    """

    def __init__(self, core: AgentCore, publish: Callable[[bytes], None]) -> None:
        self.core = core
        self.publish = publish
        self.drops = DropCounter()
        self.seq = 0
        self.done = False
        self.lost_at: int | None = None
        self.started = False  # has an inbox of the run arrived yet?
        self.inbox: messages.Inbox | None = None  # the world's message of the tick to compute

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
        self.inbox = inbox
        self.step_if_ready()

    def ready(self) -> bool:
        """Whether every input of the tick is in (today: the world's inbox)."""
        return self.inbox is not None

    def step_if_ready(self) -> None:
        """Compute the tick and publish its out, once every input of the tick is in."""
        if not self.ready():
            return
        inbox, self.inbox = self.inbox, None
        assert inbox is not None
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


def run_follower(args: argparse.Namespace) -> int:
    """Join the run as follower ``--id``, answer every tick until the run ends, say bye."""
    with node_session(args, "agent") as ctx:
        keys, loop, scenario = ctx.keys, ctx.loop, ctx.scenario
        if not 1 <= args.fid <= scenario.n:
            raise UserError(f"--id {args.fid}: the scenario has followers 1..{scenario.n}")
        fid = args.fid
        inbox_tag = loop.subscribe(keys.world_to(fid))
        event_tag = loop.subscribe(keys.events)
        pub = declare_publisher(ctx.session, keys.agent_out(fid))
        bye_pub = declare_publisher(ctx.session, keys.bye("agent", fid))
        token = declare_token(ctx.session, keys.alive("agent", fid))
        ctx.wait_for_peers(["world"], f"agent {fid}: waiting for the world")
        node = AgentNode(AgentCore(scenario, fid, start_tick=None if args.rejoin else 0), pub.put)
        loop.on(inbox_tag, lambda _key, payload: node.on_inbox(payload))
        loop.on(event_tag, lambda _key, payload: node.on_event(payload))
        node.hello()
        if not args.die_with_parent:  # started by hand: say that it is in (formation run's children log nothing)
            print(f"{PROG} {fid}: joined run {keys.run_id} ({scenario.name}, {scenario.n} followers); the run "
                  "starts when every process has joined", flush=True)
        code = follow_world(node, loop, keys, args.idle_timeout, args.join_timeout)
        if node.lost_at is not None:
            print(f"{PROG} {fid}: the world declared this follower lost at tick {node.lost_at}; exiting",
                  file=sys.stderr, flush=True)
        tick = -1 if node.core.tick is None else node.core.tick
        sent_out = node.seq  # recording: messages published on agent/<i>/out (hello + outs)
        bye_pub.put(messages.encode_bye(tick, node._next(), fid,
                                        {"dropped": node.drops.as_dict(), "sent": node.seq + 1,
                                         "sent_by_key": {f"agent/{fid}/out": sent_out}}))
        del token
    return code


def follow_world(node: AgentNode, loop: NodeLoop, keys: Keys, idle_timeout: float,
                 join_timeout: float = 0.0) -> int:
    """Until the run ends: 0; 3 when the world sends nothing for ``idle_timeout`` (the first
    inbox may take the others' join on top: the world starts tick 0 only when the last follower
    has joined); 1 when the world or the orchestrator leaves."""
    fid = node.core.fid
    loop.watch_present({keys.alive("world"): "world", keys.alive("orchestrator"): "orchestrator"})

    def waiting_for() -> str:
        return f"tick {node.core.tick} from the world"

    try:
        loop.run_until(lambda: node.started or node.done, idle_timeout + join_timeout, waiting_for,
                       idle=True)
        loop.run_until(lambda: node.done, idle_timeout, waiting_for, idle=True)
    except DeadlinePassed as exc:
        print(f"{PROG} {fid}: {exc}; giving up", flush=True, file=sys.stderr)
        return 3
    except PeerLeft as exc:
        print(f"{PROG} {fid}: the {exc.role} left at tick {node.core.tick}; exiting", flush=True,
              file=sys.stderr)
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return node_main(PROG, argv, build_parser, run_follower)
