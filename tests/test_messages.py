"""The messages' codecs (``contract/messages/``): every record goes to the wire and back unchanged,
and its bytes are exactly the msgpack map the wire has always held (field names and their order,
header first), computed here from that map; a malformed field is a MessageError, never anything
else. In-process only."""

from __future__ import annotations

import json
from typing import Any

import msgpack
import numpy as np
import pytest

from formation.contract import keys as keynames
from formation.contract.fingerprint import PlatformInfo
from formation.contract.keys import PUBLISHES, Keys, follower_publishes
from formation.contract.messages.control import (
    Builds,
    Bye,
    Event,
    Fault,
    FaultDone,
    Heartbeat,
    ProcessBuild,
    Progress,
    ScenarioReply,
)
from formation.contract.messages.lockstep import (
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
    encode_stall,
)
from formation.contract.messages.recording import Relay, WorldState
from formation.contract.messages.wire import LOG_VERSIONS, SCHEMA_VERSION, MessageError
from formation.contract.version import BuildInfo

pytestmark = pytest.mark.fast


def wire(kind: str, k: int, seq: int, src: str | int, **fields: Any) -> bytes:
    """The bytes the wire holds: the header, then the fields in their order."""
    head = {"ver": SCHEMA_VERSION, "type": kind, "k": k, "seq": seq, "src": src}
    return msgpack.packb({**head, **fields}, use_bin_type=True)


def with_field(payload: bytes, **fields: Any) -> bytes:
    obj = msgpack.unpackb(payload, raw=False)
    obj.update(fields)
    return msgpack.packb(obj, use_bin_type=True)


BUILD = BuildInfo("0.1.0", "0123456789abcdef0123456789abcdef01234567", "fedcba9876543210")
PLATFORM = PlatformInfo(
    "x86_64", "avx avx2 fma", "glibc 2.36", "CPython 3.11.7", "2.4.6", "c4d59ded0c17df26"
)

# (record, the map the wire holds for it): one of each message of the control plane and the
# recording, with every optional field both absent and present.
RECORDS: list[tuple[Any, bytes]] = [
    (Clock(16, 1, 0.16), wire("clock", 16, 1, "world", t=0.16, end=False)),
    (Clock(400, 25, 4.0, end=True), wire("clock", 400, 25, "world", t=4.0, end=True)),
    (Progress(7, 3, 400, 0.25), wire("progress", 7, 3, "world", ticks=400, wall=0.25)),
    (
        Event(0, 0, "join", followers=(1, 2, 3)),
        wire("event", 0, 0, "world", event="join", followers=[1, 2, 3]),
    ),
    (
        Event(7, 1, "lost", follower=3, cause="killed (fault)"),
        wire("event", 7, 1, "world", event="lost", follower=3, cause="killed (fault)"),
    ),
    (Event(9, 2, "rejoin", follower=3), wire("event", 9, 2, "world", event="rejoin", follower=3)),
    (Event(400, 3, "end"), wire("event", 400, 3, "world", event="end")),
    (
        Event(12, 1, "abort", follower=2, cause="gone"),
        wire("event", 12, 1, "world", event="abort", follower=2, cause="gone"),
    ),
    (
        Event(12, 1, "abort", receiver=4, senders=(5, 6), cause="the path 5 -> 4 failed"),
        wire(
            "event",
            12,
            1,
            "world",
            event="abort",
            receiver=4,
            senders=[5, 6],
            cause="the path 5 -> 4 failed",
        ),
    ),
    (
        Event(3, 1, "abort", role="leader", cause="the leader left"),
        wire("event", 3, 1, "world", event="abort", role="leader", cause="the leader left"),
    ),
    (
        Fault(25, 0, "freeze", "agent", 3, 1.5),
        wire("fault", 25, 0, "world", action="freeze", role="agent", follower=3, duration=1.5),
    ),
    (
        Fault(30, 1, "kill", "leader", None, 0.0),
        wire("fault", 30, 1, "world", action="kill", role="leader", follower=None, duration=0.0),
    ),
    (
        FaultDone(25, 0, "freeze", "agent", 3, True),
        wire(
            "fault_done",
            25,
            0,
            "orchestrator",
            action="freeze",
            role="agent",
            follower=3,
            ok=True,
            detail="",
        ),
    ),
    (
        FaultDone(40, 1, "restart", "agent", None, False, "a restart names a follower"),
        wire(
            "fault_done",
            40,
            1,
            "orchestrator",
            action="restart",
            role="agent",
            follower=None,
            ok=False,
            detail="a restart names a follower",
        ),
    ),
    (Heartbeat(93, 930, "world"), wire("heartbeat", 93, 930, "world")),
    (
        Bye(400, 5, 3, {"dropped": {"tick": 1}, "sent_by_key": {"agent/3/out": 401}}),
        wire(
            "bye", 400, 5, 3, counters={"dropped": {"tick": 1}, "sent_by_key": {"agent/3/out": 401}}
        ),
    ),
    (Bye(400, 0, "leader", {"sent": 26}), wire("bye", 400, 0, "leader", counters={"sent": 26})),
    (
        Builds(
            0,
            1,
            {
                "orchestrator": ProcessBuild(BUILD, "lab1", "on this host"),
                "agent 3": ProcessBuild(BUILD, "lab2", "on lab2 (10.0.0.2)", 4242),
            },
        ),
        wire(
            "builds",
            0,
            1,
            "orchestrator",
            builds={
                "orchestrator": {**BUILD.as_dict(), "host": "lab1", "where": "on this host"},
                "agent 3": {
                    **BUILD.as_dict(),
                    "host": "lab2",
                    "pid": 4242,
                    "where": "on lab2 (10.0.0.2)",
                },
            },
        ),
    ),
    (
        Builds(0, 2, {"world": ProcessBuild(BUILD, "lab1", "on this host")}, {"world": PLATFORM}),
        wire(
            "builds",
            0,
            2,
            "orchestrator",
            builds={"world": {**BUILD.as_dict(), "host": "lab1", "where": "on this host"}},
            platforms={"world": PLATFORM.as_dict()},
        ),
    ),
    (
        ScenarioReply("scenarios/paper-example-1.toml", {"run": {"ticks": 400}}),
        wire(
            "scenario",
            0,
            0,
            "orchestrator",
            source="scenarios/paper-example-1.toml",
            raw={"run": {"ticks": 400}},
        ),
    ),
    (
        Relay(5, 5, (("world/to/1", b"\x81\xa1k\x05"), ("agent/1/out", b"\x80"))),
        wire(
            "relay",
            5,
            5,
            "world",
            msgs=[["world/to/1", b"\x81\xa1k\x05"], ["agent/1/out", b"\x80"]],
        ),
    ),
]


@pytest.mark.parametrize(("record", "expected"), RECORDS, ids=lambda x: type(x).__name__)
def test_a_record_encodes_to_the_wire_s_map_and_decodes_to_itself(
    record: Any, expected: bytes
) -> None:
    assert record.encode() == expected
    assert type(record).decode(expected) == record


def test_the_events_details_are_what_a_run_s_events_list_holds() -> None:
    lost = Event(7, 1, "lost", follower=3, cause="x")
    assert {"k": lost.k, "event": lost.name, **lost.details()} == {
        "k": 7,
        "event": "lost",
        "follower": 3,
        "cause": "x",
    }
    assert Event(0, 0, "join", followers=()).details() == {"followers": []}  # present, if empty
    assert Event(400, 3, "end").details() == {}


def test_a_log_reader_reads_the_events_and_byes_of_version_1() -> None:
    old = with_field(Event(7, 1, "rejoin", follower=3).encode(), ver=1)
    with pytest.raises(MessageError, match="version"):
        Event.decode(old)
    assert Event.decode(old, LOG_VERSIONS) == Event(7, 1, "rejoin", follower=3)
    bye = with_field(Bye(4, 0, "world", {}).encode(), ver=1)
    assert Bye.decode(bye, LOG_VERSIONS) == Bye(4, 0, "world", {})


def test_the_builds_as_the_log_s_metadata_json() -> None:
    """The recorder writes each build's map as JSON: the keys it had, pid only when known."""
    builds = {
        "orchestrator": ProcessBuild(BUILD, "lab1", "on this host"),
        "agent 1": ProcessBuild(BUILD, "lab1", "on this host", 17),
    }
    text = json.dumps({n: b.as_dict() for n, b in builds.items()}, sort_keys=True)
    assert json.loads(text) == {
        "orchestrator": {**BUILD.as_dict(), "host": "lab1", "where": "on this host"},
        "agent 1": {**BUILD.as_dict(), "host": "lab1", "pid": 17, "where": "on this host"},
    }


@pytest.mark.parametrize(
    ("payload", "decode"),
    [
        (with_field(Clock(0, 0, 0.0).encode(), end=1), Clock.decode),
        (with_field(Clock(0, 0, 0.0).encode(), t="soon"), Clock.decode),
        (with_field(Clock(0, 0, 0.0).encode(), t=float("inf")), Clock.decode),
        (with_field(Progress(1, 1, 4, 0.1).encode(), ticks="4"), Progress.decode),
        (with_field(Event(0, 0, "end").encode(), event=3), Event.decode),
        (with_field(Event(0, 0, "lost").encode(), follower="3"), Event.decode),
        (with_field(Event(0, 0, "join").encode(), followers=[1, "2"]), Event.decode),
        (with_field(Event(0, 0, "end").encode(), src=5), Event.decode),
        (with_field(Fault(1, 0, "kill", "agent", 2, 0.0).encode(), action="explode"), Fault.decode),
        (with_field(Fault(1, 0, "kill", "agent", 2, 0.0).encode(), follower=True), Fault.decode),
        (with_field(Fault(1, 0, "freeze", "agent", 2, 1.0).encode(), duration=None), Fault.decode),
        (
            with_field(FaultDone(1, 0, "kill", "agent", 2, True).encode(), ok="yes"),
            FaultDone.decode,
        ),
        (with_field(Heartbeat(1, 0, "world").encode(), src=7), Heartbeat.decode),
        (with_field(Bye(1, 0, "leader", {}).encode(), counters=[]), Bye.decode),
        (with_field(Builds(0, 0, {}).encode(), builds={"world": {"version": "x"}}), Builds.decode),
        (with_field(Builds(0, 0, {}).encode(), builds=[]), Builds.decode),
        (with_field(Builds(0, 0, {}).encode(), platforms={"world": {"cpu": 1}}), Builds.decode),
        (with_field(Builds(0, 0, {}).encode(), platforms=[]), Builds.decode),
        (with_field(ScenarioReply("s", {}).encode(), raw=[]), ScenarioReply.decode),
        (with_field(Relay(0, 0, ()).encode(), msgs=[["k", "not bytes"]]), Relay.decode),
        (with_field(Clock(0, 0, 0.0).encode(), type="progress"), Clock.decode),
        (b"\xc1", Heartbeat.decode),
    ],
)
def test_a_malformed_field_is_a_message_error(payload: bytes, decode: Any) -> None:
    with pytest.raises(MessageError):
        decode(payload)


# ---- the lockstep's codecs (functions of plain values: the per-tick path) --------------------


def test_an_inbox_is_the_wire_s_map_with_ca_and_rj() -> None:
    """``ca_rows`` travels as ``ca``, ``rejoined`` as ``rj``, and the optional fields only when
    they are there."""
    box = Inbox(
        k=5,
        seq=5,
        p=[1.0, 2.0],
        v=[0.5, 0.0],
        nbrs=(),
        ca_rows=[[2.0, 0.5, -0.5, 0.1, 0.0]],
        leader=[0.0, 0.0, 1.0, 0.0],
        delayed=((2, 1),),
        links=(0, 2),
        true_p=[1.1, 2.1],
        true_v=[0.4, 0.1],
        noise_p=[0.01, 0.0],
        noise_v=[0.0, -0.01],
        rejoined=(4,),
    )
    fields = {
        "p": [1.0, 2.0],
        "v": [0.5, 0.0],
        "ca": [[2.0, 0.5, -0.5, 0.1, 0.0]],
        "ld": [0.0, 0.0, 1.0, 0.0],
        "ln": [0, 2],
        "dl": [[2, 1]],
        "tp": [1.1, 2.1],
        "tv": [0.4, 0.1],
        "np": [0.01, 0.0],
        "nv": [0.0, -0.01],
        "rj": [4],
    }
    assert encode_inbox(box) == wire("inbox", 5, 5, "world", **fields)
    assert decode_inbox(encode_inbox(box), 2) == box
    plain = Inbox(5, 9, [1.0, 2.0], [0.5, 0.0], (), [], None, links=(0,))
    assert encode_inbox(plain, seq=3) == wire(
        "inbox", 5, 3, "world", p=[1.0, 2.0], v=[0.5, 0.0], ca=[], ld=None, ln=[0]
    )
    assert decode_inbox(encode_inbox(plain), 2).rejoined == ()


def test_an_out_a_hello_a_stall_a_nbr_and_a_leader_are_the_wire_s_maps() -> None:
    u, a, b, p, v = [0.1, 0.2], [1.0, 1.5], [0.0, 0.5], [3.0, 4.0], [0.25, 0.5]
    assert encode_out(4, 5, 3, np.array(u), a, b, p, v, unheard=(2,), gone=(5,)) == wire(
        "out", 4, 5, 3, u=u, p0hat=a, v0hat=b, p=p, v=v, nw=[2], gn=[5]
    )
    assert encode_out(4, 5, 3, u, a, b, p, v) == wire(
        "out", 4, 5, 3, u=u, p0hat=a, v0hat=b, p=p, v=v
    )
    assert encode_hello(0, 0, 3, a, b, 4242) == wire("hello", 0, 0, 3, p0hat=a, v0hat=b, pid=4242)
    stall = encode_stall(7, 8, 3, a, b, [2, 4], 1.0)
    assert stall == wire("stall", 7, 8, 3, p0hat=a, v0hat=b, nw=[2, 4], waited=1.0)
    out = decode_out(stall, 2)
    assert (out.type, out.unheard, out.waited) == (STALL, (2, 4), 1.0)
    assert decode_out(with_field(stall, waited="long"), 2).waited == 0.0  # told in the error only
    assert encode_nbr(3, 2, 5, p, v, a, b, again=True) == wire(
        "nbr", 3, 2, 5, d=[*p, *v, *a, *b], again=True
    )
    nbr = decode_nbr(encode_nbr(3, 2, 5, p, v, a, b), 2)
    assert (nbr.k, nbr.src, nbr.p, nbr.v, nbr.p0hat, nbr.v0hat, nbr.again) == (
        3,
        5,
        p,
        v,
        a,
        b,
        False,
    )
    states = [(a, b, None), (p, v, u)]
    assert encode_leader(16, 1, states) == wire(
        "leader", 16, 1, "leader", p0=[a, p], v0=[b, v], u0=[None, u]
    )
    got = decode_leader(encode_leader(16, 1, states), 2)
    assert [(s.k, s.p0, s.v0, s.u0_prev) for s in got] == [(16, a, b, None), (17, p, v, u)]


def test_a_world_state_is_the_wire_s_map_of_float64_bins() -> None:
    rng = np.random.default_rng(3)
    n, m = 3, 2
    arrays = {name: rng.normal(size=(n, m)) for name in ("p", "v", "p0hat", "v0hat", "u")}
    p0, v0, u0 = rng.normal(size=m), rng.normal(size=m), rng.normal(size=m)
    links = np.array([0, 1, 3], dtype=np.int8)
    up, active = np.array([True, False, True]), np.array([True, True, False])
    st = WorldState(
        9,
        9,
        0.09,
        arrays["p"],
        arrays["v"],
        arrays["p0hat"],
        arrays["v0hat"],
        p0,
        v0,
        links,
        up,
        active,
        arrays["u"],
        u0,
    )

    def f8(a: np.ndarray) -> bytes:
        return a.astype("<f8").tobytes()

    assert st.encode() == wire(
        "state",
        9,
        9,
        "world",
        t=0.09,
        n=n,
        m=m,
        p=f8(arrays["p"]),
        v=f8(arrays["v"]),
        p0hat=f8(arrays["p0hat"]),
        v0hat=f8(arrays["v0hat"]),
        p0=f8(p0),
        v0=f8(v0),
        links=[0, 1, 3],
        leader_up=[True, False, True],
        active=[True, True, False],
        u=f8(arrays["u"]),
        u0=f8(u0),
    )
    back = WorldState.decode(st.encode())
    for name in (
        "p",
        "v",
        "p0hat",
        "v0hat",
        "p0",
        "v0",
        "link_state",
        "leader_up",
        "active",
        "u_prev",
        "u0_prev",
    ):
        assert np.array_equal(getattr(back, name), getattr(st, name)), name
    assert (back.k, back.seq, back.t) == (9, 9, 0.09)
    first = WorldState(
        0,
        0,
        0.0,
        *(arrays[x] for x in ("p", "v", "p0hat", "v0hat")),
        p0,
        v0,
        links,
        up,
        active,
        None,
        None,
    )
    assert msgpack.unpackb(first.encode())["u"] is None
    assert WorldState.decode(first.encode()).u_prev is None


# ---- keys ------------------------------------------------------------------------------------


def test_every_key_of_a_run_is_under_its_prefix_and_spelled_once() -> None:
    keys = Keys("r-1")
    assert keys.world_state == "formation/r-1/world/state"
    assert keys.world_relay == "formation/r-1/world/relay"
    assert keys.scenario == "formation/r-1/scenario"
    assert keys.agent_out(3) == keys.at(keynames.rel_agent_out(3)) == "formation/r-1/agent/3/out"
    assert keys.parse_agent_out("formation/r-1/agent/3/out") == 3
    assert keys.parse_agent_out("formation/r-1/agent/3/nbr", "nbr") == 3
    assert keys.parse_agent_out("formation/r-2/agent/3/out") is None
    assert keys.parse_alive(keys.alive("agent", 4)) == ("agent", 4)
    assert (
        keys.bye_all == "formation/r-1/bye/**" and keys.heartbeat_all == "formation/r-1/heartbeat/*"
    )


def test_what_each_role_publishes_is_the_access_control_s_list() -> None:
    """The access control of a TLS run denies a host what the roles it does not run publish:
    the list it always had."""
    assert PUBLISHES == {
        "world": (
            "world/**",
            "events",
            "faults/request",
            "heartbeat/world",
            "bye/world",
            "alive/world",
        ),
        "orchestrator": ("faults/done", "builds", "bye/orchestrator", "alive/orchestrator"),
        "recorder": ("heartbeat/recorder", "alive/recorder"),
        "leader": ("leader/**", "bye/leader", "alive/leader"),
    }
    assert follower_publishes(3) == (
        "agent/3/**",
        "bye/agent/3",
        "alive/agent/3",
        "failed/agent/3",  # issue 25: a follower started by hand that gives up says so
    )
