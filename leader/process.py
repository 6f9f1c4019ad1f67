"""``formation leader``: the virtual leader as its own OS process.

It sends its states of ticks 0 .. LEADER_AHEAD once the world is there, then, each time the
world's clock says tick k has started (every CLOCK_EVERY ticks), those up to tick k +
LEADER_AHEAD, in one message: ahead of the world, so the world never waits for it, and one
message per CLOCK_EVERY ticks (``contract/messages.py``). A live leader (a joystick, another
program) would replace ``LeaderCore.advance`` and keep this loop, with a smaller lead.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from contract import messages
from leader.core import LeaderCore
from transport.net import declare_publisher, declare_token, track_liveliness
from transport.runtime import DropCounter, StopRequested, add_node_args, node_main, node_session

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
    """Keeps the world supplied with the leader's states ahead of its clock; no Zenoh inside."""

    def __init__(self, core: LeaderCore, ticks: int, publish: Any, ahead: int = messages.LEADER_AHEAD) -> None:
        self.core = core
        self.ticks = ticks
        self.publish = publish
        self.ahead = ahead
        self.drops = DropCounter()
        self.seq = 0
        self.done = False
        self.clock = 0  # the last tick the world's clock announced
        self.next = core.tick  # the first tick not sent yet (the core holds its state)

    def send_state(self) -> None:
        """Send the states from ``next`` up to clock + ahead (at most the last tick), in one message."""
        c = self.core
        last = min(self.clock + self.ahead, self.ticks)
        if self.next > last:
            return
        first = self.next
        states = []
        for k in range(first, last + 1):  # the core holds tick k
            states.append((c.p0, c.v0, c.u0_prev))
            if k < self.ticks:
                c.advance()
        self.next = last + 1
        self.publish(messages.encode_leader(first, self.seq, states))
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
        k = clock["k"]
        if not self.clock <= k <= self.ticks:  # clocks only move forward, within the run
            self.drops.drop("tick")
            return
        self.clock = k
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
            wait = args.idle_timeout + (args.join_timeout if node.clock == 0 else 0.0)
            item = inbox.get(wait)
            if item is None:
                print(f"{PROG}: waited {wait:g} s for the world's clock after tick "
                      f"{node.clock}; giving up", file=sys.stderr, flush=True)
                code = 3
                break
            tag, _key, payload = item
            if tag == "clock":
                node.on_clock(payload)
            elif tag == "alive":
                track_liveliness(item, present)
                gone = [k.rsplit("/", 1)[-1] for k in watched if k not in present]
                if gone:
                    print(f"{PROG}: the {gone[0]} left at tick {node.clock}; exiting",
                          file=sys.stderr, flush=True)
                    code = 1
                    break
            elif tag == "stop":
                raise StopRequested(int(payload))
        bye_pub.put(messages.encode_bye(node.clock, node.seq, "leader",
                                        {"dropped": node.drops.as_dict(), "sent": node.seq + 1,
                                         "sent_by_key": {"leader/state": node.seq}}))  # recording
        del token, sub
    return code


def main(argv: Sequence[str] | None = None) -> int:
    return node_main(PROG, argv, build_parser, body)
