"""The lockstep floor of ``formation bench``: the bare two-hop loop with the run's Zenoh settings.

``python -m formation.orchestrator.bench.floor world --n N --ticks K --run RUN --connect EP
--listen WEP`` publishes tick k (one small msgpack message on ``floor/<run>/tick``), waits until
each of the N ``python -m formation.orchestrator.bench.floor agent --id I ...`` processes has
answered it with one small msgpack message on ``floor/<run>/ans/<i>``, and repeats K times. No
law, no recording, no per-follower inbox: what is left is what any tick of a run costs at least
(two network hops, N + 1 Python deliveries, N + 1 msgpack encodes and decodes).

It is bare on purpose: it measures Zenoh and the event queue without the project's runtime, so
it does not use the node loop of the run's processes (``transport/node.py``) and waits on its
queue itself. What it does use is the run's own (``transport/``): the same session options
(peer, multicast off, ``connect_scouted`` off, explicit endpoints) and the run's star
(``orchestrator/network.py``): gossip off (``--no-gossip``), the floor world listening on its own
endpoint (``--listen``) and connected to the bench's, every agent connected to both
(``formation bench`` passes them: ``orchestrator/bench/measure.py: measure_floor``); publishers with
CongestionControl.BLOCK, callbacks that only push onto one queue, the join handshake
(subscribers, then a liveliness token, then the world waits for every token), deadlines on
every wait. The world prints one JSON line: ticks, n, wall_s, ticks_per_s, join_s; it also
publishes ``floor/<run>/progress`` at ticks K/10 and 9K/10 (the bench reads CPU times there).

The **neighbour floor** (``--neighbours J,K,...`` on each agent, its graph neighbours in the
run's topology, with the endpoints the run would hand out: ``formation bench`` passes them) has
the message pattern of a real run: each agent also subscribes to its neighbours' keys
(``floor/<run>/nbr/<j>``), publishes its own there just before its answer (its own publisher,
BLOCK, not express: as a follower of a run with emulated links), and answers tick k only once it
holds its neighbours' messages of tick k - 1 (k >= 1): the "p2p" pattern. Its join: subscribers,
a token, every neighbour's token in view, then a second token (``ready``) that the world waits
for.

Two options add back one part of a real tick at a time (``formation bench --ladder``):

* ``--fanout each``: the world sends one message per agent on ``floor/<run>/to/<i>`` (as the
  real world sends one inbox per follower) instead of one broadcast;
* ``--work law`` (agents): each agent answers with what a real follower computes: it decodes a
  real inbox (its tick-0 inbox of the bench's grid formation), runs ``AgentCore.step`` on it
  and sends the encoded ``out``; the world then decodes the answers with ``decode_out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import msgpack

from formation.transport.channels import ChannelQueue
from formation.transport.events import track_liveliness, wait_for_tokens
from formation.transport.lifetime import StopRequested, die_with_parent, install_stop_signals
from formation.transport.options import options_from_args, use_role_runtime
from formation.transport.runtime import node_main, settle_heap
from formation.transport.session import declare_publisher, declare_token, open_session

PROG = "python -m formation.orchestrator.bench.floor"


def _prefix(run: str) -> str:
    return f"floor/{run}"


def build_parser() -> argparse.ArgumentParser:
    from formation.transport.options import add_zenoh_args

    p = argparse.ArgumentParser(prog=PROG, description="The bare lockstep of formation bench.")
    p.add_argument("role", choices=("world", "agent"))
    p.add_argument("--run", required=True, help="the run id (key prefix floor/<run>/)")
    p.add_argument("--n", type=int, default=0, help="how many agents answer each tick")
    p.add_argument("--id", type=int, default=0, dest="fid", help="agent: its id, 1..N")
    p.add_argument("--ticks", type=int, default=1000, help="world: how many ticks to time")
    p.add_argument("--dim", type=int, default=2, help="size of the vectors in an answer")
    p.add_argument(
        "--fanout",
        choices=("one", "each"),
        default="one",
        help="one broadcast tick message, or one message per agent (default one)",
    )
    p.add_argument(
        "--work",
        choices=("none", "law"),
        default="none",
        help="none: answer at once; law: do a real follower's decode, step and encode",
    )
    p.add_argument(
        "--neighbours",
        default="",
        metavar="J,K,...",
        help="agent: also hear these agents (the neighbour floor): answer tick k once their "
        "messages of tick k - 1 are in",
    )
    p.add_argument("--join-timeout", type=float, default=30.0, metavar="S")
    p.add_argument(
        "--tick-deadline",
        type=float,
        default=5.0,
        metavar="S",
        help="world: give up when a tick's answers take longer than this",
    )
    p.add_argument("--die-with-parent", action="store_true", help=argparse.SUPPRESS)
    add_zenoh_args(p)
    return p


def tick_message(k: int, end: bool = False) -> bytes:
    return msgpack.packb(
        {"ver": 1, "type": "tick", "k": k, "seq": k, "src": "world", "t": k * 0.01, "end": end},
        use_bin_type=True,
    )


def answer_message(k: int, fid: int, dim: int) -> bytes:
    """The size and shape of a follower's ``out``: three float64 vectors."""
    z = [0.0] * dim
    return msgpack.packb(
        {"ver": 1, "type": "out", "k": k, "seq": k, "src": fid, "u": z, "p0hat": z, "v0hat": z},
        use_bin_type=True,
    )


def law_answerer(n: int, fid: int) -> Callable[[int], bytes]:
    """A real follower's work for one tick, on its tick-0 inbox of the bench's grid formation:
    decode the inbox, step the AgentCore, encode the out (stamped with tick k)."""
    from formation.agent.core import AgentCore
    from formation.contract.messages.lockstep import (
        NbrData,
        decode_inbox,
        encode_inbox,
        encode_out,
    )
    from formation.contract.scenario import scenario_from_dict
    from formation.leader.core import LeaderCore
    from formation.orchestrator.bench import grid_scenario_dict
    from formation.world.core import WorldCore

    scenario = scenario_from_dict(grid_scenario_dict(n, 100), source="<floor>")
    lead = LeaderCore(scenario)
    box = WorldCore(scenario).inboxes(lead.p0, lead.v0)[fid - 1]
    assert box is not None
    payload = encode_inbox(box)
    core = AgentCore(scenario, fid)
    # its neighbours' data of tick 0, as they send it (their first reports)
    world = WorldCore(scenario)
    firsts: dict[int, NbrData] = {}
    for j, b in enumerate(world.inboxes(lead.p0, lead.v0), 1):
        assert b is not None  # (every follower is active at tick 0)
        first = AgentCore(scenario, j).first_report(b)
        assert first is not None  # (a new core has sent nothing yet)
        firsts[j] = first

    def answer(k: int) -> bytes:
        inbox = decode_inbox(payload, scenario.dim)
        core.tick = 0
        for j in core.radio.neighbours:
            core.radio.data[j][0] = firsts[j]
        ans = core.answer(inbox)
        out, data = ans.out, ans.data
        return encode_out(k, k, fid, out.u, out.p0hat_next, out.v0hat_next, data.p, data.v)

    return answer


def run_floor(args: argparse.Namespace) -> int:
    """Be the floor's world or one of its agents (``role``)."""
    if args.die_with_parent:
        die_with_parent()
    opts = options_from_args(args)
    inbox = (
        ChannelQueue()
    )  # the run's receive path (transport/channels.py): the floor stays its floor
    install_stop_signals(inbox)
    prefix = _prefix(args.run)
    use_role_runtime(args.role)  # the run's Zenoh threads for the role: its agents a follower's
    with open_session(opts) as session:
        settle_heap()  # and its collector settings (transport/runtime.py)
        if args.role == "world":
            return world(session, inbox, prefix, args, opts.endpoints())
        return agent(session, inbox, prefix, args, opts.endpoints())


def world(
    session: Any, inbox: ChannelQueue, prefix: str, args: argparse.Namespace, endpoints: str
) -> int:
    start = time.monotonic()
    n = args.n
    present: set[str] = set()
    live = inbox.subscribe_liveliness(session, f"{prefix}/alive/**", "alive")
    sub = inbox.subscribe(session, f"{prefix}/ans/*", "ans", hot=True)
    if args.fanout == "one":
        one = declare_publisher(session, f"{prefix}/tick")
        pubs = None
    else:
        pubs = [declare_publisher(session, f"{prefix}/to/{i}") for i in range(1, n + 1)]
    progress = declare_publisher(session, f"{prefix}/progress")
    if args.work == "law":
        from formation.contract.messages.lockstep import decode_out

        def tick_of(payload: bytes) -> int:
            return decode_out(payload, args.dim).k
    else:

        def tick_of(payload: bytes) -> int:
            return int(msgpack.unpackb(payload, raw=False)["k"])

    token = declare_token(session, f"{prefix}/alive/world")
    wait_for_tokens(
        inbox,
        present,
        [f"{prefix}/alive/ready/{i}" for i in range(1, n + 1)],
        args.join_timeout,
        "floor world: waiting for the agents",
        endpoints,
    )
    joined = time.monotonic()
    marks = {args.ticks // 10, (9 * args.ticks) // 10}  # where formation bench reads CPU times
    t0 = time.monotonic()
    for k in range(args.ticks):
        if k in marks:
            progress.put(msgpack.packb({"k": k, "ticks": args.ticks}))
        if pubs is None:
            one.put(tick_message(k))
        else:
            for pub in pubs:
                pub.put(tick_message(k))
        got = 0
        end = time.monotonic() + args.tick_deadline
        while got < n:
            item = inbox.get(end - time.monotonic())
            if item is None:
                print(
                    f"{PROG} world: tick {k}: {got} of {n} answers within {args.tick_deadline:g} s",
                    file=sys.stderr,
                    flush=True,
                )
                return 1
            tag, _key, payload = item
            if tag == "ans":
                if tick_of(payload) == k:
                    got += 1
            elif tag == "stop":
                raise StopRequested(int(payload))
            else:
                track_liveliness(item, present)
    wall = time.monotonic() - t0
    for pub in [one] if pubs is None else pubs:
        pub.put(tick_message(args.ticks, end=True))
    print(
        json.dumps(
            {
                "ticks": args.ticks,
                "n": n,
                "wall_s": wall,
                "ticks_per_s": args.ticks / wall,
                "join_s": joined - start,
                "fanout": args.fanout,
            }
        ),
        flush=True,
    )
    del sub, live, token
    return 0


def agent(
    session: Any, inbox: ChannelQueue, prefix: str, args: argparse.Namespace, endpoints: str
) -> int:
    fid = args.fid
    key = f"{prefix}/tick" if args.fanout == "one" else f"{prefix}/to/{fid}"
    answer = (
        law_answerer(args.n, fid)
        if args.work == "law"
        else (lambda k: answer_message(k, fid, args.dim))
    )
    neighbours = [int(x) for x in args.neighbours.split(",") if x.strip()]
    sub = inbox.subscribe(session, key, "tick", hot=True)
    nbr_subs = [
        inbox.subscribe(session, f"{prefix}/nbr/{j}", f"nbr/{j}", hot=True) for j in neighbours
    ]
    pub = declare_publisher(session, f"{prefix}/ans/{fid}")
    # as the run's, with its default emulated links: its own publisher, BLOCK, not express
    nbr_pub = declare_publisher(session, f"{prefix}/nbr/{fid}") if neighbours else None
    present: set[str] = set()
    live = inbox.subscribe_liveliness(session, f"{prefix}/alive/**", "alive")
    token = declare_token(session, f"{prefix}/alive/agent/{fid}")
    wait_for_tokens(
        inbox,
        present,
        [f"{prefix}/alive/world", *(f"{prefix}/alive/agent/{j}" for j in neighbours)],
        args.join_timeout,
        f"floor agent {fid}: waiting for the world and its neighbours",
        endpoints,
    )
    # Announce only now: once the world sees every agent's ready token it ticks, and each agent has
    # its subscribers declared and the world's (and its neighbours') in view: the run's join
    # handshake, per link.
    ready = declare_token(session, f"{prefix}/alive/ready/{fid}")
    heard: dict[int, set[int]] = {}  # tick -> the neighbours whose message of that tick is in
    pending: int | None = (
        None  # a tick received, waiting for the neighbours' messages of the one before
    )

    def expected() -> str:
        """The input to block on, as the run's follower does: the tick, then each neighbour."""
        if pending is not None and pending > 0:
            got = heard.get(pending - 1, set())
            for j in neighbours:
                if j not in got:
                    return f"nbr/{j}"
        return "tick"

    inbox.expect = expected
    while True:
        item = inbox.get(args.join_timeout)
        if item is None:
            print(
                f"{PROG} agent {fid}: no tick for {args.join_timeout:g} s (endpoints: {endpoints})",
                file=sys.stderr,
                flush=True,
            )
            return 3
        tag, _key, payload = item
        if tag == "stop":
            raise StopRequested(int(payload))
        if tag == "alive":
            continue
        msg = msgpack.unpackb(payload, raw=False)
        if tag.startswith("nbr/"):
            heard.setdefault(msg["k"], set()).add(int(tag[4:]))
        elif msg["end"]:
            break
        else:
            pending = msg["k"]
        if pending is not None and (
            pending == 0 or len(heard.get(pending - 1, ())) >= len(neighbours)
        ):
            k, pending = pending, None
            heard.pop(k - 1, None)
            if (
                nbr_pub is not None
            ):  # first, as a follower of the run sends its data (agent/process.py)
                nbr_pub.put(answer_message(k, fid, 2 * args.dim))  # its data: p, v, p0hat, v0hat
            pub.put(answer(k))
    del token, ready, sub, nbr_subs, live
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return node_main(PROG, argv, build_parser, run_floor)


if __name__ == "__main__":
    sys.exit(main())
