"""``formation world``: the process around the world's node; ``python -m formation.world``.

Flags, the session, the subscribers and publishers, the relay to the recorder, the result
files. The node is ``world/node.py`` (``WorldNode``), its lockstep ``world/lockstep.py``, the
tick's order ``world/tick.py``; ``docs/architecture.md``, ``docs/faults.md``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from formation.contract.keys import Keys, rel_heartbeat
from formation.contract.messages.control import Bye
from formation.contract.messages.recording import Relay
from formation.transport.runtime import Heartbeat, add_node_args, node_main, node_session
from formation.transport.session import declare_publisher, declare_token
from formation.world.lockstep import PROG, LockstepWorld, run_lockstep
from formation.world.node import WorldNode

if TYPE_CHECKING:
    from formation.transport.session import Session


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="The world of a formation run.")
    p.add_argument(
        "--result",
        metavar="DIR",
        help="stream the trajectory to DIR/trajectory.npy as the run goes; write result.json there",
    )
    # recording: publish world/state every tick (for the recorder / live view); pace the ticks
    p.add_argument(
        "--publish-state",
        action="store_true",
        help="publish the whole state of every tick on world/state (recorded or live runs)",
    )
    p.add_argument(
        "--pace",
        type=float,
        default=0.0,
        metavar="X",
        help="run at most X simulated seconds per wall second (0: as fast as possible); "
        "it only delays ticks, never changes a number",
    )
    p.add_argument(
        "--relay",
        action="store_true",  # recording
        help="send the recorder one world/relay message a tick with copies of the tick's "
        "inboxes, clock, state, outs and leader state (instead of it subscribing to each)",
    )
    p.add_argument(
        "--wait-recorder",
        action="store_true",  # recording
        help="publish nothing before the recorder's token is seen (a recorded run)",
    )
    add_node_args(p)
    return p


class Outlets:
    """The world's publishers (``send(kind, i, payload)`` for the node) and, recording with
    ``--relay``, the copies of each tick's lockstep messages for the recorder, sent as one
    ``world/relay`` message a tick (before each clock, and once at the end: :meth:`flush`)."""

    def __init__(
        self, session: Session, keys: Keys, ids: Sequence[int], args: argparse.Namespace
    ) -> None:
        self.keys = keys
        self.pubs = {i: declare_publisher(session, keys.world_to(i)) for i in ids}
        self.others = {
            "clock": declare_publisher(session, keys.world_clock),
            "event": declare_publisher(session, keys.events),
            "progress": declare_publisher(session, keys.world_progress),
            "fault": declare_publisher(session, keys.fault_request),
        }
        if args.publish_state:  # recording
            self.others["state"] = declare_publisher(session, keys.world_state)
        self.relay: list[tuple[str, bytes]] | None = [] if args.relay else None  # recording
        if self.relay is not None:
            self.relay_pub = declare_publisher(session, keys.world_relay)
            self.relayed = {"clock": keys.world_clock, "state": keys.world_state}
        self.node: WorldNode | None = None  # whose tick and numbering the relay messages carry

    def send(self, kind: str, i: int, payload: bytes) -> None:
        relay = self.relay
        if relay is not None and kind == "clock":  # recording: one relay message a tick
            self.flush()
        if kind == "inbox":
            self.pubs[i].put(payload)
            if relay is not None:
                relay.append((self.keys.world_to(i), payload))
        else:
            self.others[kind].put(payload)
            if relay is not None and kind in self.relayed:
                relay.append((self.relayed[kind], payload))

    def copy(self, key: str, payload: bytes) -> None:
        """Recording: a message the world received (an out, a leader state), for the relay."""
        if self.relay is not None:
            self.relay.append((key, payload))

    def flush(self) -> None:
        """Recording: the copies held so far, in one world/relay message."""
        if self.relay and self.node is not None:
            head = len(self.keys.prefix) + 1
            node = self.node
            copies = [(key[head:], data) for key, data in self.relay]
            self.relay_pub.put(Relay(node.core.k, node._seq("relay"), tuple(copies)).encode())
            self.relay.clear()


def run_world(args: argparse.Namespace) -> int:
    """Be the world of the run: declare, join, run the lockstep, say bye, write the result."""
    with node_session(args, "world") as ctx:
        session, keys, loop, scenario = ctx.session, ctx.keys, ctx.loop, ctx.scenario

        def on_out(key: str, payload: bytes) -> None:
            outlets.copy(key, payload)  # recording
            node.on_out(None, payload, key)  # the key must be exactly one of agent/<i>/out

        def on_leader(key: str, payload: bytes) -> None:
            outlets.copy(key, payload)  # recording
            node.on_leader(payload, key)

        out_tag = loop.subscribe(keys.agent_out_all, on_out, hot=True)
        leader_tag = loop.subscribe(keys.leader_state, on_leader, hot=True)
        loop.subscribe(keys.bye_all, lambda key, payload: node.on_bye(key, payload))
        loop.subscribe(keys.fault_done, lambda key, payload: node.on_fault_done(payload, key))
        outlets = Outlets(session, keys, scenario.ids, args)
        bye_pub = declare_publisher(session, keys.bye("world"))  # recording
        node = outlets.node = LockstepWorld(scenario, outlets.send, loop, keys, args)
        node.publish_state = bool(args.publish_state)  # recording
        loop.expect(lambda: leader_tag if node.awaits_leader() else out_tag)
        token = declare_token(session, keys.alive("world"))
        try:
            if args.wait_recorder:  # recording: the recorder must hear this session's first message
                loop.wait_for_tokens(
                    [keys.alive("recorder")],
                    args.join_timeout,
                    f"{PROG}: waiting for the recorder",
                    ctx.opts.endpoints(),
                )
            heartbeat = Heartbeat(
                session, loop, keys, "world", lambda: node.core.k
            )  # a frozen world shows
            code = run_lockstep(node, ctx.opts.endpoints())
            if args.result:
                # first: the orchestrator reads a written result as "the world has finished its
                # run"; what follows (the bye, the session's close) may block on a host that went
                # silent, up to the lease, and the heartbeat has stopped (orchestrator/monitor.py)
                write_result(Path(args.result), node)
            outlets.flush()  # recording: the rest of the copies
            # recording: the world's own bye, last of its messages: what it sent on each key
            active = [i for i in scenario.ids if node.core.active[i - 1]]
            bye_pub.put(
                Bye(
                    node.core.k,
                    0,
                    "world",
                    {
                        "dropped": node.drops.as_dict(),
                        "sent_by_key": {
                            **node.sent_by_key(),
                            rel_heartbeat("world"): heartbeat.sent,
                        },
                        "byes": sorted(node.byes),
                        "active": active,
                    },
                ).encode()
            )
        finally:
            del token
    return code


def write_result(directory: Path, node: LockstepWorld) -> None:
    """trajectory.npy (streamed there as the run went: closed here, cut at the tick an abort
    ended it; ``contract/trajectory_stream.py``) and result.json (the counters, the events, the
    wall time) for the orchestrator."""
    directory.mkdir(parents=True, exist_ok=True)
    node.stream.close(node.core.k + 1)
    info = node.counters()
    info["ticks_done"] = node.core.k
    info["loop_wall_s"] = node.wall_s
    info["aborted"] = node.aborted
    tmp = directory / "result.json.part"
    tmp.write_text(json.dumps(info, sort_keys=True))
    tmp.replace(directory / "result.json")


def main(argv: Sequence[str] | None = None) -> int:
    return node_main(PROG, argv, build_parser, run_world)
