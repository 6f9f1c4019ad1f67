"""``formation leader``: the virtual leader as its own OS process.

It sends its states of ticks 0 .. LEADER_AHEAD once the world is there, then, each time the
world's clock says tick k has started (every CLOCK_EVERY ticks), those up to tick k +
LEADER_AHEAD, in one message: ahead of the world, so the world never waits for it, and one
message per CLOCK_EVERY ticks (``contract/messages/lockstep.py``). A live leader (a joystick,
another program) would replace ``LeaderCore.advance`` and keep this loop, with a smaller lead.

The clock passes the one accept function (``contract/accept.py``; docs/architecture.md, "Threat
model"): exactly the key ``world/clock``, from the world, a finite float64 time, a tick from
the last clock's to LEADER_AHEAD after it (the world sends one every CLOCK_EVERY ticks and the
end's at the last tick; it cannot pass the last state the leader sent, LEADER_AHEAD after the
clock it answered, so even after a lost clock the next is within the window). The same clock
again is a ``duplicate``, a different one for a tick it has a ``conflict``, counted and listed
in the bye (the row's ``conflicts``). A clock changes no number of the run (the leader's states
do not depend on it, only when they are sent), so a conflict is flagged, not fatal; a forged
end that came first makes the leader leave early, which the world reports (the leader gone).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import Any

from formation.contract.accept import Conflict, Gate, accept
from formation.contract.keys import LEADER_STATE, WORLD_CLOCK, Keys
from formation.contract.messages.control import Bye
from formation.contract.messages.lockstep import CLOCK_EVERY, LEADER_AHEAD, Clock, encode_leader
from formation.leader.core import LeaderCore
from formation.transport.node import DeadlinePassed, NodeLoop, PeerLeft
from formation.transport.runtime import DropCounter, add_node_args, node_main, node_session
from formation.transport.session import declare_publisher, declare_token

PROG = "formation leader"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="The virtual leader of a formation run.")
    p.add_argument(
        "--idle-timeout",
        type=float,
        default=30.0,
        metavar="S",
        help="give up when the world's clock is silent for this long (default 30 s)",
    )
    p.add_argument(
        "--wait-recorder",
        action="store_true",  # recording
        help="publish nothing before the recorder's token is seen (a recorded run)",
    )
    add_node_args(p)
    return p


class LeaderNode:
    """Keeps the world supplied with the leader's states ahead of its clock; no Zenoh inside."""

    def __init__(
        self,
        core: LeaderCore,
        ticks: int,
        publish: Callable[[bytes], None],
        ahead: int = LEADER_AHEAD,
        keys: Keys | None = None,
    ) -> None:
        self.core = core
        self.ticks = ticks
        self.publish = publish
        self.ahead = ahead
        self.drops = DropCounter()
        self.seq = 0
        self.done = False
        self.clock = 0  # the last tick the world's clock announced
        self.next = core.tick  # the first tick not sent yet (the core holds its state)
        self.clock_key = (keys if keys is not None else Keys("local")).world_clock
        self.conflicts: list[list[Any]] = []  # [key, tick] of each conflict (the bye's)
        self.clock_gate: Gate[Clock] = Gate(
            {self.clock_key: "world"},
            Clock.decode,
            lambda c, _payload: (c.src, c.k, (c.t, c.end), False),
            self.drops.drop,
            ahead=LEADER_AHEAD,  # the world can be no further ahead (the module's docstring)
            memory=4 * CLOCK_EVERY,
            on_conflict=self.on_conflict,
        )

    def send_state(self) -> None:
        """Send the states from ``next`` up to clock + ahead (at most the last tick), in one
        message."""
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
        self.publish(encode_leader(first, self.seq, states))
        self.seq += 1

    def on_conflict(self, conflict: Conflict) -> None:
        """Two different clocks for one tick (``contract/accept.py``): listed in the bye."""
        self.conflicts.append([WORLD_CLOCK, conflict.tick])

    def on_clock(self, payload: bytes, key: str | None = None) -> None:
        """A clock of the world, through the accept function (the module's docstring)."""
        clock = accept(self.clock_gate, self.clock_key if key is None else key, payload, self.clock)
        if clock is None:
            return
        if clock.end:
            self.done = True
            return
        if clock.k > self.ticks:  # beyond the run's last tick
            self.drops.drop("early")
            return
        self.clock = clock.k
        self.send_state()


def run_leader(args: argparse.Namespace) -> int:
    """Join the run as its leader, keep the world supplied ahead of its clock, say bye."""
    with node_session(args, "leader") as ctx:
        keys, loop, scenario = ctx.keys, ctx.loop, ctx.scenario
        clock_tag = loop.subscribe(keys.world_clock, hot=True)
        pub = declare_publisher(ctx.session, keys.leader_state)
        bye_pub = declare_publisher(ctx.session, keys.bye("leader"))
        token = declare_token(ctx.session, keys.alive("leader"))
        ctx.wait_for_peers(["world"], "leader: waiting for the world")
        node = LeaderNode(LeaderCore(scenario), scenario.run.ticks, pub.put, keys=keys)
        loop.on(clock_tag, lambda key, payload: node.on_clock(payload, key))
        node.send_state()
        code = follow_clock(node, loop, keys, args.idle_timeout, args.join_timeout)
        bye_pub.put(
            Bye(
                node.clock,
                node.seq,
                "leader",
                {
                    "dropped": node.drops.as_dict(),
                    "conflicts": node.conflicts,
                    "sent": node.seq + 1,
                    "sent_by_key": {LEADER_STATE: node.seq},
                },
            ).encode()
        )  # recording
        del token
    return code


def follow_clock(
    node: LeaderNode, loop: NodeLoop, keys: Keys, idle_timeout: float, join_timeout: float
) -> int:
    """Until the run ends: 0; 3 when the world's clock is silent for ``idle_timeout`` (until the
    clock passes tick 0, the followers' join on top); 1 when the world or the orchestrator
    leaves."""
    loop.watch_present({keys.alive("world"): "world", keys.alive("orchestrator"): "orchestrator"})

    def waiting_for() -> str:
        return f"the world's clock after tick {node.clock}"

    try:
        loop.run_until(
            lambda: node.clock != 0 or node.done,
            idle_timeout + join_timeout,
            waiting_for,
            idle=True,
        )
        loop.run_until(lambda: node.done, idle_timeout, waiting_for, idle=True)
    except DeadlinePassed as exc:
        print(f"{PROG}: {exc}; giving up", file=sys.stderr, flush=True)
        return 3
    except PeerLeft as exc:
        print(
            f"{PROG}: the {exc.role} left at tick {node.clock}; exiting",
            file=sys.stderr,
            flush=True,
        )
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return node_main(PROG, argv, build_parser, run_leader)
