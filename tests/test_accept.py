"""The one accept function (``contract/accept.py``) on a follower's and the world's inputs:
every case of docs/architecture.md's "Threat model", without Zenoh (the hostile sessions
against a real run: tests/test_hostile.py). And what the checks cost a message."""

from __future__ import annotations

import time
from typing import Any

import msgpack
import pytest

from formation.agent.core import AgentCore
from formation.agent.process import AgentNode
from formation.contract.accept import Gate, accept
from formation.contract.messages.lockstep import (
    CONFLICT,
    decode_nbr,
    decode_out,
    encode_inbox,
    encode_nbr,
)
from formation.contract.messages.wire import pack
from formation.contract.scenario import Scenario, load_scenario
from formation.world.node import Conflicting
from tests.test_nodes import _inboxes, _joined_world, _out, _start_tick

pytestmark = pytest.mark.fast


@pytest.fixture(scope="module")
def ex1() -> Scenario:
    return load_scenario("paper-example-1", ["run.T=1"])


@pytest.fixture(scope="module")
def ex1_network() -> Scenario:
    return load_scenario("paper-example-1", ["run.T=1", "run.links=network"])


def _node(sc: Scenario, fid: int = 1) -> tuple[AgentNode, list[bytes]]:
    sent: list[bytes] = []
    timeout = sc.run.link_timeout_ms / 1000.0 if sc.run.links == "network" else None
    return AgentNode(AgentCore(sc, fid), sent.append, link_timeout_s=timeout), sent


def _inbox(sc: Scenario, fid: int, k: int) -> bytes:
    box = _inboxes(sc)[fid - 1]
    box.k, box.seq = k, k
    return encode_inbox(box)


def _nbr(sc: Scenario, j: int, k: int, p: float = 0.0, seq: int = 0, again: bool = False) -> bytes:
    z = [0.0] * sc.dim
    return encode_nbr(k, seq, j, [p] * sc.dim, z, z, z, again)


def _with(payload: bytes, **changes: Any) -> bytes:
    obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    obj.update(changes)
    return pack(obj)


# ---- numbers ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("value", "cause"),
    [
        (1, "int"),
        (0, "int"),
        (True, "bool"),
        (2**64 - 1, "uint64"),  # msgpack uint64: float() would take it as 1.8e19
        (float("nan"), "nonfinite"),
        (float("inf"), "nonfinite"),
        (-float("inf"), "nonfinite"),
        ("1.0", "malformed"),
        (None, "malformed"),
    ],
)
def test_a_number_that_is_not_a_finite_float64_is_dropped_by_cause(
    ex1: Scenario, value: Any, cause: str
) -> None:
    node, sent = _node(ex1)
    node.on_inbox(_inbox(ex1, 1, 0))
    d = [0.0] * (4 * ex1.dim)
    d[1] = value
    node.on_nbr(2, _with(_nbr(ex1, 2, 0), d=d))
    assert node.drops.as_dict() == {cause: 1} and sent == []
    assert node.core.radio.data[2] == {}  # nothing reached the radio, hence the law


# ---- keys -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "key",
    [
        "formation/local/agent/*/nbr",
        "formation/local/agent/$*2/nbr",
        "formation/*/agent/*/nbr",
        "formation/local/**",
        "formation/local/agent/02/nbr",
        "formation/other-run/agent/2/nbr",
    ],
)
def test_a_sample_on_any_key_expression_but_the_expected_one_is_dropped(
    ex1: Scenario, key: str
) -> None:
    """A put on a wildcard reaches a subscriber of agent/2/nbr with its own key expression: it
    is dropped (cause key), as is an inbox or an out on anything but its exact key."""
    node, sent = _node(ex1)
    node.on_inbox(_inbox(ex1, 1, 0))
    node.on_nbr(2, _nbr(ex1, 2, 0, 1.0), key)
    node.on_inbox(_inbox(ex1, 1, 0), key.replace("agent/", "world/to/").replace("/nbr", ""))
    assert node.drops.as_dict() == {"key": 2} and node.core.radio.data[2] == {}
    world, _ = _joined_world(ex1)
    _start_tick(world)
    world.on_out(None, _out(ex1, 2, 0), key.replace("/nbr", "/out"))
    assert world.drops.as_dict() == {"key": 1} and world.outs == {}


# ---- ticks ------------------------------------------------------------------------------------


def test_a_neighbours_data_is_taken_only_for_the_ticks_the_protocol_allows(ex1: Scenario) -> None:
    """At tick 1 (tick 0 computed) follower 1 takes 2's data of tick 1 and 2; of tick 3 it is
    early; of tick 0 (one tick back: a link that was down may deliver after its tick) it is let
    go; of tick -1 and older, stale."""
    node, sent = _node(ex1)
    node.on_inbox(_inbox(ex1, 1, 0))
    node.on_nbr(2, _nbr(ex1, 2, 0))
    node.on_nbr(3, _nbr(ex1, 3, 0))
    assert len(sent) == 1 and node.core.tick == 1
    node.on_nbr(2, _nbr(ex1, 2, 3))
    node.on_nbr(2, _nbr(ex1, 2, -1))
    node.on_nbr(2, _nbr(ex1, 2, -5))
    assert node.drops.as_dict() == {"early": 1, "stale": 2}
    node.on_nbr(2, _nbr(ex1, 2, 1))
    node.on_nbr(2, _nbr(ex1, 2, 2))
    assert node.drops.as_dict() == {"early": 1, "stale": 2}
    assert sorted(node.core.radio.data[2]) == [1, 2]


def test_data_of_a_tick_whose_link_was_down_may_come_late_uncounted(ex1: Scenario) -> None:
    """2's link is down at tick 0 (range): follower 1 computes tick 0 without 2's data, and tick 1
    with it; 2's data of tick 0 coming after both crossed no live link: let go, not counted (a
    second, different one would be a conflict)."""
    node, sent = _node(ex1)
    node.on_inbox(_with(_inbox(ex1, 1, 0), ln=[1, 0]))
    node.on_nbr(3, _nbr(ex1, 3, 0))
    node.on_inbox(_inbox(ex1, 1, 1))
    node.on_nbr(2, _nbr(ex1, 2, 1))
    node.on_nbr(3, _nbr(ex1, 3, 1))
    assert len(sent) == 2 and node.core.tick == 2
    node.on_nbr(2, _nbr(ex1, 2, 0))
    assert node.drops.as_dict() == {}
    node.on_nbr(2, _nbr(ex1, 2, 0, 5.0))
    assert node.drops.as_dict() == {"conflict": 1}
    node.on_nbr(3, _nbr(ex1, 3, -1))  # before the run: stale
    assert node.drops.as_dict() == {"conflict": 1, "stale": 1}


def test_data_the_law_went_without_is_late_not_stale(ex1_network: Scenario) -> None:
    sc = ex1_network
    node, sent = _node(sc)
    node.on_inbox(_inbox(sc, 1, 0))
    node.on_nbr(3, _nbr(sc, 3, 0))
    node.on_timer()  # the wait for 2's data ran out: the law goes without it
    assert len(sent) == 1 and node.core.tick == 1
    node.on_inbox(_inbox(sc, 1, 1))
    node.on_nbr(3, _nbr(sc, 3, 1))
    node.on_timer()
    node.on_nbr(2, _nbr(sc, 2, 0))  # two ticks late, older than the window: late all the same
    assert node.drops.as_dict() == {"late": 1}


def test_an_inbox_of_another_tick_is_early_or_stale(ex1: Scenario) -> None:
    node, sent = _node(ex1)
    node.on_inbox(_inbox(ex1, 1, 1))
    node.on_inbox(_inbox(ex1, 1, -1))
    assert node.drops.as_dict() == {"early": 1, "stale": 1} and node.inbox is None


# ---- one message per (sender, tick) -----------------------------------------------------------


def test_the_same_datum_again_is_a_duplicate_and_sent_again_is_not_counted(ex1: Scenario) -> None:
    node, _ = _node(ex1)
    node.on_nbr(2, _nbr(ex1, 2, 0, 1.0, seq=0))
    node.on_nbr(2, _nbr(ex1, 2, 0, 1.0, seq=5))  # another seq, the same data
    node.on_nbr(2, _nbr(ex1, 2, 0, 1.0, seq=6, again=True))  # for a neighbour that rejoined
    assert node.drops.as_dict() == {"duplicate": 1}


@pytest.mark.parametrize("when", ["before its tick", "after its tick was computed"])
def test_a_forgery_that_came_first_is_a_conflict_once_the_real_one_comes(
    ex1: Scenario, when: str
) -> None:
    """Emulated links: a forged datum of neighbour 2 for tick 0 arrives first and is used; the
    real one then is a conflict, never a duplicate: the follower tells the world (a conflict
    message naming the key and the tick) and steps no further; the world stops the run."""
    node, sent = _node(ex1)
    node.on_inbox(_inbox(ex1, 1, 0))
    node.on_nbr(2, _nbr(ex1, 2, 0, 1e-3))  # the forgery: 1 mm off
    if when == "after its tick was computed":
        node.on_nbr(3, _nbr(ex1, 3, 0))
        assert len(sent) == 1 and node.core.tick == 1
    node.on_nbr(2, _nbr(ex1, 2, 0, 0.0))  # the real one
    assert node.drops.as_dict() == {"conflict": 1}
    assert node.conflicts == [("agent/2/nbr", 0)]
    msg = decode_out(sent[-1], ex1.dim)
    assert (msg.type, msg.src, msg.key, msg.conflict_tick) == (CONFLICT, 1, "agent/2/nbr", 0)
    node.on_nbr(3, _nbr(ex1, 3, 0))
    node.on_inbox(_inbox(ex1, 1, node.core.tick or 0))
    assert decode_out(sent[-1], ex1.dim).type == CONFLICT  # it computed nothing more
    world, _ = _joined_world(ex1)
    _start_tick(world)
    with pytest.raises(Conflicting, match=r"follower 1 got two different messages on "):
        world.on_out(1, sent[-1])
    with pytest.raises(Conflicting, match=r"agent/2/nbr for tick 0 "):
        world.on_out(1, sent[-1])


def test_with_network_links_a_conflict_is_counted_and_listed(ex1_network: Scenario) -> None:
    sc = ex1_network
    node, sent = _node(sc)
    node.on_inbox(_inbox(sc, 1, 0))
    node.on_nbr(2, _nbr(sc, 2, 0, 1e-3))
    node.on_nbr(3, _nbr(sc, 3, 0))
    node.on_nbr(2, _nbr(sc, 2, 0, 0.0))
    node.on_nbr(2, _nbr(sc, 2, 0, 5.0))
    assert node.drops.as_dict() == {"conflict": 2}
    assert node.conflicts == [("agent/2/nbr", 0), ("agent/2/nbr", 0)]
    assert [decode_out(p, sc.dim).type for p in sent] == ["out"]  # it goes on
    world, _ = _joined_world(sc)
    world.byes["agent/1"] = {"conflicts": [list(c) for c in node.conflicts]}
    assert world.counters()["conflicts"] == [
        {"receiver": "agent/1", "key": "agent/2/nbr", "tick": 0},
        {"receiver": "agent/1", "key": "agent/2/nbr", "tick": 0},
    ]


def test_a_forged_inbox_is_a_conflict_once_the_real_one_comes(ex1: Scenario) -> None:
    node, sent = _node(ex1)
    real = _inbox(ex1, 1, 0)
    node.on_inbox(_with(real, p=[5.0, 5.0]))
    node.on_inbox(real)
    assert node.drops.as_dict() == {"conflict": 1} and node.conflicts == [("world/to/1", 0)]


def test_a_gate_remembers_memory_ticks_and_forgets_older_ones() -> None:
    drops: list[str] = []
    gate: Gate[tuple[int, int, float]] = Gate(
        {"k": 1},
        lambda p: msgpack.unpackb(p),
        lambda m, _p: (m[0], m[1], m[2], False),
        drops.append,
        behind=1,
        ahead=1,
        memory=4,
    )
    for now in range(20):
        assert accept(gate, "k", msgpack.packb([1, now, 0.0]), now) == [1, now, 0.0]
    assert max(len(gate.seen), 0) <= 2 * gate.memory + 1
    assert accept(gate, "k", msgpack.packb([1, 18, 1.0]), 19) is None  # remembered: conflict
    assert accept(gate, "k", msgpack.packb([1, 2, 1.0]), 19) is None  # forgotten: stale
    assert drops == ["conflict", "stale"]
    with pytest.raises(ValueError, match="fewer than behind"):
        Gate({}, bytes, lambda m, _p: (None, 0, m, False), drops.append, behind=5, memory=4)


# ---- what it costs ----------------------------------------------------------------------------


def per_message_us(sc: Scenario, rounds: int = 20_000) -> tuple[float, float]:
    """The CPU of one neighbour datum through the receive path's checks: (decode alone,
    accept: key, decode, sender, window, memory), in microseconds, best of 3."""
    node, _ = _node(sc)
    gate = node.nbr_gates[2]
    key = node.nbr_keys[2]
    payloads = [_nbr(sc, 2, k) for k in range(rounds)]
    dim = sc.dim

    def decode_only() -> float:
        t0 = time.process_time()
        for payload in payloads:
            decode_nbr(payload, dim)
        return time.process_time() - t0

    def gated() -> float:
        gate.seen.clear()
        gate.pruned = 0
        t0 = time.process_time()
        for k, payload in enumerate(payloads):
            accept(gate, key, payload, k)
        return time.process_time() - t0

    base = min(decode_only() for _ in range(3))
    full = min(gated() for _ in range(3))
    return base / rounds * 1e6, full / rounds * 1e6


def test_the_leaders_clock_passes_the_accept_function(ex1: Scenario) -> None:
    """The leader takes only the world's clock on world/clock, float64 times, ticks from its
    last clock's to LEADER_AHEAD after; a different clock for a tick it has is a conflict."""
    from formation.contract.keys import Keys
    from formation.contract.messages.lockstep import CLOCK_EVERY, LEADER_AHEAD, Clock
    from formation.leader.core import LeaderCore
    from formation.leader.process import LeaderNode

    keys = Keys("unit")
    sent: list[bytes] = []
    node = LeaderNode(LeaderCore(ex1), ex1.run.ticks, sent.append, keys=keys)
    key = keys.world_clock
    clock0 = Clock(0, 0, 0.0).encode()
    node.on_clock(clock0, key)
    assert node.clock == 0 and not node.drops.as_dict()
    c16 = Clock(CLOCK_EVERY, 1, CLOCK_EVERY * ex1.run.dt).encode()
    node.on_clock(c16, keys.at("world/*"))  # a key expression
    node.on_clock(_with(c16, src="leader"), key)  # not the world
    node.on_clock(_with(c16, t=16), key)  # an int
    node.on_clock(_with(c16, t=float("inf")), key)
    node.on_clock(Clock(LEADER_AHEAD + 1, 1, 0.33).encode(), key)  # beyond the window
    assert node.clock == 0, "a bad clock moved the leader"
    node.on_clock(c16, key)
    assert node.clock == CLOCK_EVERY
    node.on_clock(_with(c16, seq=7), key)  # the same clock again
    node.on_clock(clock0, key)  # an old one again: a duplicate still
    node.on_clock(Clock(5, 9, 0.05).encode(), key)  # before the window
    node.on_clock(Clock(CLOCK_EVERY, 2, 0.5, end=True).encode(), key)  # a forged end, too late
    assert not node.done and node.clock == CLOCK_EVERY
    assert node.drops.as_dict() == {
        "conflict": 1,
        "duplicate": 2,
        "early": 1,
        "int": 1,
        "key": 1,
        "nonfinite": 1,
        "sender": 1,
        "stale": 1,
    }
    assert node.conflicts == [["world/clock", CLOCK_EVERY]]


def test_the_checks_cost_a_message_little(ex1: Scenario) -> None:
    """docs/benchmarks.md quotes these figures (``python -m tests.test_accept`` prints them).
    The bound is loose: a loaded 2-core machine; the checks beyond decoding cost ~1 us here."""
    decode, full = per_message_us(ex1, 5_000)
    assert full - decode < 25.0, (decode, full)


if __name__ == "__main__":
    for name in ("paper-example-1", "paper-example-2"):
        decode, full = per_message_us(load_scenario(name, ["run.T=1"]))
        print(
            f"{name}: decode {decode:.2f} us, accept (with decode) {full:.2f} us, "
            f"the checks {full - decode:.2f} us a message"
        )


def test_the_recorders_gate_keeps_a_strangers_keys_and_senders_out_of_its_books(
    tmp_path: Any,
) -> None:
    """The recorder (``recorder/intake.py``): a key expression or a key of no process is not
    written; a message of another sender, or undecodable, on a key of the run is written (the
    evidence) but kept out of the books; two different byes of one sender are a conflict."""
    from formation.analysis.logfile import open_log
    from formation.contract.keys import Keys
    from formation.contract.messages.control import Bye, Event
    from formation.recorder.core import RecorderCore

    sc = load_scenario("paper-example-1", ["run.T=0.05"])
    keys = Keys("unit")
    core = RecorderCore(keys, sc, out=tmp_path / "run.mcap", direct=False)
    core.start_metadata()
    bye = Bye(5, 0, 3, {"sent_by_key": {"agent/3/out": 4}}).encode()
    core.on_sample(keys.at("bye/*"), bye)  # a key expression
    core.on_sample(keys.at("**"), bye)
    core.on_sample(keys.at("bye/stranger"), Bye(5, 0, "stranger", {}).encode())  # no process
    core.on_sample(keys.agent_out(3), bye)  # relayed, not subscribed to: not this input
    core.on_sample(keys.bye("agent", 3), _with(bye, src=2))  # another sender
    core.on_sample(keys.events, b"\xc1 not msgpack")
    core.on_sample(keys.events, Event(0, 0, "join", followers=(1, 2, 3, 4, 5)).encode())
    core.on_sample(keys.bye("world"), Bye(5, 0, "world", {"sent_by_key": {"events": 1}}).encode())
    core.on_sample(keys.bye("world"), Bye(5, 0, "world", {"sent_by_key": {"events": 9}}).encode())
    summary = core.summary()
    assert summary["dropped_by_cause"] == {
        "conflict": 1,
        "key": 4,
        "sender": 1,
        "undecodable": 1,
    }
    assert "agent/3" not in summary["byes"]  # the other sender's bye: no books
    assert summary["lost_by_key"] == {"events": 8}  # the larger claim of the two byes
    assert any("bye/world: two different byes" in u for u in summary["unverified"])
    core.finish()
    topics = {c.topic for c in open_log(tmp_path / "run.mcap").run_channels}
    assert topics == {keys.bye("agent", 3), keys.events, keys.bye("world")}, topics
