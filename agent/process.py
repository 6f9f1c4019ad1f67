"""``formation agent --id I``: one follower as its own OS process.

config -> session -> subscribe (its inbox, each graph neighbour's data, the run's events,
liveliness) -> token -> the world's and every neighbour's token in view (the join handshake of
each neighbour link) -> hello -> the node loop (``transport/node.py``) until the run ends: tick
k's inputs in (the world's inbox and the neighbours' data of the tick the inbox's link states
let through), then one out for tick k back to the world (u_i(k) and its data of tick k+1) and
the same data to its neighbours on its own key.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable, Sequence

from formation.agent.core import AgentCore
from formation.contract.accept import KEY, Conflict, Gate, accept
from formation.contract.errors import UserError
from formation.contract.keys import Keys, rel_agent_out, relative_key
from formation.contract.messages.control import Bye, Event
from formation.contract.messages.lockstep import (
    Inbox,
    NbrData,
    decode_inbox,
    decode_nbr,
    encode_conflict,
    encode_hello,
    encode_nbr,
    encode_out,
    encode_stall,
)
from formation.contract.messages.wire import MessageError
from formation.contract.radio import LINKS_NETWORK, UP
from formation.transport.events import JoinTimeout
from formation.transport.node import DeadlinePassed, NodeLoop, PeerLeft
from formation.transport.runtime import (
    DropCounter,
    NodeContext,
    add_node_args,
    node_main,
    node_session,
)
from formation.transport.session import declare_publisher, declare_token

PROG = "formation agent"
NEIGHBOUR_SHARE = (
    0.75  # of the join deadline, for the neighbours' tokens (wait_for_world_and_neighbours)
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="One follower of a formation run.")
    p.add_argument("--id", type=int, required=True, dest="fid", help="the follower id (1-based)")
    p.add_argument(
        "--idle-timeout",
        type=float,
        default=30.0,
        metavar="S",
        help="give up when the world sends nothing for this long (default 30 s)",
    )
    p.add_argument(
        "--rejoin",
        action="store_true",
        help="join a run already under way (after a crash): fresh estimator, the world's tick",
    )
    p.add_argument(
        "--wait-recorder",
        action="store_true",  # recording
        help="publish nothing before the recorder's token is seen (a recorded run)",
    )
    add_node_args(p)
    return p


class AgentNode:
    """The follower's message handling around an AgentCore; no Zenoh inside (testable).

    A message only delivers an input of tick k: the world's inbox, or a neighbour's data. The
    node steps when it holds everything tick k needs (:meth:`ready`): the inbox, and the data of
    every neighbour whose link the inbox says is up (of tick k - n over a link delayed by n).
    With network links (``link_timeout_s``) data still missing that long after the inbox counts
    as lost (cause ``network``, named in the out); with emulated links there is no such timeout,
    and after ``stall_after_s`` the node tells the world which path failed (a ``stall``).

    A neighbour whose token vanishes while the node waits for its data (its process died in the
    middle of its first tick, before it sent it) is not waited for: its data counts as lost, and
    the out says so (``gone``).

    ``publish`` sends to the world, ``publish_nbr`` to the neighbours; ``schedule(delay)`` arms
    the node's one timer (None: disarm), which calls :meth:`on_timer`; ``sees(j)`` says whether
    neighbour j's token is in view (its subscription to this follower's data has reached here);
    ``alive_keys`` maps each neighbour's liveliness key to its id.

    Every inbox and every neighbour's datum passes :func:`contract.accept.accept` first, with
    the key it came on (``keys``: the run's; None: a run id of its own, for a caller without
    Zenoh): the inbox of exactly the tick to compute, a neighbour's data of that tick or the next
    (or, over a delayed link, up to ``max_delay`` ticks before, and one tick more: a datum whose
    link was down may come after its tick). Two different messages for one (sender, tick) are a
    conflict: with emulated links the node tells the world, which stops the run, and steps no
    further; with network links it is counted and listed in its bye (``conflicts``).
    """

    def __init__(
        self,
        core: AgentCore,
        publish: Callable[[bytes], None],
        publish_nbr: Callable[[bytes], None] | None = None,
        link_timeout_s: float | None = None,
        stall_after_s: float = 1.0,
        schedule: Callable[[float | None], None] | None = None,
        sees: Callable[[int], bool] | None = None,
        keys: Keys | None = None,
    ) -> None:
        self.core = core
        self.publish = publish
        self.publish_nbr = publish_nbr if publish_nbr is not None else (lambda payload: None)
        self.link_timeout_s = link_timeout_s
        self.stall_after_s = stall_after_s
        self.schedule = schedule if schedule is not None else (lambda delay: None)
        self.sees = sees if sees is not None else (lambda j: True)
        self.neighbours = core.radio.neighbours
        self.drops = DropCounter()
        self.seq = 0
        self.nbr_seq = 0
        self.done = False
        self.lost_at: int | None = None
        self.started = False  # has an inbox of the run arrived yet?
        self.inbox: Inbox | None = None  # the world's message of the tick to compute
        self.timed_out = False  # network links: the wait for this tick's neighbour data ran out
        self.stalled = False  # emulated links: the world was told a path failed
        self.held: list[
            tuple[bytes, tuple[int, ...]]
        ] = []  # data held until these neighbours are in view
        self.resend: dict[
            int, int
        ] = {}  # neighbour -> tick: it rejoined; send it that tick's data again
        self.alive_keys: dict[str, int] = {}  # a neighbour's liveliness key -> its id
        self.gone: set[int] = set()  # neighbours whose token vanished (and did not come back)
        self.inbox_at = 0.0  # time.monotonic() when the current inbox came
        self.lateness: dict[int, list[float]] = {}  # j -> [count, max s, sum s] after the inbox
        self.keys = keys if keys is not None else Keys("local")
        self.conflicts: list[tuple[str, int]] = []  # (relative key, tick) of every conflict
        self._gates(core)

    def _gates(self, core: AgentCore) -> None:
        """The accept gates of its inputs (``contract/accept.py``): the inbox, each neighbour."""
        keys, fid, dim, drop = self.keys, core.fid, core.dim, self.drops.drop
        self.inbox_key = keys.world_to(fid)
        links = len(self.neighbours)
        self.inbox_gate: Gate[Inbox] = Gate(
            {self.inbox_key: "world"},
            lambda payload: _inbox_of(decode_inbox(payload, dim), links),
            lambda box, _payload: (None, box.k, _inbox_content(box), False),
            drop,
            on_conflict=self.on_conflict,
        )
        radio = core.radio
        behind = radio.max_delay + 1  # a datum whose link was down may come after its tick
        self.nbr_keys = {j: keys.agent_nbr(j) for j in self.neighbours}
        self.nbr_gates: dict[int, Gate[NbrData]] = {
            j: Gate(
                {key: j},
                lambda payload: decode_nbr(payload, dim),
                lambda m, _payload: (m.src, m.k, (m.p, m.v, m.p0hat, m.v0hat), m.again),
                drop,
                behind=behind,
                ahead=1,
                memory=behind + 32,
                old=radio.too_old,
                on_conflict=self.on_conflict,
            )
            for j, key in self.nbr_keys.items()
        }

    def on_conflict(self, conflict: Conflict) -> None:
        """Two different messages for one (sender, tick) came in (``contract/accept.py``)."""
        rel = relative_key(self.keys, conflict.key) or conflict.key
        self.conflicts.append((rel, conflict.tick))
        if self.link_timeout_s is not None or self.stalled:
            return  # network links: counted, and listed in the bye (the row flags it)
        # emulated links: a deterministic run cannot go on; the world stops it naming both
        c = self.core
        tick = -1 if c.tick is None else c.tick
        self.stalled = True
        self.publish(
            encode_conflict(tick, self._next(), c.fid, c.p0hat, c.v0hat, rel, conflict.tick)
        )

    def hello(self) -> None:
        c = self.core
        tick = -1 if c.tick is None else c.tick
        self.publish(encode_hello(tick, self._next(), c.fid, c.p0hat, c.v0hat, os.getpid()))

    def _next(self) -> int:
        self.seq += 1
        return self.seq - 1

    def on_inbox(self, payload: bytes, key: str | None = None) -> None:
        """The world's inbox, on ``key`` (None: the expected one)."""
        inbox = accept(
            self.inbox_gate, self.inbox_key if key is None else key, payload, self.core.tick
        )
        if inbox is None:
            return
        self.started = True
        self.inbox_at = time.monotonic()
        for j in inbox.rejoined:
            # j rejoins at this tick: a new process, which needs our data of the tick (it went
            # out before j was back); sent again once its token is in view
            self.gone.discard(j)
            self.resend[j] = inbox.k
        if inbox.rejoined:
            self.on_liveliness("", True)
        first = self.core.first_report(inbox)
        if first is not None:  # tick 0, a rejoin: no out of the tick before carried it
            self.send_nbr(first, inbox)
        self.inbox = inbox
        self.timed_out = False
        if self.core.radio.missing(inbox):
            self.schedule(
                self.link_timeout_s if self.link_timeout_s is not None else self.stall_after_s
            )
        self.step_if_ready()

    def on_nbr(self, key_id: int | None, payload: bytes, key: str | None = None) -> None:
        """Neighbour ``key_id``'s data (the neighbour whose subscription it came through), on
        ``key`` (None: that neighbour's key)."""
        gate = self.nbr_gates.get(key_id) if key_id is not None else None
        if key_id is None or gate is None:
            self.drops.drop(KEY)  # no subscription of this node's takes it
            return
        msg = accept(gate, self.nbr_keys[key_id] if key is None else key, payload, self.core.tick)
        if msg is None:
            return
        cause = self.core.radio.receive(key_id, msg, self.core.tick)
        if cause is not None:
            self.drops.drop(cause)
            return
        inbox = self.inbox
        if inbox is not None and msg.k == inbox.k and key_id is not None:
            # after the inbox of its tick: how late (docs/results.md, CPU saturation)
            late = time.monotonic() - self.inbox_at
            cell = self.lateness.setdefault(key_id, [0, 0.0, 0.0])
            cell[0] += 1
            cell[1] = max(cell[1], late)
            cell[2] += late
        self.step_if_ready()

    def lateness_ms(self) -> dict[str, list[float]]:
        """Per neighbour: how many of its data came after the inbox of their tick, and how late
        they were then at most and on average (ms): for the bye."""
        return {
            str(j): [n, round(most * 1e3, 3), round(total / n * 1e3, 3)]
            for j, (n, most, total) in sorted(self.lateness.items())
        }

    def awaited(self) -> int:
        """What the next step waits for: 0 for the world's inbox, j for neighbour j's data
        (the loop blocks on that input: ``NodeLoop.expect``)."""
        inbox = self.inbox
        if inbox is None or self.stalled or self.timed_out:
            return 0
        missing = self.waiting_for(inbox)
        return missing[0] if missing else 0

    def waiting_for(self, inbox: Inbox) -> list[int]:
        """The neighbours whose data of this tick the law still waits for."""
        missing = self.core.radio.missing(inbox)
        gone = self.gone
        return [j for j in missing if j not in gone] if gone else missing

    def ready(self) -> bool:
        """Whether every input of the tick is in: the inbox, and the data of every neighbour its
        link states let through (or, with network links, the wait for them has run out)."""
        inbox = self.inbox
        return (
            inbox is not None
            and not self.stalled
            and (self.timed_out or not self.waiting_for(inbox))
        )

    def on_timer(self) -> None:
        """The wait for this tick's neighbour data ran out."""
        inbox = self.inbox
        if inbox is None or self.stalled:
            return
        missing = self.waiting_for(inbox)
        if not missing:
            return
        if self.link_timeout_s is not None:
            self.timed_out = True
            self.step_if_ready()
            return
        c = self.core
        self.stalled = True
        self.publish(
            encode_stall(
                inbox.k, self._next(), c.fid, c.p0hat, c.v0hat, missing, self.stall_after_s
            )
        )

    def step_if_ready(self) -> None:
        """Compute the tick and publish its out (to the world) and this follower's data of the
        next tick (to its neighbours), once every input of the tick is in."""
        if not self.ready():
            return
        inbox, self.inbox = self.inbox, None
        assert inbox is not None
        self.schedule(None)
        c = self.core
        missing = c.radio.missing(inbox)
        if self.link_timeout_s is not None:
            # network links: a neighbour whose token is gone may be dead or its link closed (a cut
            # that outlasted the lease): this follower cannot tell, so it is a network drop too
            gone: tuple[int, ...] = ()
            unheard = tuple(j for j in missing if self.timed_out or j in self.gone)
        else:
            gone = tuple(j for j in missing if j in self.gone)
            unheard = ()
        ans = c.answer(inbox, unheard, gone)
        out, data = ans.out, ans.data
        # the neighbours' data first: once the world holds this out it may freeze this process
        # (a fault due at the next tick), and the neighbours need this data at that tick
        self.send_nbr(data, inbox)
        self.publish(
            encode_out(
                inbox.k,
                self._next(),
                c.fid,
                out.u,
                out.p0hat_next,
                out.v0hat_next,
                data.p,
                data.v,
                unheard,
                gone,
            )
        )

    def send_nbr(self, data: NbrData, inbox: Inbox, again: bool = False) -> None:
        """Send this follower's data to its neighbours; held until every neighbour whose link is up
        is in view or gone (after a rejoin, its or theirs, a subscription may not have reached
        here yet: docs/architecture.md, Zenoh pitfall 1)."""
        payload = encode_nbr(
            data.k, self.nbr_seq, data.src, data.p, data.v, data.p0hat, data.v0hat, again
        )
        self.nbr_seq += 1
        up = tuple(j for j, code in zip(self.neighbours, inbox.links, strict=False) if code == UP)
        if self.held or not self._in_view(up):
            self.held.append((payload, up))
            return
        self.publish_nbr(payload)

    def _in_view(self, ids: Sequence[int]) -> bool:
        return all(self.sees(j) or j in self.gone for j in ids)

    def on_liveliness(self, key: str, alive: bool) -> None:
        """A token came or went: send what was held for a neighbour now in view; a neighbour
        whose token vanished is waited for no more (:meth:`ready`)."""
        who = self.alive_keys.get(key)
        if who is not None:
            if alive:
                self.gone.discard(who)
            else:
                self.gone.add(who)
        while self.held and self._in_view(self.held[0][1]):
            self.publish_nbr(self.held.pop(0)[0])
        for j, k in list(self.resend.items()):
            data = self.core.reports.get(k)
            if data is None:
                del self.resend[j]
            elif self.sees(j):
                del self.resend[j]
                self.publish_nbr(
                    encode_nbr(
                        data.k,
                        self.nbr_seq,
                        data.src,
                        data.p,
                        data.v,
                        data.p0hat,
                        data.v0hat,
                        again=True,
                    )
                )
                self.nbr_seq += 1
        if who is not None and not alive:
            self.step_if_ready()  # a neighbour it waited for is gone

    def on_event(self, payload: bytes, key: str | None = None) -> None:
        if key is not None and key != self.keys.events:
            self.drops.drop(KEY)  # a put on a key expression that only matches the events'
            return
        try:
            event = Event.decode(payload)
        except MessageError as exc:
            self.drops.drop(exc.cause)
            return
        if event.name in ("end", "abort"):
            self.done = True
            if event.name == "abort":  # its log says why it ends (docs/faults.md)
                print(f"{PROG} {self.core.fid}: {abort_reason(event)}", file=sys.stderr, flush=True)
        elif event.name == "lost" and event.follower == self.core.fid:
            # The world gave up on us (we were frozen past the deadline): leave; a restart
            # brings a fresh process.
            self.done = True
            self.lost_at = event.k


def abort_reason(event: Event) -> str:
    """'the world stopped the run at tick 12: the orchestrator left at tick 12 (its process is
    gone)': the event's cause, else what it names."""
    if event.role is not None:
        why = f"the {event.role} left"
    elif event.receiver is not None:
        senders = ", ".join(map(str, event.senders or ()))
        why = f"follower {event.receiver} got no data from {senders}"
    elif event.follower is not None:
        why = f"follower {event.follower} lost"
    else:
        why = "abort"
    return f"the world stopped the run at tick {event.k}: {event.cause or why}"


def run_follower(args: argparse.Namespace) -> int:
    """Join the run as follower ``--id``, answer every tick until the run ends, say bye."""
    with node_session(args, "agent") as ctx:
        keys, loop, scenario = ctx.keys, ctx.loop, ctx.scenario
        if not 1 <= args.fid <= scenario.n:
            raise UserError(f"--id {args.fid}: the scenario has followers 1..{scenario.n}")
        fid = args.fid
        neighbours = scenario.topology.neighbours(fid)
        inbox_tag, event_tag, nbr_tags = subscribe_inputs(loop, keys, fid, neighbours)
        pub = declare_publisher(ctx.session, keys.agent_out(fid))
        # its own publisher; with network links DROP (a link that does not drain drops the data,
        # a network drop at the receiver, and never holds the out to the world back), with
        # emulated links BLOCK: a datum dropped on the way would stall a deterministic run. Not
        # express: batched as Zenoh does by default, 10 % more ticks/s at N = 5 (docs/benchmarks.md)
        nbr_pub = declare_publisher(
            ctx.session, keys.agent_nbr(fid), drop=scenario.run.links == LINKS_NETWORK
        )
        bye_pub = declare_publisher(ctx.session, keys.bye("agent", fid))
        token = declare_token(ctx.session, keys.alive("agent", fid))
        wait_for_world_and_neighbours(ctx, fid, neighbours, rejoin=args.rejoin)
        run = scenario.run
        timer = loop.timer(lambda: node.on_timer())
        alive_of = {j: keys.alive("agent", j) for j in neighbours}
        node = AgentNode(
            AgentCore(scenario, fid, start_tick=None if args.rejoin else 0),
            pub.put,
            nbr_pub.put,
            run.link_timeout_ms / 1000.0 if run.links == LINKS_NETWORK else None,
            run.loss_deadline_s / 2.0,
            lambda delay: timer.disarm() if delay is None else timer.arm(delay),
            lambda j: alive_of[j] in loop.present,
            keys,
        )
        node.alive_keys = {key: j for j, key in alive_of.items()}
        loop.on(inbox_tag, lambda key, payload: node.on_inbox(payload, key))
        loop.on(event_tag, lambda key, payload: node.on_event(payload, key))
        for j, tag in zip(
            neighbours, nbr_tags, strict=False
        ):  # one subscription per neighbour key: its id is the tag's
            loop.on(tag, _nbr_handler(node, j))
        loop.on_liveliness = node.on_liveliness
        tag_of = dict(zip(neighbours, nbr_tags, strict=True))
        loop.expect(lambda: tag_of.get(node.awaited(), inbox_tag))
        node.hello()
        if (
            not args.die_with_parent
        ):  # started by hand: say that it is in (formation run's children log nothing)
            print(
                f"{PROG} {fid}: joined run {keys.run_id} ({scenario.name}, {scenario.n} "
                "followers); the run starts when every process has joined",
                flush=True,
            )
        code = follow_world(node, loop, keys, args.idle_timeout, args.join_timeout)
        if node.lost_at is not None:
            print(
                f"{PROG} {fid}: the world declared this follower lost at tick {node.lost_at}; "
                "exiting",
                file=sys.stderr,
                flush=True,
            )
        tick = -1 if node.core.tick is None else node.core.tick
        sent_out = node.seq  # recording: messages published on agent/<i>/out (hello + outs)
        radio = node.core.radio
        bye_pub.put(
            Bye(
                tick,
                node._next(),
                fid,
                {
                    "dropped": node.drops.as_dict(),
                    "sent": node.seq + 1,
                    "sent_by_key": {rel_agent_out(fid): sent_out},
                    "nbr_sent": node.nbr_seq,
                    "unheard": dict(sorted(radio.unheard.items())),
                    "network_from": {str(j): n for j, n in sorted(radio.network_from.items())},
                    "late_ms": node.lateness_ms(),
                    "conflicts": [list(c) for c in node.conflicts],
                },
            ).encode()
        )
        del token
    return code


def _inbox_of(inbox: Inbox, links: int) -> Inbox:
    """An inbox with one link state per graph neighbour, or it is not this follower's."""
    if len(inbox.links) != links:
        raise MessageError("malformed", f"{len(inbox.links)} link states, expected {links}")
    return inbox


def _inbox_content(box: Inbox) -> tuple[object, ...]:
    """What two inboxes of one tick must share to be the same (all but the message number)."""
    return (
        box.p,
        box.v,
        box.ca_rows,
        box.leader,
        box.links,
        box.delayed,
        box.true_p,
        box.true_v,
        box.noise_p,
        box.noise_v,
        box.rejoined,
    )


def _nbr_handler(node: AgentNode, j: int) -> Callable[[str, bytes], None]:
    """The handler of neighbour j's data (one closure per neighbour: j is bound here)."""
    return lambda key, payload: node.on_nbr(j, payload, key)


def subscribe_inputs(
    loop: NodeLoop, keys: Keys, fid: int, neighbours: Sequence[int]
) -> tuple[str, str, list[str]]:
    """A follower's subscriptions (before its token): its inbox from the world, the run's
    events, and the data of each of its graph neighbours on that neighbour's own key, no other
    follower's. Returns their tags (inbox, events, one per neighbour)."""
    inbox_tag = loop.subscribe(keys.world_to(fid), hot=True)
    event_tag = loop.subscribe(keys.events)
    return inbox_tag, event_tag, [loop.subscribe(keys.agent_nbr(j), hot=True) for j in neighbours]


def wait_for_world_and_neighbours(
    ctx: NodeContext, fid: int, neighbours: Sequence[int], rejoin: bool
) -> None:
    """The join handshake: the world's token, and (at the start of the run) every graph
    neighbour's, whose subscriptions to this follower's data have then reached here and whose
    data this follower's subscriptions reach (docs/architecture.md, Zenoh pitfall 1). A
    neighbour not in view by the join deadline: exit 3 naming both followers. A rejoining
    follower waits for the world only: a lost neighbour never comes; its data is held until each
    neighbour whose link is up is in view (:meth:`AgentNode.send_nbr`)."""
    keys = ctx.keys
    ctx.wait_for_peers(["world"], f"agent {fid}: waiting for the world")
    if rejoin or not neighbours:
        return
    wanted = {keys.alive("agent", j): j for j in neighbours}

    def unseen() -> None:
        missing = sorted(j for key, j in wanted.items() if key not in ctx.loop.present)
        pairs = ", ".join(f"followers {fid} and {j}" for j in missing)
        raise JoinTimeout(
            f"agent {fid}: {pairs} cannot hear each other: no token of "
            f"neighbour{'s' if len(missing) > 1 else ''} {', '.join(map(str, missing))} in view "
            f"after {NEIGHBOUR_SHARE * ctx.args.join_timeout:g} s (its link to follower {fid} is "
            "not up: a --connect, --zenoh-config or router that does not link or route "
            f"neighbours; endpoints of this follower: {ctx.opts.endpoints()}; docs/multi-host.md)"
        )

    # three quarters of the join deadline: this line, which names the link, comes before the
    # world's "not joined" (which can only name who did not say hello)
    ctx.loop.run_until(
        lambda: set(wanted) <= ctx.loop.present,
        NEIGHBOUR_SHARE * ctx.args.join_timeout,
        f"agent {fid}: waiting for its neighbours",
        on_timeout=unseen,
    )


def follow_world(
    node: AgentNode, loop: NodeLoop, keys: Keys, idle_timeout: float, join_timeout: float = 0.0
) -> int:
    """Until the run ends: 0; 3 when the world sends nothing for ``idle_timeout`` (the first
    inbox may take the others' join on top: the world starts tick 0 only when the last follower
    has joined); 1 when the world or the orchestrator leaves."""
    fid = node.core.fid
    loop.watch_present({keys.alive("world"): "world", keys.alive("orchestrator"): "orchestrator"})

    def waiting_for() -> str:
        return f"tick {node.core.tick} from the world"

    try:
        loop.run_until(
            lambda: node.started or node.done, idle_timeout + join_timeout, waiting_for, idle=True
        )
        loop.run_until(lambda: node.done, idle_timeout, waiting_for, idle=True)
    except DeadlinePassed as exc:
        print(f"{PROG} {fid}: {exc}; giving up", flush=True, file=sys.stderr)
        return 3
    except PeerLeft as exc:
        print(
            f"{PROG} {fid}: the {exc.role} left at tick {node.core.tick}; exiting",
            flush=True,
            file=sys.stderr,
        )
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return node_main(PROG, argv, build_parser, run_follower)
