"""``formation leader``: the virtual leader as its own OS process.

It sends p0, v0 of tick 0 once the world is there, then, each time the world's clock says tick
k has started, the state of tick k+1: one tick ahead, so the world never waits for it. A live
leader (a joystick, another program) would replace ``LeaderCore.advance`` and keep this loop.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from contract import messages
from contract.net import (
    declare_publisher,
    declare_token,
    track_liveliness,
)
from contract.runtime import (
    DropCounter,
    StopRequested,
    add_node_args,
    node_main,
    node_session,
)
from leader.core import LeaderCore

PROG = "formation leader"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="The virtual leader of a formation run.")
    p.add_argument("--idle-timeout", type=float, default=30.0, metavar="S",
                   help="give up when the world's clock is silent for this long (default 30 s)")
    p.add_argument("--wait-recorder", action="store_true",  # recording
                   help="publish nothing before the recorder's token is seen (a recorded run)")
    add_node_args(p)
    return p


class LeaderNode:
    """Answers the world's clock with the leader's state one tick ahead; no Zenoh inside."""

    def __init__(self, core: LeaderCore, ticks: int, publish: Any) -> None:
        self.core = core
        self.ticks = ticks
        self.publish = publish
        self.drops = DropCounter()
        self.seq = 0
        self.done = False

    def send_state(self) -> None:
        c = self.core
        self.publish(messages.encode_leader(c.tick, self.seq, c.p0, c.v0, c.u0_prev))
        self.seq += 1

    def on_clock(self, payload: bytes) -> None:
        try:
            clock = messages.decode_clock(payload)
        except messages.MessageError as exc:
            self.drops.drop(exc.cause)
            return
        if clock["end"]:
            self.done = True
            return
        # Tick k started at the world: it next needs tick k+1, which we hold once advanced.
        if clock["k"] != self.core.tick or self.core.tick >= self.ticks:
            self.drops.drop("tick")
            return
        self.core.advance()
        self.send_state()


def body(args: argparse.Namespace) -> int:
    with node_session(args) as ctx:
        session, keys, inbox, present, scenario = ctx.session, ctx.keys, ctx.inbox, ctx.present, ctx.scenario
        sub = session.declare_subscriber(keys.world_clock, inbox.callback("clock"))
        pub = declare_publisher(session, keys.leader_state)
        bye_pub = declare_publisher(session, keys.bye("leader"))
        token = declare_token(session, keys.alive("leader"))
        ctx.wait_for_peers(["world"], "leader: waiting for the world")
        node = LeaderNode(LeaderCore(scenario), scenario.run.ticks, pub.put)
        node.send_state()
        watched = [k for k in (keys.alive("world"), keys.alive("orchestrator")) if k in present]
        code = 0
        while not node.done:
            # The first clock may take the followers' join on top of the idle deadline.
            wait = args.idle_timeout + (args.join_timeout if node.core.tick == 0 else 0.0)
            item = inbox.get(wait)
            if item is None:
                print(f"{PROG}: waited {wait:g} s for the world's clock at tick "
                      f"{node.core.tick}; giving up", file=sys.stderr, flush=True)
                code = 3
                break
            tag, _key, payload = item
            if tag == "clock":
                node.on_clock(payload)
            elif tag == "alive":
                track_liveliness(item, present)
                gone = [k.rsplit("/", 1)[-1] for k in watched if k not in present]
                if gone:
                    print(f"{PROG}: the {gone[0]} left at tick {node.core.tick}; exiting",
                          file=sys.stderr, flush=True)
                    code = 1
                    break
            elif tag == "stop":
                raise StopRequested(int(payload))
        bye_pub.put(messages.encode_bye(node.core.tick, node.seq, "leader",
                                        {"dropped": node.drops.as_dict(), "sent": node.seq + 1,
                                         "sent_by_key": {"leader/state": node.seq}}))  # recording
        del token, sub
    return code


def main(argv: Sequence[str] | None = None) -> int:
    return node_main(PROG, argv, build_parser, body)
