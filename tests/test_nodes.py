"""The nodes' message handling, driven through a fake transport (no Zenoh, no processes).

``AgentNode``, ``LeaderNode`` and ``WorldNode`` take a publish/send callable; here it appends to
a list, and the tests feed the nodes encoded messages from ``contract/messages.py`` and check
what they publish and what they drop (by cause). The last tests wire the three nodes together by
in-memory queues into the world's one tick sequence (``world/tick.py``, which the world process
runs over Zenoh) and compare it with the in-process reference bit for bit, including with the
outs arriving in a shuffled order.
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest

from agent.core import AgentCore
from agent.process import AgentNode
from contract import messages
from contract.scenario import Scenario, load_scenario
from leader.core import LeaderCore
from leader.process import LeaderNode
from simulation.reference import simulate_reference
from tests.helpers import assert_same_trajectory
from world.core import WorldCore
from world.node import WorldNode
from world.tick import close_tick, open_tick, run_ticks


@pytest.fixture(scope="module")
def ex1() -> Scenario:
    return load_scenario("paper-example-1", ["run.T=1"])


def _inbox_payload(scenario: Scenario, fid: int, k: int | None = None, **changes: Any) -> bytes:
    """The inbox the world sends follower ``fid`` at tick 0 (``k`` and fields overridable)."""
    world = WorldCore(scenario)
    lead = LeaderCore(scenario)
    box = world.inboxes(lead.p0, lead.v0)[fid - 1]
    payload = messages.encode_inbox(
        box.k if k is None else k, 0, box.p, box.v, _listed(box.nbrs), _listed(box.sensed),
        None if box.leader is None else _listed(box.leader),
    )
    if changes:
        obj = msgpack.unpackb(payload, raw=False)
        obj.update(changes)
        payload = messages.pack(obj)
    return payload


def _with(payload: bytes, **changes: Any) -> bytes:
    obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    obj.update(changes)
    return messages.pack(obj)


# --------------------------------------------------------------------------------------------
# AgentNode
# --------------------------------------------------------------------------------------------


def _agent(scenario: Scenario, fid: int = 1) -> tuple[AgentNode, list[bytes]]:
    sent: list[bytes] = []
    return AgentNode(AgentCore(scenario, fid), sent.append), sent


def test_agent_hello_carries_its_initial_estimates(ex1: Scenario) -> None:
    node, sent = _agent(ex1, 3)
    node.hello()
    assert len(sent) == 1
    out = messages.decode_out(sent[0], ex1.dim)
    assert (out.type, out.k, out.seq, out.src, out.u) == (messages.HELLO, 0, 0, 3, None)
    assert out.p0hat == [0.0, 0.0] and out.v0hat == [0.0, 0.0]


def test_agent_answers_an_inbox_with_the_cores_output(ex1: Scenario) -> None:
    node, sent = _agent(ex1, 1)
    payload = _inbox_payload(ex1, 1)
    node.on_inbox(payload)
    assert node.drops.total == 0 and len(sent) == 1
    out = messages.decode_out(sent[0], ex1.dim)
    expected = AgentCore(ex1, 1).step(messages.decode_inbox(payload, ex1.dim))
    assert (out.type, out.k, out.src) == (messages.OUT, 0, 1)
    assert _bits(out.u) == _bits(expected.u)
    assert _bits(out.p0hat) == _bits(expected.p0hat_next)
    assert _bits(out.v0hat) == _bits(expected.v0hat_next)
    assert node.core.tick == 1


@pytest.mark.parametrize(
    ("payload_of", "cause"),
    [
        (lambda sc: b"\xc1 not msgpack at all", "undecodable"),
        (lambda sc: b"", "undecodable"),
        (lambda sc: messages.pack([1, 2, 3]), "malformed"),
        (lambda sc: _inbox_payload(sc, 1, ver=messages.SCHEMA_VERSION + 1), "version"),
        (lambda sc: _inbox_payload(sc, 1, ver=None), "version"),
        (lambda sc: _inbox_payload(sc, 1, type=messages.OUT), "malformed"),
        (lambda sc: _inbox_payload(sc, 1, k="0"), "malformed"),
        (lambda sc: _inbox_payload(sc, 1, p=[1.0]), "malformed"),
        (lambda sc: _inbox_payload(sc, 1, v=[float("nan"), 0.0]), "malformed"),
        (lambda sc: _inbox_payload(sc, 1, nb=[[2.0, 1.0]]), "malformed"),
        (lambda sc: _inbox_payload(sc, 1, ca="rows"), "malformed"),
        (lambda sc: _inbox_payload(sc, 1, ld=[1.0, 2.0, 3.0]), "malformed"),
        (lambda sc: _inbox_payload(sc, 1, k=5), "tick"),
        (lambda sc: _inbox_payload(sc, 1, k=-1), "tick"),
    ],
    ids=["garbage", "empty", "not-a-map", "newer-version", "no-version", "wrong-type",
         "tick-not-int", "short-vector", "nan", "ragged-rows", "rows-not-list", "leader-width",
         "future-tick", "past-tick"],
)
def test_agent_drops_and_counts_a_bad_inbox(ex1: Scenario, payload_of: Any, cause: str) -> None:
    node, sent = _agent(ex1, 1)
    node.on_inbox(payload_of(ex1))
    assert sent == []
    assert node.drops.as_dict() == {cause: 1}
    assert node.core.tick == 0
    # It still computes the next good inbox, exactly as if nothing had come before.
    node.on_inbox(_inbox_payload(ex1, 1))
    assert len(sent) == 1 and node.core.tick == 1


def test_agent_drops_a_repeated_inbox_as_a_wrong_tick(ex1: Scenario) -> None:
    node, sent = _agent(ex1, 2)
    payload = _inbox_payload(ex1, 2)
    node.on_inbox(payload)
    node.on_inbox(payload)
    assert len(sent) == 1 and node.drops.as_dict() == {"tick": 1}


@pytest.mark.parametrize("name", ["end", "abort"])
def test_agent_ends_on_the_end_or_abort_event_and_drops_a_bad_one(ex1: Scenario, name: str) -> None:
    node, _ = _agent(ex1, 1)
    node.on_event(b"\x00garbage")
    node.on_event(_with(messages.encode_event(0, 0, "world", name), ver=99))
    node.on_event(_with(messages.encode_event(0, 0, "world", name), event=3))
    assert not node.done
    assert node.drops.as_dict() == {"malformed": 1, "undecodable": 1, "version": 1}
    node.on_event(messages.encode_event(3, 1, "world", "join", followers=[1, 2]))
    assert not node.done
    node.on_event(messages.encode_event(3, 2, "world", name))
    assert node.done and node.lost_at is None


def test_agent_leaves_when_the_world_declares_it_lost_and_only_then(ex1: Scenario) -> None:
    node, _ = _agent(ex1, 2)
    node.on_event(messages.encode_event(7, 0, "world", "lost", follower=3, cause="x"))
    assert not node.done
    node.on_event(messages.encode_event(8, 1, "world", "lost", follower=2, cause="x"))
    assert node.done and node.lost_at == 8


# --------------------------------------------------------------------------------------------
# LeaderNode
# --------------------------------------------------------------------------------------------


def _leader(scenario: Scenario) -> tuple[LeaderNode, list[bytes]]:
    sent: list[bytes] = []
    return LeaderNode(LeaderCore(scenario), scenario.run.ticks, sent.append), sent


def test_leader_runs_ahead_of_the_clock_in_one_message_per_clock() -> None:
    sc = load_scenario("paper-example-2", ["run.T=0.8"])  # 80 ticks
    ahead, every = messages.LEADER_AHEAD, messages.CLOCK_EVERY
    node, sent = _leader(sc)
    node.send_state()
    states = messages.decode_leader(sent[0], sc.dim)
    assert [s.k for s in states] == list(range(ahead + 1)) and states[0].u0_prev is None
    for k in range(every, sc.run.ticks + 1, every):
        before = len(sent)
        node.on_clock(messages.encode_clock(k, k // every, k * sc.run.dt))
        batch = messages.decode_leader(sent[-1], sc.dim) if len(sent) > before else []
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
    assert [messages.decode_leader(s, sc.dim)[0].seq for s in sent] == list(range(len(sent)))
    assert node.drops.total == 0


def test_leader_drops_bad_clocks_and_stops_at_end(ex1: Scenario) -> None:
    node, sent = _leader(ex1)
    node.on_clock(b"junk")
    node.on_clock(_with(messages.encode_clock(0, 0, 0.0), ver=0))
    node.on_clock(_with(messages.encode_clock(0, 0, 0.0), t="soon"))
    node.on_clock(_with(messages.encode_clock(0, 0, 0.0), end=1))
    node.on_clock(messages.encode_clock(ex1.run.ticks + 1, 0, 0.07))  # beyond the run
    assert sent == [] and node.core.tick == 0
    assert node.drops.as_dict() == {"malformed": 2, "tick": 1, "undecodable": 1, "version": 1}
    node.on_clock(messages.encode_clock(32, 1, 0.32))
    assert len(sent) == 1
    node.on_clock(messages.encode_clock(16, 2, 0.16))  # a clock going back
    assert len(sent) == 1 and node.drops.by_cause["tick"] == 2
    node.on_clock(messages.encode_clock(ex1.run.ticks, 2, 1.0, end=True))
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
    return messages.encode_hello(k, 0, fid if src is None else src, z, z, 1234)


def _out(sc: Scenario, fid: int, k: int, src: int | None = None, u: float = 0.0) -> bytes:
    z = np.zeros(sc.dim)
    return messages.encode_out(k, k + 1, fid if src is None else src, np.full(sc.dim, u), z, z)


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
    node.on_leader(messages.encode_leader(0, 0, [(lead.p0, lead.v0, None)]))
    assert node.joined and node.drops.total == 0
    return node, tr


def test_world_joins_on_every_hello_and_the_leaders_first_state(ex1: Scenario) -> None:
    tr = FakeWorldTransport()
    node = WorldNode(ex1, tr)
    lead = LeaderCore(ex1)
    for i in ex1.ids[:-1]:
        node.on_out(i, _hello(ex1, i))
    node.on_leader(messages.encode_leader(0, 0, [(lead.p0, lead.v0, None)]))
    assert not node.joined
    node.on_out(ex1.n, _hello(ex1, ex1.n))
    assert node.joined and tr.sent == []


def test_world_start_tick_sends_the_clock_then_one_inbox_per_follower(ex1: Scenario) -> None:
    node, tr = _joined_world(ex1)
    _start_tick(node)
    assert [kind for kind, _, _ in tr.sent] == ["clock"] + ["inbox"] * ex1.n
    assert messages.decode_clock(tr.of("clock")[0][1])["k"] == 0
    assert [i for i, _ in tr.of("inbox")] == list(ex1.ids)
    for i, payload in tr.of("inbox"):
        box = messages.decode_inbox(payload, ex1.dim)
        assert box.k == 0 and box.p == list(ex1.followers[i - 1].p)
    # Follower 1 is the only one that hears the leader (leader_links = [1]).
    heard = [messages.decode_inbox(p, ex1.dim).leader is not None for _, p in tr.of("inbox")]
    assert heard == [True, False, False, False, False]


@pytest.mark.parametrize(
    ("key_id", "payload_of", "cause"),
    [
        (99, lambda sc: _out(sc, 99, 0), "sender"),  # a well-formed out from a follower not in the run
        (0, lambda sc: _out(sc, 0, 0), "sender"),
        (2, lambda sc: _out(sc, 2, 0, src=3), "sender"),  # src disagrees with the key
        (None, lambda sc: _out(sc, 2, 0), "sender"),  # a key that is not agent/<i>/out
        (2, lambda sc: _with(_out(sc, 2, 0), src="2"), "malformed"),
        (2, lambda sc: _with(_out(sc, 2, 0), src=True), "malformed"),
        (2, lambda sc: b"\xc1\xc1\xc1", "undecodable"),
        (2, lambda sc: _with(_out(sc, 2, 0), ver=2), "version"),
        (2, lambda sc: _with(_out(sc, 2, 0), u=[0.0, 0.0, 0.0]), "malformed"),
        (2, lambda sc: _with(_out(sc, 2, 0), u=[float("inf"), 0.0]), "malformed"),
        (2, lambda sc: _with(_out(sc, 2, 0), type=messages.INBOX), "malformed"),
        (2, lambda sc: _out(sc, 2, 1), "tick"),
        (2, lambda sc: _out(sc, 2, -1), "tick"),
        (2, lambda sc: _hello(sc, 2), "duplicate"),  # a second process claiming active follower 2
    ],
    ids=["unknown-id-99", "id-0", "src-not-key", "no-key-id", "src-string", "src-bool", "garbage",
         "version", "wrong-dim", "inf", "wrong-type", "future-tick", "past-tick", "second-hello"],
)
def test_world_drops_and_counts_a_bad_out(ex1: Scenario, key_id: int | None, payload_of: Any,
                                          cause: str) -> None:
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


def test_world_keeps_the_first_out_of_a_tick_and_drops_a_duplicate(ex1: Scenario) -> None:
    node, _ = _joined_world(ex1)
    _start_tick(node)
    node.on_out(2, _out(ex1, 2, 0, u=1.0))
    node.on_out(2, _out(ex1, 2, 0, u=-1.0))
    assert node.drops.as_dict() == {"duplicate": 1}
    assert node.outs[2].u == [1.0, 1.0]


def test_world_waits_for_every_out_and_the_leaders_next_state(ex1: Scenario) -> None:
    node, _ = _joined_world(ex1)
    _start_tick(node)
    for i in ex1.ids:
        assert not node.tick_complete
        node.on_out(i, _out(ex1, i, 0))
    assert not node.tick_complete and node.expected == set(node.outs)
    lead = LeaderCore(ex1)
    lead.advance()
    node.on_leader(messages.encode_leader(5, 1, [(lead.p0, lead.v0, None)]))  # not tick 1
    node.on_leader(b"\xc1")  # 0xc1: never valid msgpack
    assert not node.tick_complete
    node.on_leader(messages.encode_leader(1, 1, [(lead.p0, lead.v0, lead.u0_prev)]))
    node.on_leader(messages.encode_leader(1, 2, [(lead.p0, lead.v0, lead.u0_prev)]))  # again
    assert node.tick_complete
    assert node.drops.as_dict() == {"tick": 2, "undecodable": 1}
    _finish_tick(node)
    assert node.core.k == 1 and node.outs == {}


def test_world_sums_the_counters_of_every_bye(ex1: Scenario) -> None:
    node, _ = _joined_world(ex1)
    node.on_out(None, b"junk")
    node.on_bye("formation/r/bye/agent/3", messages.encode_bye(9, 0, 3, {"dropped": {"undecodable": 2}}))
    node.on_bye("formation/r/bye/leader", messages.encode_bye(9, 0, "leader", {"dropped": {"tick": 1}}))
    node.on_bye("formation/r/bye/agent/4", b"junk")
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
        assert self.tick_complete, f"tick {self.core.k}: missing {sorted(self.expected - set(self.outs))}"


def fake_lockstep(scenario: Scenario, shuffle_seed: int | None = None) -> tuple[WorldNode, list[AgentNode], LeaderNode]:
    """The world's tick sequence (world/tick.py: run_ticks, as world/lockstep.py runs it) with
    every message passed through an in-memory queue.

    Each node publishes encoded bytes exactly as its process does; the 'network' delivers them
    to whoever subscribes to that key (optionally in a shuffled order). Returns the nodes at
    the end of the run.
    """
    rng = np.random.default_rng(shuffle_seed) if shuffle_seed is not None else None
    to_world: collections.deque[tuple[str, int | None, bytes]] = collections.deque()
    to_leader: collections.deque[bytes] = collections.deque()
    to_agent: dict[int, collections.deque[tuple[str, bytes]]] = {i: collections.deque() for i in scenario.ids}

    def world_send(kind: str, i: int, payload: bytes) -> None:
        if kind == "inbox":
            to_agent[i].append(("inbox", payload))
        elif kind == "clock":
            to_leader.append(payload)
        elif kind == "event":
            for q in to_agent.values():
                q.append(("event", payload))

    world = InMemoryWorld(scenario, world_send)
    leader = LeaderNode(LeaderCore(scenario), scenario.run.ticks, lambda b: to_world.append(("leader", None, b)))
    def agent_publish(fid: int) -> Callable[[bytes], None]:
        return lambda b: to_world.append(("out", fid, b))

    agents = [AgentNode(AgentCore(scenario, i), agent_publish(i)) for i in scenario.ids]

    def deliver() -> None:
        """Run every queue dry; the world's messages of one round in a random order if asked."""
        while to_world or to_leader or any(to_agent.values()):
            while to_leader:
                leader.on_clock(to_leader.popleft())
            ids = list(scenario.ids)
            if rng is not None:
                rng.shuffle(ids)
            for i in ids:
                while to_agent[i]:
                    kind, payload = to_agent[i].popleft()
                    (agents[i - 1].on_inbox if kind == "inbox" else agents[i - 1].on_event)(payload)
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
    [("paper-example-1", ["run.T=3"]), ("paper-example-2", ["run.T=3"]), ("cp-stress", ["run.T=2"])],
)
def test_fake_lockstep_equals_the_reference_bit_for_bit(name: str, overrides: list[str]) -> None:
    sc = load_scenario(name, overrides)
    world, agents, leader = fake_lockstep(sc)
    assert_same_trajectory(world.traj, simulate_reference(sc))
    assert world.drops.total == 0 and all(a.drops.total == 0 for a in agents)
    assert all(a.done for a in agents) and leader.done
    # Each follower published one hello and one out per tick.
    assert [a.seq for a in agents] == [sc.run.ticks + 1] * sc.n


def test_fake_lockstep_does_not_depend_on_arrival_order() -> None:
    sc = load_scenario("paper-example-2", ["run.T=2"])
    world, _, _ = fake_lockstep(sc, shuffle_seed=7)
    assert_same_trajectory(world.traj, simulate_reference(sc))


def _listed(x):
    """Rows as lists, whether WorldCore built them as lists (it does) or arrays."""
    return x if isinstance(x, list) else x.tolist()


@pytest.mark.parametrize("field,value", [("u", ["1.0", 2.0]), ("u", [True, 1.0]), ("p0hat", [1.0])])
def test_out_with_non_numbers_is_dropped(field, value):
    import msgpack

    good = messages.encode_out(0, 0, 1, np.zeros(2), np.zeros(2), np.zeros(2))
    obj = msgpack.unpackb(good)
    obj[field] = value
    with pytest.raises(messages.MessageError, match="malformed"):
        messages.decode_out(msgpack.packb(obj), 2)


def _bits(x: object) -> bytes:
    """The raw float64 bits of a vector, whatever its container."""
    return np.asarray(x, dtype=np.float64).tobytes()


def test_distances_a_coordinate_at_a_time_are_the_reduction_bits() -> None:
    """world.sensing.distance_matrix (and results.pair_distances) add the squared coordinates one
    at a time: the same bits as sqrt(sum(rel * rel, axis=-1)), in 2-D and 3-D."""
    from analysis.metrics import pair_distances
    from world.sensing import distance_matrix

    rng = np.random.default_rng(11)
    for m in (2, 3):
        for n in (1, 2, 7, 60):
            p = rng.normal(size=(n, m)) * rng.uniform(0.5, 1e4)
            rel = p[np.newaxis, :, :] - p[:, np.newaxis, :]
            want = np.sqrt(np.sum(rel * rel, axis=-1))
            assert distance_matrix(p).tobytes() == want.tobytes(), (m, n)
        traj = rng.normal(size=(5, 9, m)) * 30.0
        rel = traj[..., np.newaxis, :, :] - traj[..., :, np.newaxis, :]
        assert pair_distances(traj).tobytes() == np.sqrt(np.sum(rel * rel, axis=-1)).tobytes()


def test_a_malformed_leader_batch_is_dropped(ex1: Scenario) -> None:
    node, _ = _joined_world(ex1)
    good = messages.decode_leader(messages.encode_leader(1, 1, [([0.0, 0.0], [1.0, 0.0], [0.0, 0.0])]), 2)
    assert good[0].k == 1 and good[0].u0_prev == [0.0, 0.0]
    for bad in (
        _with(messages.encode_leader(1, 1, [([0.0, 0.0], [1.0, 0.0], None)]), p0=[]),          # no states
        _with(messages.encode_leader(1, 1, [([0.0, 0.0], [1.0, 0.0], None)]), v0=[[1.0, 0.0]] * 2),  # unequal
        _with(messages.encode_leader(1, 1, [([0.0, 0.0], [1.0, 0.0], None)]), p0=[["x", 0.0]]),  # not numbers
        _with(messages.encode_leader(1, 1, [([0.0, 0.0], [1.0, 0.0], None)]), u0=None),          # not a list
    ):
        before = node.drops.total
        node.on_leader(bad)
        assert node.drops.total == before + 1 and node.drops.by_cause.get("malformed")
    assert 1 not in node.leader
