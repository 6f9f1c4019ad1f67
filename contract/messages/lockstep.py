"""The lockstep's messages: what travels every tick between the world, the followers and the
leader (``docs/architecture.md``, "One tick").

* ``inbox`` (world -> follower i, ``world/to/<i>``): what is i's own for tick k;
* ``out``, ``hello``, ``stall``, ``conflict`` (follower i -> world, ``agent/<i>/out``): u_i(k)
  and its data of tick k+1; its estimates at the tick it (re)joins; a neighbour's data that never
  came; two different messages for one (sender, tick) (``contract/accept.py``);
* ``nbr`` (follower j -> its graph neighbours, ``agent/<j>/nbr``): its data of a tick;
* ``leader`` (leader -> world, ``leader/state``): its states of ticks k, k+1, ...;
* ``clock`` (world -> leader, ``world/clock``): tick k has started.

A sensed row in a follower's inbox is ``[j, p_j - p_i (m), v_j - v_i (m)]`` flattened. A
neighbour's data reaches a follower on that neighbour's own key (``nbr``), not in the world's
inbox; the inbox says, per graph neighbour, whether the link lets it through
(``contract/radio.py``).

The per-tick codecs are functions of plain values (``encode_out(k, seq, src, u, ...)``) and
their records slot dataclasses, not frozen: they run for every follower at every tick, and a
frozen dataclass of 14 fields costs five times as much to build. The clock, every 16 ticks, is a
frozen record with ``encode``/``decode`` as the control plane's are (``control.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from formation.contract.messages.wire import (
    SCHEMA_VERSION,
    MessageError,
    Vector,
    as_list,
    finite_floats,
    floats_ok,
    follower_ids,
    follower_src,
    header,
    integer,
    optional_vec,
    pack,
    rows,
    unpack,
    vec,
    vector,
    well_formed,
)

if TYPE_CHECKING:  # numpy is not imported by a follower: encoders take its arrays as they come
    import numpy as np
    from numpy.typing import NDArray

    # a vector as an encoder takes it: a list (a follower's) or a numpy array (the world's)
    AnyVector = Vector | NDArray[np.float64]

# The leader runs ahead of the world: it holds the world up to LEADER_AHEAD ticks of its states,
# and the world's clock (every CLOCK_EVERY ticks, and at the end) says when to send more. One
# leader message and one clock per CLOCK_EVERY ticks instead of one each per tick, and the world
# still never waits for the leader (docs/architecture.md).
LEADER_AHEAD = 32
CLOCK_EVERY = 16

# Message types.
INBOX = "inbox"  # world -> follower i: what is i's own for tick k (its sensing, its links' states)
OUT = "out"  # follower i -> world: u_i(k) and its data of tick k+1 (estimates, p, v)
NBR = "nbr"  # follower j -> its graph neighbours: its data of tick k (p, v, p0hat, v0hat)
STALL = "stall"  # follower i -> world (emulated links): a neighbour's data never came; stop the run
HELLO = "hello"  # follower i -> world: its estimates at the tick it (re)joins
# follower i -> world (emulated links): two different messages for one (sender, tick) came in
CONFLICT = "conflict"
LEADER = "leader"  # leader -> world: p0, v0 of ticks k, k+1, ... and the u0 applied before each
CLOCK = "clock"  # world -> leader: tick k has started (every CLOCK_EVERY ticks: send what is due)


# --------------------------------------------------------------------------------------------
# world -> follower i
# --------------------------------------------------------------------------------------------


@dataclass(slots=True)
class Inbox:
    """What follower i receives from the world for tick k, and (``nbrs``) what reached its law.

    On the wire (world -> i): ``p``, ``v``, its sensed state; ``ca_rows`` (wire ``ca``), its
    sensing for collision avoidance: rows [j, p_j - p_i, v_j - v_i] of the agents within r_bar,
    sorted by j; ``leader``: [p0, v0] or None; ``links``:
    one code per graph neighbour of i, in id order (``contract/radio.py``: 0 the neighbour's data
    reaches the law, else why not); ``delayed``: (j, n) for each neighbour whose data of tick
    k - n reaches it (a delayed link, code 0). With noise on: ``true_p``, ``true_v``, i's true
    state at tick k (noise at tick k), and ``noise_p``, ``noise_v``, the noise already drawn for
    its tick k+1 sensing (noise at tick k + 1): what i needs to report its tick k+1 state to its
    neighbours as they would sense it (docs/architecture.md); the law never reads them.
    ``rejoined`` (wire ``rj``): i's graph neighbours that rejoin the run at this tick (new
    processes, which need i's data of the tick once more).

    ``nbrs`` is never on the wire: the receiver's radio (``agent/radio.py``) fills it with the
    rows [j, p, v, p0hat, v0hat] of the neighbours' data that reached the law, sorted by j.
    """

    k: int
    seq: int
    p: Vector
    v: Vector
    nbrs: Sequence[Vector]
    ca_rows: Sequence[Vector]
    leader: Vector | None
    delayed: tuple[tuple[int, int], ...] = ()
    links: tuple[int, ...] = ()
    true_p: Vector | None = None
    true_v: Vector | None = None
    noise_p: Vector | None = None
    noise_v: Vector | None = None
    rejoined: tuple[int, ...] = ()


def heard_inbox(box: Inbox, nbrs: Sequence[Vector], delayed: tuple[tuple[int, int], ...]) -> Inbox:
    """``box`` with the neighbour rows that reached the law (``dataclasses.replace``, without its
    per-call field introspection: it runs once a tick on every follower)."""
    return Inbox(
        box.k,
        box.seq,
        box.p,
        box.v,
        nbrs,
        box.ca_rows,
        box.leader,
        delayed,
        box.links,
        box.true_p,
        box.true_v,
        box.noise_p,
        box.noise_v,
        box.rejoined,
    )


def encode_inbox(box: Inbox, seq: int | None = None) -> bytes:
    """The wire form of an inbox (``seq``: the message number, default ``box.seq``)."""
    msg: dict[str, Any] = {  # the header's fields first, as header() orders them
        "ver": SCHEMA_VERSION,
        "type": INBOX,
        "k": box.k,
        "seq": box.seq if seq is None else seq,
        "src": "world",
        "p": as_list(box.p),
        "v": as_list(box.v),
        "ca": box.ca_rows,
        "ld": box.leader,
        "ln": list(box.links),
    }
    if box.delayed:
        msg["dl"] = [list(pair) for pair in box.delayed]
    if box.true_p is not None:
        msg["tp"], msg["tv"] = as_list(box.true_p), as_list(box.true_v)
    if box.noise_p is not None:
        msg["np"], msg["nv"] = as_list(box.noise_p), as_list(box.noise_v)
    if box.rejoined:
        msg["rj"] = list(box.rejoined)
    return pack(msg)


def decode_inbox(payload: bytes, dim: int) -> Inbox:
    """An inbox, every field checked (``MessageError`` by cause). The inbox of a run without
    noise, delays or rejoins takes a quick path (:func:`wire.well_formed`): the same checks
    inline, the same result; any other goes the checked way."""
    obj = well_formed(payload, INBOX)
    if obj is not None:
        p, v, ca, ld, ln = obj.get("p"), obj.get("v"), obj.get("ca"), obj.get("ld"), obj.get("ln")
        if (
            floats_ok(p, dim)
            and floats_ok(v, dim)
            and (ld is None or floats_ok(ld, 2 * dim))
            and type(ln) is list
            and _link_codes_ok(ln)
            and type(ca) is list
            and _rows_ok(ca, 1 + 2 * dim)
            and obj.get("dl") is None
            and obj.get("tp") is None
            and obj.get("tv") is None
            and obj.get("np") is None
            and obj.get("nv") is None
            and "rj" not in obj
        ):
            return Inbox(obj["k"], obj["seq"], p, v, (), ca, ld, (), tuple(ln))
    return _decode_inbox_checked(payload, dim)


def _link_codes_ok(links: list[Any]) -> bool:
    for c in links:
        if type(c) is not int or not 0 <= c <= 4:
            return False
    return True


def _rows_ok(value: list[Any], width: int) -> bool:
    for row in value:
        if not floats_ok(row, width):
            return False
    return True


def _decode_inbox_checked(payload: bytes, dim: int) -> Inbox:
    obj = unpack(payload, INBOX)
    leader_raw = obj.get("ld")
    leader = None
    if leader_raw is not None:
        leader = vec(obj, "ld", 2 * dim)
    delayed = obj.get("dl")
    if delayed is None:
        pairs: tuple[tuple[int, int], ...] = ()
    elif type(delayed) is list and all(
        type(x) is list and len(x) == 2 and type(x[0]) is int and type(x[1]) is int for x in delayed
    ):
        pairs = tuple((x[0], x[1]) for x in delayed)
    else:
        raise MessageError("malformed", "field 'dl' is not a list of [id, ticks] pairs")
    links = obj.get("ln")
    if type(links) is not list or not all(type(c) is int and 0 <= c <= 4 for c in links):
        raise MessageError("malformed", "field 'ln' is not a list of link codes 0..4")
    true_p, true_v = optional_vec(obj, "tp", dim), optional_vec(obj, "tv", dim)
    noise_p, noise_v = optional_vec(obj, "np", dim), optional_vec(obj, "nv", dim)
    if (true_p is None) != (true_v is None) or (noise_p is None) != (noise_v is None):
        raise MessageError("malformed", "fields 'tp'/'tv' or 'np'/'nv' come in pairs")
    return Inbox(
        obj["k"],
        obj["seq"],
        vec(obj, "p", dim),
        vec(obj, "v", dim),
        (),
        rows(obj, "ca", 1 + 2 * dim),
        leader,
        pairs,
        tuple(links),
        true_p,
        true_v,
        noise_p,
        noise_v,
        follower_ids(obj, "rj"),
    )


# --------------------------------------------------------------------------------------------
# follower i -> world
# --------------------------------------------------------------------------------------------


@dataclass(slots=True)
class Out:
    """Follower i's answer for tick k: u_i(k) and its data of tick k+1 (p0hat, v0hat, and p, v as
    its neighbours get them), and the neighbours whose data its law went without although the
    inbox let it through: ``unheard`` (network links: it had not arrived in time) and ``gone``
    (the neighbour's process left while it waited: a follower killed in the middle of its first
    tick, before it could send its data).

    A HELLO has no ``u`` (nor ``p``, ``v``) and carries the estimates for the tick the follower
    (re)joins at. A STALL (emulated links) says which neighbours' data of tick k never came
    (``unheard``) after how long it waited for them (``waited``, seconds): the world stops the
    run naming those paths. A CONFLICT (emulated links) says that two different messages came
    for one (sender, tick): on ``key`` (relative to the run's prefix, e.g. ``agent/2/nbr``) for
    tick ``conflict_tick``; the world stops the run naming them.
    """

    type: str
    k: int
    seq: int
    src: int
    u: Vector | None
    p0hat: Vector
    v0hat: Vector
    p: Vector | None = None
    v: Vector | None = None
    unheard: tuple[int, ...] = ()
    gone: tuple[int, ...] = ()
    waited: float = 0.0
    key: str = ""
    conflict_tick: int = -1


def encode_out(
    k: int,
    seq: int,
    src: int,
    u: AnyVector,
    p0hat: AnyVector,
    v0hat: AnyVector,
    p: AnyVector,
    v: AnyVector,
    unheard: Sequence[int] = (),
    gone: Sequence[int] = (),
) -> bytes:
    msg = {  # the header's fields first, as header() orders them (the bytes are the same)
        "ver": SCHEMA_VERSION,
        "type": OUT,
        "k": k,
        "seq": seq,
        "src": src,
        "u": as_list(u),
        "p0hat": as_list(p0hat),
        "v0hat": as_list(v0hat),
        "p": as_list(p),
        "v": as_list(v),
    }
    if unheard:
        msg["nw"] = list(unheard)
    if gone:
        msg["gn"] = list(gone)
    return pack(msg)


def encode_hello(k: int, seq: int, src: int, p0hat: AnyVector, v0hat: AnyVector, pid: int) -> bytes:
    return pack(
        {
            **header(HELLO, k, seq, src),
            "p0hat": as_list(p0hat),
            "v0hat": as_list(v0hat),
            "pid": pid,
        }
    )


def encode_stall(
    k: int,
    seq: int,
    src: int,
    p0hat: AnyVector,
    v0hat: AnyVector,
    missing: Sequence[int],
    waited_s: float,
) -> bytes:
    return pack(
        {
            **header(STALL, k, seq, src),
            "p0hat": as_list(p0hat),
            "v0hat": as_list(v0hat),
            "nw": list(missing),
            "waited": waited_s,
        }
    )


def encode_conflict(
    k: int, seq: int, src: int, p0hat: AnyVector, v0hat: AnyVector, key: str, tick: int
) -> bytes:
    """Two different messages on ``key`` (relative) for ``tick``: the run must stop."""
    return pack(
        {
            **header(CONFLICT, k, seq, src),
            "p0hat": as_list(p0hat),
            "v0hat": as_list(v0hat),
            "key": key,
            "ck": tick,
        }
    )


_OUT_TYPES = (OUT, HELLO, STALL, CONFLICT)


def decode_out(payload: bytes, dim: int) -> Out:
    """An out, hello, stall or conflict, every field checked (``MessageError`` by cause). An
    out that names no neighbour (``nw``, ``gn``) takes a quick path (:func:`wire.well_formed`):
    the same checks inline, the same result; any other goes the checked way."""
    obj = well_formed(payload, OUT)
    if obj is not None:
        src, u, a, b = obj.get("src"), obj.get("u"), obj.get("p0hat"), obj.get("v0hat")
        p, v = obj.get("p"), obj.get("v")
        if (
            type(src) is int
            and floats_ok(u, dim)
            and floats_ok(a, dim)
            and floats_ok(b, dim)
            and floats_ok(p, dim)
            and floats_ok(v, dim)
            and "nw" not in obj
            and "gn" not in obj
        ):
            return Out(OUT, obj["k"], obj["seq"], src, u, a, b, p, v)
    return _decode_out_checked(payload, dim)


def _decode_out_checked(payload: bytes, dim: int) -> Out:
    obj = unpack(payload, _OUT_TYPES)
    src = follower_src(obj)
    kind = obj["type"]
    if kind == OUT:
        return Out(
            kind,
            obj["k"],
            obj["seq"],
            src,
            vec(obj, "u", dim),
            vec(obj, "p0hat", dim),
            vec(obj, "v0hat", dim),
            vec(obj, "p", dim),
            vec(obj, "v", dim),
            follower_ids(obj, "nw"),
            follower_ids(obj, "gn"),
        )
    return Out(
        kind,
        obj["k"],
        obj["seq"],
        src,
        None,
        vec(obj, "p0hat", dim),
        vec(obj, "v0hat", dim),
        unheard=follower_ids(obj, "nw"),
        waited=_waited(obj) if kind == STALL else 0.0,
        key=_text(obj, "key") if kind == CONFLICT else "",
        conflict_tick=integer(obj, "ck") if kind == CONFLICT else -1,
    )


def _text(obj: dict[str, Any], name: str) -> str:
    value = obj.get(name)
    if not isinstance(value, str):
        raise MessageError("malformed", f"field {name!r} is not a string")
    return value


def _waited(obj: dict[str, Any]) -> float:
    """A stall's wait in seconds (0 when it does not say: it is only told in the error)."""
    waited = obj.get("waited", 0.0)
    return float(waited) if isinstance(waited, (int, float)) else 0.0


# --------------------------------------------------------------------------------------------
# follower j -> its graph neighbours
# --------------------------------------------------------------------------------------------


@dataclass(slots=True)
class NbrData:
    """Follower j's data of tick k as its neighbours get it: its sensed p, v (noise included) and
    its estimates p0hat, v0hat. Sent with its out of tick k - 1 (or, at tick 0 and at a rejoin,
    as soon as its inbox of tick k arrives)."""

    k: int
    seq: int
    src: int
    p: Vector
    v: Vector
    p0hat: Vector
    v0hat: Vector
    again: bool = False  # sent again, for a neighbour that rejoined: the others have it already

    def row(self) -> list[float]:
        """[j, p, v, p0hat, v0hat]: the row the law takes (``agent/core.py``)."""
        return [float(self.src), *self.p, *self.v, *self.p0hat, *self.v0hat]


def encode_nbr(
    k: int,
    seq: int,
    src: int,
    p: Vector,
    v: Vector,
    p0hat: Vector,
    v0hat: Vector,
    again: bool = False,
) -> bytes:
    """``d``: p, v, p0hat, v0hat in one vector of 4 m floats (one check on the way in)."""
    msg = {  # the header's fields first, as header() orders them (the bytes are the same)
        "ver": SCHEMA_VERSION,
        "type": NBR,
        "k": k,
        "seq": seq,
        "src": src,
        "d": [*as_list(p), *as_list(v), *as_list(p0hat), *as_list(v0hat)],
    }
    if again:
        msg["again"] = True
    return pack(msg)


def decode_nbr(payload: bytes, dim: int) -> NbrData:
    """A neighbour's data, every field checked (``MessageError`` by cause): a quick path
    (:func:`wire.well_formed`), the same checks inline, then the checked way for anything else."""
    obj = well_formed(payload, NBR)
    if obj is not None:
        src, d = obj.get("src"), obj.get("d")
        if type(src) is int and floats_ok(d, 4 * dim):
            return _nbr(obj, src, d, dim)
    return _decode_nbr_checked(payload, dim)


def _decode_nbr_checked(payload: bytes, dim: int) -> NbrData:
    obj = unpack(payload, NBR)
    return _nbr(obj, follower_src(obj), vec(obj, "d", 4 * dim), dim)


def _nbr(obj: dict[str, Any], src: int, d: list[float], dim: int) -> NbrData:
    """The datum of a checked map: ``d`` is p, v, p0hat, v0hat of ``dim`` floats each."""
    return NbrData(
        obj["k"],
        obj["seq"],
        src,
        d[:dim],
        d[dim : 2 * dim],
        d[2 * dim : 3 * dim],
        d[3 * dim :],
        obj.get("again") is True,
    )


# --------------------------------------------------------------------------------------------
# leader, clock, progress, events, bye
# --------------------------------------------------------------------------------------------


@dataclass(slots=True)
class LeaderState:
    """p0, v0 at tick k, and u0 applied over tick k-1 (None at tick 0)."""

    k: int
    seq: int
    p0: Vector
    v0: Vector
    u0_prev: Vector | None


def encode_leader(
    k: int, seq: int, states: Sequence[tuple[AnyVector, AnyVector, AnyVector | None]]
) -> bytes:
    """The leader's states of ticks k, k+1, ..., one (p0, v0, u0_prev) per tick, in one message."""
    return pack(
        {
            **header(LEADER, k, seq, "leader"),
            "p0": [as_list(p0) for p0, _, _ in states],
            "v0": [as_list(v0) for _, v0, _ in states],
            "u0": [None if u0 is None else as_list(u0) for _, _, u0 in states],
        }
    )


def decode_leader(payload: bytes, dim: int) -> list[LeaderState]:
    """The states of ticks k, k+1, ... that one leader message carries (at least one)."""
    obj = unpack(payload, LEADER)
    p0s, v0s, u0s = obj.get("p0"), obj.get("v0"), obj.get("u0")
    if not (
        type(p0s) is list
        and type(v0s) is list
        and type(u0s) is list
        and p0s
        and len(p0s) == len(v0s) == len(u0s)
    ):
        raise MessageError(
            "malformed", "fields 'p0', 'v0', 'u0' are not equal, non-empty lists of states"
        )
    k, seq = obj["k"], obj["seq"]
    out = []
    for j, (p0, v0, u0) in enumerate(zip(p0s, v0s, u0s, strict=False)):
        out.append(
            LeaderState(
                k=k + j,
                seq=seq,
                p0=vector(p0, "p0", dim),
                v0=vector(v0, "v0", dim),
                u0_prev=None if u0 is None else vector(u0, "u0", dim),
            )
        )
    return out


# --------------------------------------------------------------------------------------------
# world -> leader
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Clock:
    """Tick k has started at time ``t`` = k dt (every CLOCK_EVERY ticks: the leader sends what is
    due); ``end``: the run's last tick, the leader may leave."""

    k: int
    seq: int
    t: float
    end: bool = False
    src: Any = "world"  # as it came (the leader's gate checks it is the world)

    def encode(self) -> bytes:
        msg = header(CLOCK, self.k, self.seq, self.src)
        msg["t"] = self.t
        msg["end"] = self.end
        return pack(msg)

    @staticmethod
    def decode(payload: bytes) -> Clock:
        obj = unpack(payload, CLOCK)
        end = obj.get("end")
        if not isinstance(end, bool):
            raise MessageError("malformed", "field 'end' is not a boolean")
        (t,) = finite_floats([obj.get("t")], "t")  # a float64, as the world sends it
        return Clock(obj["k"], obj["seq"], t, end, obj.get("src"))
