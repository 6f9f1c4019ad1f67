"""The nodes' message handling, driven through a fake transport (no Zenoh, no processes).

``AgentNode``, ``LeaderNode`` and ``WorldNode`` take a publish/send callable; here it appends to
a list, and the tests feed the nodes encoded messages from ``contract/messages/`` and check
what they publish and what they drop (by cause). The last tests wire the three nodes together by
in-memory queues into the world's one tick sequence (``world/tick.py``, which the world process
runs over Zenoh) and compare it with the in-process reference bit for bit, including with the
outs arriving in a shuffled order.
"""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest

from formation.agent.core import AgentCore
from formation.agent.process import AgentNode
from formation.contract.messages.control import Bye, Event
from formation.contract.messages.lockstep import (
    CLOCK_EVERY,
    HELLO,
    INBOX,
    LEADER_AHEAD,
    OUT,
    STALL,
    Clock,
    Inbox,
    decode_inbox,
    decode_leader,
    decode_nbr,
    decode_out,
    encode_hello,
    encode_inbox,
    encode_leader,
    encode_nbr,
    encode_out,
    heard_inbox,
)
from formation.contract.messages.wire import SCHEMA_VERSION, MessageError, pack
from formation.contract.scenario import Scenario, load_scenario
from formation.leader.core import LeaderCore
from formation.leader.process import LeaderNode
from formation.simulation.reference import simulate_reference
from formation.world.core import WorldCore
from formation.world.node import Conflicting, WorldNode
from formation.world.tick import close_tick, open_tick, run_ticks
from tests.helpers import assert_same_trajectory

pytestmark = pytest.mark.fast


@pytest.fixture(scope="module")
def ex1() -> Scenario:
    return load_scenario("paper-example-1", ["run.T=1"])


def _inboxes(scenario: Scenario) -> list[Inbox]:
    """Every follower's inbox from the world at tick 0."""
    lead = LeaderCore(scenario)
    return [box for box in WorldCore(scenario).inboxes(lead.p0, lead.v0) if box is not None]


def _inbox_payload(scenario: Scenario, fid: int, k: int | None = None, **changes: Any) -> bytes:
    """The inbox the world sends follower ``fid`` at tick 0 (``k`` and fields overridable)."""
    box = _inboxes(scenario)[fid - 1]
    if k is not None:
        box.k = k
    payload = encode_inbox(box)
    if changes:
        obj = msgpack.unpackb(payload, raw=False)
        obj.update(changes)
        payload = pack(obj)
    return payload


def _with(payload: bytes, **changes: Any) -> bytes:
    obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    obj.update(changes)
    return pack(obj)


# --------------------------------------------------------------------------------------------
# AgentNode
# --------------------------------------------------------------------------------------------


def _agent(
    scenario: Scenario, fid: int = 1, nbr: list[bytes] | None = None
) -> tuple[AgentNode, list[bytes]]:
    sent: list[bytes] = []
    return AgentNode(
        AgentCore(scenario, fid), sent.append, None if nbr is None else nbr.append
    ), sent


def _nbr_payloads(scenario: Scenario, fid: int) -> list[tuple[int, bytes]]:
    """(j, payload): the tick-0 data of each graph neighbour j of ``fid``, as j sends it."""
    boxes = _inboxes(scenario)
    out = []
    for j in scenario.topology.neighbours(fid):
        d = AgentCore(scenario, j).first_report(boxes[j - 1])
        assert d is not None
        out.append((j, encode_nbr(d.k, 0, j, d.p, d.v, d.p0hat, d.v0hat)))
    return out


def _fed(node: AgentNode, scenario: Scenario, fid: int) -> None:
    """Give the node its neighbours' data of tick 0."""
    for j, payload in _nbr_payloads(scenario, fid):
        node.on_nbr(j, payload)


def test_agent_hello_carries_its_initial_estimates(ex1: Scenario) -> None:
    node, sent = _agent(ex1, 3)
    node.hello()
    assert len(sent) == 1
    out = decode_out(sent[0], ex1.dim)
    assert (out.type, out.k, out.seq, out.src, out.u) == (HELLO, 0, 0, 3, None)
    assert out.p0hat == [0.0, 0.0] and out.v0hat == [0.0, 0.0]


def test_agent_answers_an_inbox_with_the_cores_output(ex1: Scenario) -> None:
    nbr: list[bytes] = []
    node, sent = _agent(ex1, 1, nbr)
    payload = _inbox_payload(ex1, 1)
    node.on_inbox(payload)
    # its tick-0 data went to its neighbours at once; it waits for theirs (links 1-2, 1-3 up)
    assert sent == [] and len(nbr) == 1 and node.core.tick == 0
    first = decode_nbr(nbr[0], ex1.dim)
    box = decode_inbox(payload, ex1.dim)
    assert (first.k, first.src, first.p, first.v, first.p0hat) == (0, 1, box.p, box.v, [0.0, 0.0])
    _fed(node, ex1, 1)
    assert node.drops.total == 0 and len(sent) == 1 and len(nbr) == 2
    out = decode_out(sent[0], ex1.dim)
    rows = [
        [
            float(j),
            *decode_nbr(b, ex1.dim).p,
            *decode_nbr(b, ex1.dim).v,
            0.0,
            0.0,
            0.0,
            0.0,
        ]
        for j, b in _nbr_payloads(ex1, 1)
    ]
    expected = AgentCore(ex1, 1).step(dataclasses.replace(box, nbrs=rows))
    assert (out.type, out.k, out.src) == (OUT, 0, 1)
    assert _bits(out.u) == _bits(expected.u)
    assert _bits(out.p0hat) == _bits(expected.p0hat_next)
    assert _bits(out.v0hat) == _bits(expected.v0hat_next)
    # its data of tick 1: its own Euler step from its sensed state, the estimates of tick 1
    data = decode_nbr(nbr[1], ex1.dim)
    assert data.k == 1 and _bits(data.p) == _bits(np.array(box.p) + ex1.run.dt * np.array(box.v))
    assert _bits(data.v) == _bits(np.array(box.v) + ex1.run.dt * np.array(out.u))
    assert (data.p, data.v, data.p0hat, data.v0hat) == (out.p, out.v, out.p0hat, out.v0hat)
    assert node.core.tick == 1


@pytest.mark.parametrize(
    ("payload_of", "cause"),
    [
        (lambda sc: b"\xc1 not msgpack at all", "undecodable"),
        (lambda sc: b"", "undecodable"),
        (lambda sc: pack([1, 2, 3]), "malformed"),
        (lambda sc: _inbox_payload(sc, 1, ver=SCHEMA_VERSION + 1), "version"),
        (lambda sc: _inbox_payload(sc, 1, ver=None), "version"),
        (lambda sc: _inbox_payload(sc, 1, type=OUT), "malformed"),
        (lambda sc: _inbox_payload(sc, 1, k="0"), "malformed"),
        (lambda sc: _inbox_payload(sc, 1, p=[1.0]), "malformed"),
        (lambda sc: _inbox_payload(sc, 1, v=[float("nan"), 0.0]), "nonfinite"),
        (lambda sc: _inbox_payload(sc, 1, ca=[[2.0, 1.0]]), "malformed"),
        (lambda sc: _inbox_payload(sc, 1, ln=[0]), "malformed"),  # one link state per neighbour
        (lambda sc: _inbox_payload(sc, 1, ln=[0, 7]), "malformed"),
        (lambda sc: _inbox_payload(sc, 1, tp=[0.0, 0.0]), "malformed"),  # tp without tv
        (lambda sc: _inbox_payload(sc, 1, ca="rows"), "malformed"),
        (lambda sc: _inbox_payload(sc, 1, ld=[1.0, 2.0, 3.0]), "malformed"),
        (lambda sc: _inbox_payload(sc, 1, k=5), "early"),
        (lambda sc: _inbox_payload(sc, 1, k=-1), "stale"),
    ],
    ids=[
        "garbage",
        "empty",
        "not-a-map",
        "newer-version",
        "no-version",
        "wrong-type",
        "tick-not-int",
        "short-vector",
        "nan",
        "ragged-rows",
        "too-few-links",
        "bad-link-code",
        "true-state-half",
        "rows-not-list",
        "leader-width",
        "future-tick",
        "past-tick",
    ],
)
def test_agent_drops_and_counts_a_bad_inbox(ex1: Scenario, payload_of: Any, cause: str) -> None:
    node, sent = _agent(ex1, 1)
    node.on_inbox(payload_of(ex1))
    assert sent == []
    assert node.drops.as_dict() == {cause: 1}
    assert node.core.tick == 0
    # It still computes the next good inbox, exactly as if nothing had come before.
    node.on_inbox(_inbox_payload(ex1, 1))
    _fed(node, ex1, 1)
    assert len(sent) == 1 and node.core.tick == 1


def test_agent_drops_a_repeated_inbox_as_a_duplicate(ex1: Scenario) -> None:
    node, sent = _agent(ex1, 2)
    payload = _inbox_payload(ex1, 2)
    node.on_inbox(payload)
    _fed(node, ex1, 2)
    node.on_inbox(payload)
    assert len(sent) == 1 and node.drops.as_dict() == {"duplicate": 1}


@pytest.mark.parametrize("name", ["end", "abort"])
def test_agent_ends_on_the_end_or_abort_event_and_drops_a_bad_one(ex1: Scenario, name: str) -> None:
    node, _ = _agent(ex1, 1)
    node.on_event(b"\x00garbage")
    node.on_event(_with(Event(0, 0, name).encode(), ver=99))
    node.on_event(_with(Event(0, 0, name).encode(), event=3))
    assert not node.done
    assert node.drops.as_dict() == {"malformed": 1, "undecodable": 1, "version": 1}
    node.on_event(Event(3, 1, "join", followers=(1, 2)).encode())
    assert not node.done
    node.on_event(Event(3, 2, name).encode())
    assert node.done and node.lost_at is None


def test_agent_leaves_when_the_world_declares_it_lost_and_only_then(ex1: Scenario) -> None:
    node, _ = _agent(ex1, 2)
    node.on_event(Event(7, 0, "lost", follower=3, cause="x").encode())
    assert not node.done
    node.on_event(Event(8, 1, "lost", follower=2, cause="x").encode())
    assert node.done and node.lost_at == 8


# --------------------------------------------------------------------------------------------
# AgentNode and its neighbours: the subscriptions, the radio at the receiver
# --------------------------------------------------------------------------------------------


class FakeQueue:
    """A node loop's queue that records what is subscribed to (no Zenoh)."""

    def __init__(self) -> None:
        self.subscribed: list[str] = []

    def subscribe(self, session: object, key_expr: str, tag: str, hot: bool = False) -> object:
        self.subscribed.append(key_expr)
        return self

    def undeclare(self) -> None:
        pass


@pytest.mark.parametrize("name", ["paper-example-1", "paper-example-2", "ring-20", "sphere-50-3d"])
def test_a_follower_subscribes_to_exactly_its_neighbours_keys(name: str) -> None:
    """Through a fake transport: follower i's subscriptions are its inbox, the events, and one per
    graph neighbour j on j's own key; no other follower's key, no wildcard."""
    from formation.agent.process import subscribe_inputs
    from formation.contract.keys import Keys
    from formation.transport.node import NodeLoop

    sc = load_scenario(name)
    keys = Keys("unit")
    for i in sc.ids:
        q = FakeQueue()
        loop = NodeLoop(session=object(), events=q)  # type: ignore[arg-type]
        subscribe_inputs(loop, keys, i, sc.topology.neighbours(i))
        agent_keys = {k for k in q.subscribed if "/agent/" in k}
        assert agent_keys == {keys.agent_nbr(j) for j in sc.topology.neighbours(i)}, (
            i,
            q.subscribed,
        )
        assert set(q.subscribed) - agent_keys == {keys.world_to(i), keys.events}
        assert not any("*" in k for k in q.subscribed), q.subscribed
        assert len(q.subscribed) == len(set(q.subscribed)) == 2 + len(sc.topology.neighbours(i))


def _nbr(sc: Scenario, j: int, k: int, p: float, src: int | None = None) -> bytes:
    z = [0.0] * sc.dim
    return encode_nbr(k, 0, j if src is None else src, [p] * sc.dim, z, z, z)


def _node(
    sc: Scenario, fid: int, link_timeout_s: float | None = None
) -> tuple[AgentNode, list[bytes], list[bytes], list[float | None]]:
    sent: list[bytes] = []
    nbr: list[bytes] = []
    timer: list[float | None] = []
    node = AgentNode(
        AgentCore(sc, fid), sent.append, nbr.append, link_timeout_s, 0.75, timer.append
    )
    return node, sent, nbr, timer


def test_data_on_a_neighbours_key_from_another_sender_never_reaches_the_law(ex1: Scenario) -> None:
    """Follower 1 (neighbours 2, 3): a datum on 2's key whose src is 3 (or 5, no neighbour), and one
    on the key of 4 (no neighbour), are dropped as 'sender'; the law takes only the true ones."""
    node, sent, _, _ = _node(ex1, 1)
    node.on_inbox(_inbox_payload(ex1, 1))
    node.on_nbr(2, _nbr(ex1, 2, 0, 1e6, src=3))
    node.on_nbr(2, _nbr(ex1, 2, 0, 1e6, src=5))
    node.on_nbr(4, _nbr(ex1, 4, 0, 1e6))
    node.on_nbr(None, _nbr(ex1, 2, 0, 1e6))  # a key that is not agent/<j>/nbr
    assert node.drops.as_dict() == {"key": 2, "sender": 2} and sent == []
    node.on_nbr(2, _nbr(ex1, 2, 2, 1e6))  # beyond the next tick
    assert node.drops.as_dict() == {"key": 2, "sender": 2, "early": 1}
    _fed(node, ex1, 1)
    node.drops.by_cause.clear()
    clean, clean_sent = _agent(ex1, 1)
    clean.on_inbox(_inbox_payload(ex1, 1))
    _fed(clean, ex1, 1)
    assert sent == clean_sent and len(sent) == 1  # the same out, to the bit
    assert node.core.radio.unheard == {}


def test_the_radio_applies_the_inboxs_link_states(ex1: Scenario) -> None:
    """A link the inbox says is down: the neighbour's datum (which came) never reaches the law,
    counted by cause; a delayed link: the datum of tick k - n; the node waits for nothing else."""
    node, sent, _, timer = _node(ex1, 1)
    core = node.core
    core.radio.max_delay = 1  # (as a scenario with a delay fault of one tick)
    payload = _inbox_payload(ex1, 1, ln=[2, 0])  # 1-2 down (injected), 1-3 up
    node.on_nbr(2, _nbr(ex1, 2, 0, 7.0))
    node.on_inbox(payload)
    assert timer == [0.75] and sent == []  # waits for 3 only, with the stall deadline armed
    node.on_nbr(3, _nbr(ex1, 3, 0, 9.0))
    assert len(sent) == 1 and timer[-1] is None
    assert core.radio.unheard == {"fault": 1}
    # tick 1: link 1-3 delayed by one tick: the law takes 3's datum of tick 0 (kept), not of tick 1
    node.on_nbr(2, _nbr(ex1, 2, 1, 5.0))
    node.on_nbr(3, _nbr(ex1, 3, 1, 123.0))
    box = decode_inbox(_inbox_payload(ex1, 1, k=1, ln=[0, 0], dl=[[3, 1]]), ex1.dim)
    heard = core.radio.deliver(box)
    assert [r[:3] for r in heard.nbrs] == [[2.0, 5.0, 5.0], [3.0, 9.0, 9.0]] and heard.delayed == (
        (3, 1),
    )


def test_network_links_a_missing_datum_times_out_as_a_network_drop(ex1: Scenario) -> None:
    node, sent, _, timer = _node(ex1, 1, link_timeout_s=0.05)
    node.on_inbox(_inbox_payload(ex1, 1))
    node.on_nbr(3, _nbr(ex1, 3, 0, 9.0))
    assert sent == [] and timer == [0.05]
    node.on_timer()  # the loop's timer: run.link_timeout_ms passed, 2's datum is not in
    (out,) = [decode_out(b, ex1.dim) for b in sent]
    assert out.unheard == (2,) and node.core.radio.unheard == {"network": 1}
    assert node.core.radio.network_from == {2: 1}
    node.on_nbr(2, _nbr(ex1, 2, 0, 1.0))  # too late: tick 0 is done
    assert node.drops.as_dict() == {"late": 1}


def test_emulated_links_a_missing_datum_stalls_naming_the_path(ex1: Scenario) -> None:
    node, sent, _, _ = _node(ex1, 1)
    node.on_inbox(_inbox_payload(ex1, 1))
    node.on_nbr(3, _nbr(ex1, 3, 0, 9.0))
    node.on_timer()
    (stall,) = [decode_out(b, ex1.dim) for b in sent]
    assert (stall.type, stall.k, stall.unheard) == (STALL, 0, (2,))
    node.on_nbr(2, _nbr(ex1, 2, 0, 1.0))
    assert len(sent) == 1, "a stalled follower does not answer the tick any more"
    world, _ = _joined_world(ex1)
    _start_tick(world)
    from formation.world.node import PathFailed

    with pytest.raises(PathFailed, match=r"the path 2 -> 1 failed"):
        world.on_out(1, sent[0])


def test_a_neighbour_that_rejoins_is_sent_the_current_data_again_once_in_view(
    ex1: Scenario,
) -> None:
    """Follower 4 is back at tick 1 (its inbox says so: ``rj``): follower 2 sends it its data of
    tick 1 again, which 4's new process missed, once 4's new token is in view."""
    seen = {1, 3, 4}  # follower 2's neighbours, in view
    nbr: list[bytes] = []
    node = AgentNode(AgentCore(ex1, 2), lambda b: None, nbr.append, sees=seen.__contains__)
    node.on_inbox(_inbox_payload(ex1, 2))
    _fed(node, ex1, 2)
    assert [decode_nbr(b, ex1.dim).k for b in nbr] == [0, 1]
    seen.discard(4)  # 4 was lost, then restarted: its new process's token is not in view yet
    node.on_inbox(_inbox_payload(ex1, 2, k=1, rj=[4]))
    assert (
        len(nbr) == 2
    )  # its subscription may not be here yet (docs/architecture.md, Zenoh pitfall 1)
    seen.add(4)
    node.on_liveliness("formation/r/alive/agent/4", True)
    again = decode_nbr(nbr[-1], ex1.dim)
    assert (again.k, again.again, again.p) == (1, True, decode_nbr(nbr[1], ex1.dim).p)
    # a receiver that has it already takes the repeat silently
    other = AgentCore(ex1, 1)
    assert other.radio.receive(2, decode_nbr(nbr[1], ex1.dim), 1) is None
    assert other.radio.receive(2, again, 1) is None
    assert other.radio.receive(2, decode_nbr(nbr[1], ex1.dim), 1) == "duplicate"


def test_a_neighbour_that_dies_before_it_sent_its_first_data_is_not_waited_for(
    ex1: Scenario,
) -> None:
    """Follower 2 killed in the middle of tick 0 (its token vanishes before its data of tick 0
    went out): follower 1 steps without it, counts the link as lost and says so in its out."""
    node, sent, _, _ = _node(ex1, 1)
    node.alive_keys = {"formation/r/alive/agent/2": 2}
    node.on_inbox(_inbox_payload(ex1, 1))
    node.on_nbr(3, _nbr(ex1, 3, 0, 9.0))
    assert sent == []
    node.on_liveliness("formation/r/alive/agent/2", False)
    (out,) = [decode_out(b, ex1.dim) for b in sent]
    assert (
        out.gone == (2,) and out.unheard == () and node.core.radio.unheard == {"endpoint_lost": 1}
    )
    # with network links it cannot tell a dead neighbour from a closed link: a network drop
    net, net_sent, _, _ = _node(ex1, 1, link_timeout_s=5.0)
    net.alive_keys = {"formation/r/alive/agent/2": 2}
    net.on_inbox(_inbox_payload(ex1, 1))
    net.on_nbr(3, _nbr(ex1, 3, 0, 9.0))
    net.on_liveliness("formation/r/alive/agent/2", False)
    (out,) = [decode_out(b, ex1.dim) for b in net_sent]
    assert out.unheard == (2,) and out.gone == () and net.core.radio.unheard == {"network": 1}


# --------------------------------------------------------------------------------------------
# LeaderNode
# --------------------------------------------------------------------------------------------


def _leader(scenario: Scenario) -> tuple[LeaderNode, list[bytes]]:
    sent: list[bytes] = []
    return LeaderNode(LeaderCore(scenario), scenario.run.ticks, sent.append), sent


def test_leader_runs_ahead_of_the_clock_in_one_message_per_clock() -> None:
    sc = load_scenario("paper-example-2", ["run.T=0.8"])  # 80 ticks
    ahead, every = LEADER_AHEAD, CLOCK_EVERY
    node, sent = _leader(sc)
    node.send_state()
    states = decode_leader(sent[0], sc.dim)
    assert [s.k for s in states] == list(range(ahead + 1)) and states[0].u0_prev is None
    for k in range(every, sc.run.ticks + 1, every):
        before = len(sent)
        node.on_clock(Clock(k, k // every, k * sc.run.dt).encode())
        batch = decode_leader(sent[-1], sc.dim) if len(sent) > before else []
        assert len(sent) - before <= 1, "one message per clock"
        states += batch
        assert states[-1].k == min(k + ahead, sc.run.ticks), f"after clock {k}"
    # every tick exactly once, in order, with the in-process leader's bits
    assert [s.k for s in states] == list(range(sc.run.ticks + 1))
    ref = LeaderCore(sc)
    for state in states[1:]:
        u0 = ref.advance()
        assert _bits(state.p0) == _bits(ref.p0) and _bits(state.v0) == _bits(ref.v0)
        assert _bits(state.u0_prev) == _bits(u0)
    assert [decode_leader(s, sc.dim)[0].seq for s in sent] == list(range(len(sent)))
    assert node.drops.total == 0


def test_leader_drops_bad_clocks_and_stops_at_end(ex1: Scenario) -> None:
    node, sent = _leader(ex1)
    node.on_clock(b"junk")
    node.on_clock(_with(Clock(0, 0, 0.0).encode(), ver=0))
    node.on_clock(_with(Clock(0, 0, 0.0).encode(), t="soon"))
    node.on_clock(_with(Clock(0, 0, 0.0).encode(), end=1))
    node.on_clock(Clock(ex1.run.ticks + 1, 0, 0.07).encode())  # beyond the run
    assert sent == [] and node.core.tick == 0
    # through the accept function (contract/accept.py): beyond the window is early
    assert node.drops.as_dict() == {"early": 1, "malformed": 2, "undecodable": 1, "version": 1}
    node.on_clock(Clock(32, 1, 0.32).encode())  # clock 16 lost: 32 is within LEADER_AHEAD
    assert len(sent) == 1
    node.on_clock(Clock(16, 2, 0.16).encode())  # a clock going back
    assert len(sent) == 1 and node.drops.by_cause["stale"] == 1
    for k in range(48, ex1.run.ticks, 16):  # the clocks up to the end's (within its window)
        node.on_clock(Clock(k, k, k * ex1.run.dt).encode())
    node.on_clock(Clock(ex1.run.ticks, 2, 1.0, end=True).encode())
    assert node.done


# --------------------------------------------------------------------------------------------
# WorldNode
# --------------------------------------------------------------------------------------------


class FakeWorldTransport:
    def __init__(self) -> None:
        self.sent: list[tuple[str, int, bytes]] = []

    def __call__(self, kind: str, i: int, payload: bytes) -> None:
        self.sent.append((kind, i, payload))

    def of(self, kind: str) -> list[tuple[int, bytes]]:
        return [(i, p) for k, i, p in self.sent if k == kind]


def _hello(sc: Scenario, fid: int, k: int = 0, src: int | None = None) -> bytes:
    z = np.zeros(sc.dim)
    return encode_hello(k, 0, fid if src is None else src, z, z, 1234)


def _out(sc: Scenario, fid: int, k: int, src: int | None = None, u: float = 0.0) -> bytes:
    z = np.zeros(sc.dim)
    return encode_out(k, k + 1, fid if src is None else src, np.full(sc.dim, u), z, z, z, z)


def _start_tick(node: WorldNode) -> None:
    """The world's tick up to its sends (world/tick.py: open_tick, then the node's sends)."""
    node.send_tick(node.core.k, open_tick(node.core, node.traj, node))


def _finish_tick(node: WorldNode) -> None:
    """The world's tick from the outs on (world/tick.py: close_tick)."""
    close_tick(node.core, node.traj, node.take_answers())


def _joined_world(sc: Scenario) -> tuple[WorldNode, FakeWorldTransport]:
    tr = FakeWorldTransport()
    node = WorldNode(sc, tr)
    lead = LeaderCore(sc)
    for i in sc.ids:
        node.on_out(i, _hello(sc, i))
    node.on_leader(encode_leader(0, 0, [(lead.p0, lead.v0, None)]))
    assert node.joined and node.drops.total == 0
    return node, tr


def test_world_joins_on_every_hello_and_the_leaders_first_state(ex1: Scenario) -> None:
    tr = FakeWorldTransport()
    node = WorldNode(ex1, tr)
    lead = LeaderCore(ex1)
    for i in ex1.ids[:-1]:
        node.on_out(i, _hello(ex1, i))
    node.on_leader(encode_leader(0, 0, [(lead.p0, lead.v0, None)]))
    assert not node.joined
    node.on_out(ex1.n, _hello(ex1, ex1.n))
    assert node.joined and tr.sent == []


def test_world_start_tick_sends_the_clock_then_one_inbox_per_follower(ex1: Scenario) -> None:
    node, tr = _joined_world(ex1)
    _start_tick(node)
    assert [kind for kind, _, _ in tr.sent] == ["clock"] + ["inbox"] * ex1.n
    assert Clock.decode(tr.of("clock")[0][1]).k == 0
    assert [i for i, _ in tr.of("inbox")] == list(ex1.ids)
    for i, payload in tr.of("inbox"):
        box = decode_inbox(payload, ex1.dim)
        assert box.k == 0 and box.p == list(ex1.followers[i - 1].p)
    # Follower 1 is the only one that hears the leader (leader_links = [1]).
    heard = [decode_inbox(p, ex1.dim).leader is not None for _, p in tr.of("inbox")]
    assert heard == [True, False, False, False, False]


@pytest.mark.parametrize(
    ("key_id", "payload_of", "cause"),
    [
        (
            99,
            lambda sc: _out(sc, 99, 0),
            "key",
        ),  # a well-formed out from a follower not in the run (on a key nobody expects)
        (0, lambda sc: _out(sc, 0, 0), "key"),
        (2, lambda sc: _out(sc, 2, 0, src=3), "sender"),  # src disagrees with the key
        (None, lambda sc: _out(sc, 2, 0), "key"),  # a key that is not agent/<i>/out
        (2, lambda sc: _with(_out(sc, 2, 0), src="2"), "malformed"),
        (2, lambda sc: _with(_out(sc, 2, 0), src=True), "malformed"),
        (2, lambda sc: b"\xc1\xc1\xc1", "undecodable"),
        (2, lambda sc: _with(_out(sc, 2, 0), ver=1), "version"),  # an older build's out
        (2, lambda sc: _with(_out(sc, 2, 0), p=[0.0]), "malformed"),  # its data of tick 1, short
        (2, lambda sc: _with(_out(sc, 2, 0), nw=["3"]), "malformed"),
        (2, lambda sc: _with(_out(sc, 2, 0), u=[0.0, 0.0, 0.0]), "malformed"),
        (2, lambda sc: _with(_out(sc, 2, 0), u=[float("inf"), 0.0]), "nonfinite"),
        (2, lambda sc: _with(_out(sc, 2, 0), type=INBOX), "malformed"),
        (2, lambda sc: _out(sc, 2, 1), "early"),
        (2, lambda sc: _out(sc, 2, -1), "stale"),
        (2, lambda sc: _hello(sc, 2), "duplicate"),  # a second process claiming active follower 2
    ],
    ids=[
        "unknown-id-99",
        "id-0",
        "src-not-key",
        "no-key-id",
        "src-string",
        "src-bool",
        "garbage",
        "version",
        "short-data",
        "unheard-not-ids",
        "wrong-dim",
        "inf",
        "wrong-type",
        "future-tick",
        "past-tick",
        "second-hello",
    ],
)
def test_world_drops_and_counts_a_bad_out(
    ex1: Scenario, key_id: int | None, payload_of: Any, cause: str
) -> None:
    node, _ = _joined_world(ex1)
    _start_tick(node)
    node.on_out(key_id, payload_of(ex1))
    assert node.drops.as_dict() == {cause: 1}
    assert node.outs == {}
    assert node.core.p0hat.tolist() == np.zeros((ex1.n, ex1.dim)).tolist()


def test_world_drops_a_second_hello_before_the_run_starts(ex1: Scenario) -> None:
    tr = FakeWorldTransport()
    node = WorldNode(ex1, tr)
    node.on_out(1, _hello(ex1, 1))
    node.on_out(1, _hello(ex1, 1))
    node.on_out(2, _hello(ex1, 2, k=3))  # a first hello must be for tick 0
    assert node.drops.as_dict() == {"tick": 2} and node.hellos == {1}


def test_world_drops_a_repeated_out_and_stops_on_a_different_one(ex1: Scenario) -> None:
    """The same out again (another seq) is a duplicate; a different one for the same tick is a
    conflict, never first come, first served: with emulated links it stops the run naming the
    key and the tick."""
    node, _ = _joined_world(ex1)
    _start_tick(node)
    node.on_out(2, _out(ex1, 2, 0, u=1.0))
    node.on_out(2, _with(_out(ex1, 2, 0, u=1.0), seq=7))
    assert node.drops.as_dict() == {"duplicate": 1}
    with pytest.raises(Conflicting, match=r"two different messages on agent/2/out for tick 0"):
        node.on_out(2, _out(ex1, 2, 0, u=-1.0))
    assert node.drops.as_dict() == {"conflict": 1, "duplicate": 1}
    assert node.outs[2].u == [1.0, 1.0]


def test_world_counts_and_lists_a_conflict_with_network_links() -> None:
    sc = load_scenario("paper-example-1", ["run.T=1", "run.links=network"])
    node, _ = _joined_world(sc)
    _start_tick(node)
    node.on_out(2, _out(sc, 2, 0, u=1.0))
    node.on_out(2, _out(sc, 2, 0, u=-1.0))
    assert node.drops.as_dict() == {"conflict": 1} and node.outs[2].u == [1.0, 1.0]
    assert node.counters()["conflicts"] == [{"receiver": "world", "key": "agent/2/out", "tick": 0}]


def test_world_waits_for_every_out_and_the_leaders_next_state(ex1: Scenario) -> None:
    node, _ = _joined_world(ex1)
    _start_tick(node)
    for i in ex1.ids:
        assert not node.tick_complete
        node.on_out(i, _out(ex1, i, 0))
    assert not node.tick_complete and node.expected == set(node.outs)
    lead = LeaderCore(ex1)
    lead.advance()
    node.on_leader(encode_leader(5, 1, [(lead.p0, lead.v0, None)]))  # not tick 1
    node.on_leader(b"\xc1")  # 0xc1: never valid msgpack
    assert not node.tick_complete
    node.on_leader(encode_leader(1, 1, [(lead.p0, lead.v0, lead.u0_prev)]))
    node.on_leader(encode_leader(1, 2, [(lead.p0, lead.v0, lead.u0_prev)]))  # again
    assert node.tick_complete
    assert node.drops.as_dict() == {"duplicate": 1, "early": 1, "undecodable": 1}
    _finish_tick(node)
    assert node.core.k == 1 and node.outs == {}


def test_world_sums_the_counters_of_every_bye(ex1: Scenario) -> None:
    node, _ = _joined_world(ex1)
    node.on_out(1, b"junk")
    bye = node.keys.bye
    node.on_bye(bye("agent", 3), Bye(9, 0, 3, {"dropped": {"undecodable": 2}}).encode())
    node.on_bye(bye("leader"), Bye(9, 0, "leader", {"dropped": {"tick": 1}}).encode())
    node.on_bye(bye("agent", 4), b"junk")
    c = node.counters()
    assert c["messages_dropped"] == 5
    assert c["messages_dropped_by_cause"] == {"tick": 1, "undecodable": 4}
    assert c["world_dropped"] == {"undecodable": 2}
    assert c["byes"] == ["agent/3", "leader"]


# --------------------------------------------------------------------------------------------
# The whole lockstep over in-memory queues
# --------------------------------------------------------------------------------------------


class InMemoryWorld(WorldNode):
    """A WorldNode whose followers answer through ``deliver`` (in-memory queues)."""

    deliver: Callable[[], None]

    def wait_for_answers(self) -> None:
        self.deliver()
        assert self.tick_complete, (
            f"tick {self.core.k}: missing {sorted(self.expected - set(self.outs))}"
        )


def fake_lockstep(
    scenario: Scenario, shuffle_seed: int | None = None
) -> tuple[WorldNode, list[AgentNode], LeaderNode]:
    """The world's tick sequence (world/tick.py: run_ticks, as world/lockstep.py runs it) with
    every message passed through an in-memory queue.

    Each node publishes encoded bytes exactly as its process does; the 'network' delivers them
    to whoever subscribes to that key (optionally in a shuffled order). Returns the nodes at
    the end of the run.
    """
    rng = np.random.default_rng(shuffle_seed) if shuffle_seed is not None else None
    to_world: collections.deque[tuple[str, int | None, bytes]] = collections.deque()
    to_leader: collections.deque[bytes] = collections.deque()
    to_agent: dict[int, collections.deque[tuple[str, int | None, bytes]]] = {
        i: collections.deque() for i in scenario.ids
    }

    def world_send(kind: str, i: int, payload: bytes) -> None:
        if kind == "inbox":
            to_agent[i].append(("inbox", None, payload))
        elif kind == "clock":
            to_leader.append(payload)
        elif kind == "event":
            for q in to_agent.values():
                q.append(("event", None, payload))

    world = InMemoryWorld(scenario, world_send)
    leader = LeaderNode(
        LeaderCore(scenario), scenario.run.ticks, lambda b: to_world.append(("leader", None, b))
    )

    def agent_publish(fid: int) -> Callable[[bytes], None]:
        return lambda b: to_world.append(("out", fid, b))

    def agent_publish_nbr(fid: int) -> Callable[[bytes], None]:
        """On agent/<fid>/nbr: to every graph neighbour, and to nobody else."""

        def put(b: bytes) -> None:
            for j in scenario.topology.neighbours(fid):
                to_agent[j].append(("nbr", fid, b))

        return put

    agents = [
        AgentNode(AgentCore(scenario, i), agent_publish(i), agent_publish_nbr(i))
        for i in scenario.ids
    ]

    def deliver() -> None:
        """Run every queue dry; the world's messages of one round in a random order if asked."""
        while to_world or to_leader or any(to_agent.values()):
            while to_leader:
                leader.on_clock(to_leader.popleft())
            ids = list(scenario.ids)
            if rng is not None:
                rng.shuffle(ids)
            for i in ids:
                box = to_agent[i]
                if rng is not None:  # the neighbours' data and the inbox in any order
                    box = collections.deque(box[j] for j in rng.permutation(len(box)))
                    to_agent[i].clear()
                while box:
                    kind, key_id, payload = box.popleft()
                    if kind == "nbr":
                        agents[i - 1].on_nbr(key_id, payload)
                    else:
                        (agents[i - 1].on_inbox if kind == "inbox" else agents[i - 1].on_event)(
                            payload
                        )
            batch = list(to_world)
            to_world.clear()
            if rng is not None:
                batch = [batch[j] for j in rng.permutation(len(batch))]
            for kind, key_id, payload in batch:
                if kind == "out":
                    world.on_out(key_id, payload)
                else:
                    world.on_leader(payload)

    world.deliver = deliver
    for a in agents:
        a.hello()
    leader.send_state()
    deliver()
    assert world.joined
    run_ticks(world.core, world.traj, world)  # the one tick sequence, without faults
    world.end_run()
    deliver()
    return world, agents, leader


@pytest.mark.parametrize(
    ("name", "overrides"),
    [
        ("paper-example-1", ["run.T=3"]),
        ("paper-example-2", ["run.T=3"]),
        ("cp-stress", ["run.T=2"]),
    ],
)
def test_fake_lockstep_equals_the_reference_bit_for_bit(name: str, overrides: list[str]) -> None:
    sc = load_scenario(name, overrides)
    world, agents, leader = fake_lockstep(sc)
    assert_same_trajectory(world.traj, simulate_reference(sc))
    assert world.drops.total == 0 and all(a.drops.total == 0 for a in agents)
    assert all(a.done for a in agents) and leader.done
    # Each follower published one hello and one out per tick, and its data of every tick to its
    # neighbours (tick 0 at once, then with each out).
    assert [a.seq for a in agents] == [sc.run.ticks + 1] * sc.n
    assert [a.nbr_seq for a in agents] == [sc.run.ticks + 1] * sc.n


def test_fake_lockstep_does_not_depend_on_arrival_order() -> None:
    sc = load_scenario("paper-example-2", ["run.T=2"])
    world, _, _ = fake_lockstep(sc, shuffle_seed=7)
    assert_same_trajectory(world.traj, simulate_reference(sc))


@pytest.mark.parametrize(
    "field,value,cause",
    [
        ("u", ["1.0", 2.0], "malformed"),
        ("u", [True, 1.0], "bool"),
        ("u", [1, 1.0], "int"),
        ("u", [2**64 - 1, 1.0], "uint64"),
        ("u", [float("nan"), 1.0], "nonfinite"),
        ("p0hat", [1.0], "malformed"),
    ],
)
def test_out_with_non_numbers_is_dropped(field, value, cause):
    import msgpack

    good = encode_out(0, 0, 1, np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2))
    obj = msgpack.unpackb(good)
    obj[field] = value
    with pytest.raises(MessageError, match=f"^{cause}:"):
        decode_out(msgpack.packb(obj), 2)


def _bits(x: object) -> bytes:
    """The raw float64 bits of a vector, whatever its container."""
    return np.asarray(x, dtype=np.float64).tobytes()


def test_distances_a_coordinate_at_a_time_are_the_reduction_bits() -> None:
    """contract.geometry.distance_matrix adds the squared coordinates one at a time: the same bits
    as sqrt(sum(rel * rel, axis=-1)), in 2-D and 3-D, for one tick and for a stack of ticks; and
    so do pair_lengths and edge_lengths, which sum with np.sum, and the same distances out of
    the matrix."""
    from formation.contract.geometry import distance_matrix, edge_lengths, pair_lengths

    rng = np.random.default_rng(11)
    for m in (2, 3):
        for n in (1, 2, 7, 60):
            p = rng.normal(size=(n, m)) * rng.uniform(0.5, 1e4)
            rel = p[np.newaxis, :, :] - p[:, np.newaxis, :]
            want = np.sqrt(np.sum(rel * rel, axis=-1))
            assert distance_matrix(p).tobytes() == want.tobytes(), (m, n)
        traj = rng.normal(size=(5, 9, m)) * 30.0
        rel = traj[..., np.newaxis, :, :] - traj[..., :, np.newaxis, :]
        assert distance_matrix(traj).tobytes() == np.sqrt(np.sum(rel * rel, axis=-1)).tobytes()
        a, b = np.triu_indices(9, k=1)
        assert pair_lengths(traj, a, b).tobytes() == distance_matrix(traj)[:, a, b].tobytes()
        assert pair_lengths(traj[0], a, b).tobytes() == distance_matrix(traj[0])[a, b].tobytes()
        edges = [(1, 2), (2, 5), (9, 3)]
        want = np.stack([distance_matrix(traj)[:, x - 1, y - 1] for x, y in edges], axis=-1)
        assert edge_lengths(traj, edges).tobytes() == want.tobytes()
        assert edge_lengths(traj[0], []).shape == (0,)


def test_a_malformed_leader_batch_is_dropped(ex1: Scenario) -> None:
    node, _ = _joined_world(ex1)
    good = decode_leader(encode_leader(1, 1, [([0.0, 0.0], [1.0, 0.0], [0.0, 0.0])]), 2)
    assert good[0].k == 1 and good[0].u0_prev == [0.0, 0.0]
    for bad in (
        _with(encode_leader(1, 1, [([0.0, 0.0], [1.0, 0.0], None)]), p0=[]),  # no states
        _with(
            encode_leader(1, 1, [([0.0, 0.0], [1.0, 0.0], None)]), v0=[[1.0, 0.0]] * 2
        ),  # unequal
        _with(
            encode_leader(1, 1, [([0.0, 0.0], [1.0, 0.0], None)]), p0=[["x", 0.0]]
        ),  # not numbers
        _with(encode_leader(1, 1, [([0.0, 0.0], [1.0, 0.0], None)]), u0=None),  # not a list
    ):
        before = node.drops.total
        node.on_leader(bad)
        assert node.drops.total == before + 1 and node.drops.by_cause.get("malformed")
    assert 1 not in node.leader


def test_heard_inbox_is_replace_of_its_neighbour_rows() -> None:
    """The radio's fast copy of an inbox keeps every field (a field added to Inbox and not to
    ``heard_inbox`` fails here): the same as ``dataclasses.replace``."""
    import dataclasses

    box = Inbox(
        7,
        3,
        [1.0, 2.0],
        [3.0, 4.0],
        [],
        [[2.0, 0.5, 0.5, 0.1, 0.1]],
        [9.0, 9.0, 1.0, 1.0],
        ((2, 1),),
        (0, 2),
        [1.5, 2.5],
        [3.5, 4.5],
        [0.01, 0.02],
        [0.03, 0.04],
        (5,),
    )
    assert {f.name for f in dataclasses.fields(box)} == set(box.__slots__)
    for f in dataclasses.fields(box):  # every field set to something other than its default
        assert getattr(box, f.name) != f.default, f.name
    rows = [[2.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]
    assert heard_inbox(box, rows, ((2, 1),)) == dataclasses.replace(
        box, nbrs=rows, delayed=((2, 1),)
    )
