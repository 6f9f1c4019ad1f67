"""Every message type of a run: msgpack maps with a schema version, a type, a tick and a
per-publisher sequence number. Encoders take plain values; decoders check everything and raise
:class:`MessageError` (never anything else) so a receiver can drop and count a bad message.

Common fields: ``ver`` (schema version), ``type``, ``k`` (the tick it belongs to), ``seq``
(the publisher's message number, from 0), ``src`` (the sender: a follower id, or a role).

Vectors are lists of m float64 (msgpack float 64: exact). A sensed row in a follower's inbox is
``[j, p_j - p_i (m), v_j - v_i (m)]`` flattened. A neighbour's data reaches a follower on that
neighbour's own key (``nbr``, ``agent/<j>/nbr``), not in the world's inbox; the inbox says, per
graph neighbour, whether the link lets it through (``contract/radio.py``, docs/architecture.md).

Schema version 2 (issue 13): the inbox lost its neighbour rows (``nb``) and gained the link codes
(``ln``) and, with noise on, the follower's true state and its next tick's noise (``tp``, ``tv``,
``np``, ``nv``); an out carries the follower's data of tick k + 1 (``p``, ``v``) and, with
network links, the neighbours it did not hear (``nw``); new types ``nbr`` and ``stall``. Logs of
version 1 are read by ``formation report`` and ``formation info`` (their world states, events and
byes are the same) and refused by ``formation replay --verify`` (``LOG_VERSIONS``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import msgpack

if TYPE_CHECKING:  # numpy is imported where it is used (world state), not by a follower
    import numpy as np
    from numpy.typing import NDArray

    Array = NDArray[np.float64]

Vector = Sequence[float]

SCHEMA_VERSION = 2
# Versions whose world states, events and byes a log reader still decodes (unchanged since 1).
LOG_VERSIONS = (1, 2)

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
LEADER = "leader"  # leader -> world: p0, v0 of ticks k, k+1, ... and the u0 applied before each
CLOCK = "clock"  # world -> leader: tick k has started (every CLOCK_EVERY ticks: send what is due)
PROGRESS = "progress"  # world -> orchestrator: a few times a second
EVENT = "event"  # world / orchestrator -> all: join, loss, rejoin, end, fault
BYE = "bye"  # any process -> world at the end: its counters
FAULT = "fault"  # world -> orchestrator: execute a process fault (kill, freeze, restart) now
FAULT_DONE = "fault_done"  # orchestrator -> world: done (or not, with why)
HEARTBEAT = "heartbeat"  # world / recorder -> orchestrator: my loop runs (every HEARTBEAT_S)
BUILDS = "builds"  # orchestrator -> recorder: every process's build, checked at join (contract/version.py)


class MessageError(Exception):
    """A payload that is not a valid message of the expected type; ``cause`` is a short tag."""

    def __init__(self, cause: str, detail: str) -> None:
        self.cause = cause
        super().__init__(f"{cause}: {detail}")


def _list(x: Any) -> list[float]:
    """A vector as the list msgpack packs (lists pass as they are; numpy arrays, tuples convert)."""
    if type(x) is list:
        return x
    tolist = getattr(x, "tolist", None)
    return tolist() if tolist is not None else [float(c) for c in x]


def pack(obj: dict[str, Any]) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def unpack(
    payload: bytes,
    expected_type: str | tuple[str, ...],
    versions: tuple[int, ...] = (SCHEMA_VERSION,),
) -> dict[str, Any]:
    """Decode and check the envelope (version, type, tick, seq); ``versions``: the schema
    versions accepted (a log reader passes ``LOG_VERSIONS`` for the messages that never changed)."""
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception as exc:  # noqa: BLE001  (msgpack raises several types for garbage)
        raise MessageError("undecodable", f"not msgpack ({type(exc).__name__})") from None
    if not isinstance(obj, dict):
        raise MessageError("malformed", f"expected a map, got {type(obj).__name__}")
    ver = obj.get("ver")
    if type(ver) is not int or ver not in versions:
        raise MessageError(
            "version", f"schema version {ver!r}, expected {'/'.join(map(str, versions))}"
        )
    kind = obj.get("type")
    if kind != expected_type and (type(expected_type) is str or kind not in expected_type):
        kinds = (expected_type,) if isinstance(expected_type, str) else expected_type
        raise MessageError("malformed", f"type {kind!r}, expected {'/'.join(kinds)}")
    if type(obj.get("k")) is not int:  # (bool is not int here: type(True) is bool)
        raise MessageError("malformed", "field 'k' is not an integer")
    if type(obj.get("seq")) is not int:
        raise MessageError("malformed", "field 'seq' is not an integer")
    return obj


def _finite_floats(value: list[Any], name: str) -> list[float]:
    """The items of a decoded list as floats, or MessageError (booleans, strings, NaN, inf)."""
    for x in value:
        # Fast path: msgpack float64s, all finite (x - x is 0.0 only for a finite x).
        if type(x) is not float or x - x != 0.0:
            break
    else:
        return value
    out = []
    for x in value:
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise MessageError("malformed", f"field {name!r} holds non-numbers")
        try:
            f = float(x)
        except OverflowError:
            raise MessageError("malformed", f"field {name!r} is not finite") from None
        if not math.isfinite(f):
            raise MessageError("malformed", f"field {name!r} is not finite")
        out.append(f)
    return out


def vec(obj: dict[str, Any], name: str, dim: int) -> list[float]:
    """A vector of dim finite floats from field ``name`` (a list: no numpy on the hot path)."""
    return _vector(obj.get(name), name, dim)


def _vector(value: Any, name: str, dim: int) -> list[float]:
    """``value`` as a vector of dim finite floats (``name`` says which field, for the error)."""
    if type(value) is not list or len(value) != dim:
        raise MessageError("malformed", f"field {name!r} is not a vector of {dim} numbers")
    return _finite_floats(value, name)


def rows(obj: dict[str, Any], name: str, width: int) -> list[list[float]]:
    """A list of rows of ``width`` finite floats each from field ``name``."""
    value = obj.get(name)
    if type(value) is not list:
        raise MessageError("malformed", f"field {name!r} is not a list of rows")
    out = value
    for r, row in enumerate(value):
        if type(row) is not list or len(row) != width:
            raise MessageError("malformed", f"field {name!r} rows are not lists of width {width}")
        checked = _finite_floats(row, name)
        if checked is not row:
            if out is value:
                out = list(value)
            out[r] = checked
    return out


# --------------------------------------------------------------------------------------------
# world -> follower i
# --------------------------------------------------------------------------------------------


@dataclass(slots=True)
class Inbox:
    """What follower i receives from the world for tick k, and (``nbrs``) what reached its law.

    On the wire (world -> i): ``p``, ``v``, its sensed state; ``sensed`` rows [j, p_j - p_i,
    v_j - v_i] of the agents within r_bar, sorted by j; ``leader``: [p0, v0] or None; ``links``:
    one code per graph neighbour of i, in id order (``contract/radio.py``: 0 the neighbour's data
    reaches the law, else why not); ``delayed``: (j, n) for each neighbour whose data of tick
    k - n reaches it (a delayed link, code 0). With noise on: ``true_p``, ``true_v``, i's true
    state at tick k (noise at tick k), and ``noise_p``, ``noise_v``, the noise already drawn for
    its tick k+1 sensing (noise at tick k + 1): what i needs to report its tick k+1 state to its
    neighbours as they would sense it (docs/architecture.md); the law never reads them.

    ``nbrs`` is never on the wire: the receiver's radio (``agent/radio.py``) fills it with the
    rows [j, p, v, p0hat, v0hat] of the neighbours' data that reached the law, sorted by j.
    """

    k: int
    seq: int
    p: Vector
    v: Vector
    nbrs: Sequence[Vector]
    sensed: Sequence[Vector]
    leader: Vector | None
    delayed: tuple[tuple[int, int], ...] = ()
    links: tuple[int, ...] = ()
    true_p: Vector | None = None
    true_v: Vector | None = None
    noise_p: Vector | None = None
    noise_v: Vector | None = None
    fresh: tuple[int, ...] = ()


def heard_inbox(box: Inbox, nbrs: Sequence[Vector], delayed: tuple[tuple[int, int], ...]) -> Inbox:
    """``box`` with the neighbour rows that reached the law (``dataclasses.replace``, without its
    per-call field introspection: it runs once a tick on every follower)."""
    return Inbox(
        box.k,
        box.seq,
        box.p,
        box.v,
        nbrs,
        box.sensed,
        box.leader,
        delayed,
        box.links,
        box.true_p,
        box.true_v,
        box.noise_p,
        box.noise_v,
        box.fresh,
    )


def encode_inbox(box: Inbox, seq: int | None = None) -> bytes:
    """The wire form of an inbox (``seq``: the message number, default ``box.seq``)."""
    msg: dict[str, Any] = {
        "ver": SCHEMA_VERSION,
        "type": INBOX,
        "k": box.k,
        "seq": box.seq if seq is None else seq,
        "src": "world",
        "p": _list(box.p),
        "v": _list(box.v),
        "ca": box.sensed,
        "ld": box.leader,
        "ln": list(box.links),
    }
    if box.delayed:
        msg["dl"] = [list(pair) for pair in box.delayed]
    if box.true_p is not None:
        msg["tp"], msg["tv"] = _list(box.true_p), _list(box.true_v)
    if box.noise_p is not None:
        msg["np"], msg["nv"] = _list(box.noise_p), _list(box.noise_v)
    if box.fresh:
        msg["rj"] = list(box.fresh)
    return pack(msg)


def _optional(obj: dict[str, Any], name: str, dim: int) -> list[float] | None:
    return None if obj.get(name) is None else vec(obj, name, dim)


def decode_inbox(payload: bytes, dim: int) -> Inbox:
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
    true_p, true_v = _optional(obj, "tp", dim), _optional(obj, "tv", dim)
    noise_p, noise_v = _optional(obj, "np", dim), _optional(obj, "nv", dim)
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
        _ids(obj, "rj"),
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
    (``unheard``): the world stops the run naming those paths.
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


def encode_out(
    k: int,
    seq: int,
    src: int,
    u: Array,
    p0hat: Array,
    v0hat: Array,
    p: Array,
    v: Array,
    unheard: Sequence[int] = (),
    gone: Sequence[int] = (),
) -> bytes:
    msg = {
        "ver": SCHEMA_VERSION,
        "type": OUT,
        "k": k,
        "seq": seq,
        "src": src,
        "u": _list(u),
        "p0hat": _list(p0hat),
        "v0hat": _list(v0hat),
        "p": _list(p),
        "v": _list(v),
    }
    if unheard:
        msg["nw"] = list(unheard)
    if gone:
        msg["gn"] = list(gone)
    return pack(msg)


def encode_hello(k: int, seq: int, src: int, p0hat: Array, v0hat: Array, pid: int) -> bytes:
    return pack(
        {
            "ver": SCHEMA_VERSION,
            "type": HELLO,
            "k": k,
            "seq": seq,
            "src": src,
            "p0hat": _list(p0hat),
            "v0hat": _list(v0hat),
            "pid": pid,
        }
    )


def encode_stall(
    k: int, seq: int, src: int, p0hat: Array, v0hat: Array, missing: Sequence[int], waited_s: float
) -> bytes:
    return pack(
        {
            "ver": SCHEMA_VERSION,
            "type": STALL,
            "k": k,
            "seq": seq,
            "src": src,
            "p0hat": _list(p0hat),
            "v0hat": _list(v0hat),
            "nw": list(missing),
            "waited": waited_s,
        }
    )


_OUT_TYPES = (OUT, HELLO, STALL)


def _src(obj: dict[str, Any]) -> int:
    src = obj.get("src")
    if type(src) is not int:
        raise MessageError("malformed", "field 'src' is not a follower id")
    return src


def _ids(obj: dict[str, Any], name: str) -> tuple[int, ...]:
    value = obj.get(name, [])
    if type(value) is not list or not all(type(x) is int for x in value):
        raise MessageError("malformed", f"field {name!r} is not a list of follower ids")
    return tuple(value)


def decode_out(payload: bytes, dim: int) -> Out:
    obj = unpack(payload, _OUT_TYPES)
    src = _src(obj)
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
            _ids(obj, "nw"),
            _ids(obj, "gn"),
        )
    return Out(
        kind,
        obj["k"],
        obj["seq"],
        src,
        None,
        vec(obj, "p0hat", dim),
        vec(obj, "v0hat", dim),
        unheard=_ids(obj, "nw"),
    )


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
    msg = {
        "ver": SCHEMA_VERSION,
        "type": NBR,
        "k": k,
        "seq": seq,
        "src": src,
        "d": [*_list(p), *_list(v), *_list(p0hat), *_list(v0hat)],
    }
    if again:
        msg["again"] = True
    return pack(msg)


def decode_nbr(payload: bytes, dim: int) -> NbrData:
    obj = unpack(payload, NBR)
    src = _src(obj)
    d = vec(obj, "d", 4 * dim)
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
    k: int, seq: int, states: Sequence[tuple[Vector, Vector, Vector | None]]
) -> bytes:
    """The leader's states of ticks k, k+1, ..., one (p0, v0, u0_prev) per tick, in one message."""
    return pack(
        {
            "ver": SCHEMA_VERSION,
            "type": LEADER,
            "k": k,
            "seq": seq,
            "src": "leader",
            "p0": [_list(p0) for p0, _, _ in states],
            "v0": [_list(v0) for _, v0, _ in states],
            "u0": [None if u0 is None else _list(u0) for _, _, u0 in states],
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
                p0=_vector(p0, "p0", dim),
                v0=_vector(v0, "v0", dim),
                u0_prev=None if u0 is None else _vector(u0, "u0", dim),
            )
        )
    return out


def encode_clock(k: int, seq: int, t: float, end: bool = False) -> bytes:
    return pack(
        {
            "ver": SCHEMA_VERSION,
            "type": CLOCK,
            "k": k,
            "seq": seq,
            "src": "world",
            "t": t,
            "end": end,
        }
    )


def decode_clock(payload: bytes) -> dict[str, Any]:
    obj = unpack(payload, CLOCK)
    if not isinstance(obj.get("end"), bool):
        raise MessageError("malformed", "field 'end' is not a boolean")
    t = obj.get("t")
    if not isinstance(t, (int, float)) or isinstance(t, bool) or not math.isfinite(t):
        raise MessageError("malformed", "field 't' is not a finite number")
    return obj


def encode_progress(k: int, seq: int, ticks: int, wall_s: float) -> bytes:
    return pack(
        {
            "ver": SCHEMA_VERSION,
            "type": PROGRESS,
            "k": k,
            "seq": seq,
            "src": "world",
            "ticks": ticks,
            "wall": wall_s,
        }
    )


def decode_progress(payload: bytes) -> dict[str, Any]:
    return unpack(payload, PROGRESS)


def encode_event(k: int, seq: int, src: str, event: str, **fields: Any) -> bytes:
    return pack(
        {
            "ver": SCHEMA_VERSION,
            "type": EVENT,
            "k": k,
            "seq": seq,
            "src": src,
            "event": event,
            **fields,
        }
    )


def decode_event(payload: bytes, versions: tuple[int, ...] = (SCHEMA_VERSION,)) -> dict[str, Any]:
    obj = unpack(payload, EVENT, versions)
    if not isinstance(obj.get("event"), str):
        raise MessageError("malformed", "field 'event' is not a string")
    return obj


def encode_bye(k: int, seq: int, src: str | int, counters: dict[str, Any]) -> bytes:
    return pack(
        {"ver": SCHEMA_VERSION, "type": BYE, "k": k, "seq": seq, "src": src, "counters": counters}
    )


def decode_bye(payload: bytes, versions: tuple[int, ...] = (SCHEMA_VERSION,)) -> dict[str, Any]:
    obj = unpack(payload, BYE, versions)
    if not isinstance(obj.get("counters"), dict):
        raise MessageError("malformed", "field 'counters' is not a map")
    return obj


def encode_heartbeat(k: int, seq: int, src: str) -> bytes:
    return pack({"ver": SCHEMA_VERSION, "type": HEARTBEAT, "k": k, "seq": seq, "src": src})


def decode_heartbeat(payload: bytes) -> dict[str, Any]:
    obj = unpack(payload, HEARTBEAT)
    if not isinstance(obj.get("src"), str):
        raise MessageError("malformed", "field 'src' is not a role")
    return obj


def encode_builds(k: int, seq: int, builds: dict[str, dict[str, Any]]) -> bytes:
    return pack(
        {
            "ver": SCHEMA_VERSION,
            "type": BUILDS,
            "k": k,
            "seq": seq,
            "src": "orchestrator",
            "builds": builds,
        }
    )


def decode_builds(payload: bytes) -> dict[str, dict[str, Any]]:
    obj = unpack(payload, BUILDS)
    builds = obj.get("builds")
    if not isinstance(builds, dict) or not all(isinstance(v, dict) for v in builds.values()):
        raise MessageError("malformed", "field 'builds' is not a map of maps")
    return builds


def encode_fault(
    k: int, seq: int, action: str, role: str, follower: int | None, duration: float
) -> bytes:
    return pack(
        {
            "ver": SCHEMA_VERSION,
            "type": FAULT,
            "k": k,
            "seq": seq,
            "src": "world",
            "action": action,
            "role": role,
            "follower": follower,
            "duration": duration,
        }
    )


def encode_fault_done(
    k: int, seq: int, action: str, role: str, follower: int | None, ok: bool, detail: str = ""
) -> bytes:
    return pack(
        {
            "ver": SCHEMA_VERSION,
            "type": FAULT_DONE,
            "k": k,
            "seq": seq,
            "src": "orchestrator",
            "action": action,
            "role": role,
            "follower": follower,
            "ok": ok,
            "detail": detail,
        }
    )


def decode_fault(payload: bytes, expected: str = FAULT) -> dict[str, Any]:
    obj = unpack(payload, expected)
    if obj.get("action") not in ("kill", "freeze", "restart") or obj.get("role") not in (
        "agent",
        "world",
        "leader",
    ):
        raise MessageError("malformed", "not a fault action")
    follower = obj.get("follower")
    if follower is not None and (isinstance(follower, bool) or not isinstance(follower, int)):
        raise MessageError("malformed", "field 'follower' is not an id")
    return obj


# --------------------------------------------------------------------------------------------
# world -> recorder / live view: the whole state of tick k (only when the run is recorded or live)
# --------------------------------------------------------------------------------------------

STATE = "state"  # world -> recorder: every body, estimate and link of tick k (docs/logs.md)


@dataclass(frozen=True, slots=True)
class WorldState:
    """Row k of the run's trajectory as the world holds it (``contract.trajectory.Trajectory``).

    p, v, p0hat, v0hat: (n, m); p0, v0: (m,); link_state: (E,) int8 (0 up, 1 range, 2 a link
    fault, 3 an endpoint lost); leader_up, active: (n,) bool; u_prev: u(k-1) (n, m) and u0_prev: u0(k-1) (m,), None
    at tick 0. A lost follower's body is here too (it drifts with u = 0).
    """

    k: int
    seq: int
    t: float
    p: Array
    v: Array
    p0hat: Array
    v0hat: Array
    p0: Array
    v0: Array
    link_state: NDArray[np.int8]
    leader_up: NDArray[np.bool_]
    active: NDArray[np.bool_]
    u_prev: Array | None
    u0_prev: Array | None


def encode_world_state(
    k: int,
    seq: int,
    t: float,
    p: Array,
    v: Array,
    p0hat: Array,
    v0hat: Array,
    p0: Array,
    v0: Array,
    link_state: NDArray[np.int8],
    leader_up: NDArray[np.bool_],
    active: NDArray[np.bool_],
    u_prev: Array | None,
    u0_prev: Array | None,
) -> bytes:
    """Arrays travel as msgpack bin: little-endian float64, row-major, with the shape ``n``, ``m``
    (exact, and ten times cheaper to pack than lists of floats at every tick)."""
    n, m = p.shape
    return pack(
        {
            "ver": SCHEMA_VERSION,
            "type": STATE,
            "k": k,
            "seq": seq,
            "src": "world",
            "t": t,
            "n": n,
            "m": m,
            "p": _f8(p),
            "v": _f8(v),
            "p0hat": _f8(p0hat),
            "v0hat": _f8(v0hat),
            "p0": _f8(p0),
            "v0": _f8(v0),
            "links": link_state.tolist(),
            "leader_up": leader_up.tolist(),
            "active": active.tolist(),
            "u": None if u_prev is None else _f8(u_prev),
            "u0": None if u0_prev is None else _f8(u0_prev),
        }
    )


def _f8(a: Array) -> bytes:
    import numpy as np

    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def decode_world_state(payload: bytes, versions: tuple[int, ...] = (SCHEMA_VERSION,)) -> WorldState:
    import numpy as np

    obj = unpack(payload, STATE, versions)
    n, m = obj.get("n"), obj.get("m")
    if isinstance(n, bool) or not isinstance(n, int) or n < 0 or m not in (2, 3):
        raise MessageError("malformed", "fields 'n', 'm' are not a follower count and a dimension")
    t = obj.get("t")
    if not isinstance(t, (int, float)) or isinstance(t, bool) or not math.isfinite(t):
        raise MessageError("malformed", "field 't' is not a finite number")
    has_u = obj.get("u") is not None
    has_u0 = obj.get("u0") is not None
    fields = [("p", n * m), ("v", n * m), ("p0hat", n * m), ("v0hat", n * m), ("p0", m), ("v0", m)]
    if has_u:
        fields.append(("u", n * m))
    if has_u0:
        fields.append(("u0", m))
    parts = []
    for name, count in fields:
        value = obj.get(name)
        if not isinstance(value, bytes) or len(value) != 8 * count:
            raise MessageError(
                "malformed", f"field {name!r} is not {count} float64 (bin of {8 * count} bytes)"
            )
        parts.append(value)
    flat = np.frombuffer(b"".join(parts), dtype="<f8").astype(np.float64)  # one copy, one check
    if not np.isfinite(flat).all():
        raise MessageError("malformed", "a state array is not finite")
    arrays: dict[str, Array] = {}
    at = 0
    for name, count in fields:
        arrays[name] = flat[at : at + count]
        at += count

    def flags(name: str) -> NDArray[np.bool_]:
        value = obj.get(name)
        if (
            not isinstance(value, list)
            or len(value) != n
            or not all(x is True or x is False for x in value)
        ):
            raise MessageError("malformed", f"field {name!r} is not {n} booleans")
        return np.array(value, dtype=bool)

    links = obj.get("links")
    try:
        link_state = np.array(links, dtype=np.int8)
    except (TypeError, ValueError, OverflowError):
        raise MessageError("malformed", "field 'links' is not a list of link states 0..3") from None
    if (
        not isinstance(links, list)
        or link_state.ndim != 1
        or (link_state.size and (link_state.min() < 0 or link_state.max() > 3))
        or any(isinstance(x, (bool, float)) for x in links)
    ):
        raise MessageError("malformed", "field 'links' is not a list of link states 0..3")
    return WorldState(
        k=obj["k"],
        seq=obj["seq"],
        t=float(t),
        p=arrays["p"].reshape(n, m),
        v=arrays["v"].reshape(n, m),
        p0hat=arrays["p0hat"].reshape(n, m),
        v0hat=arrays["v0hat"].reshape(n, m),
        p0=arrays["p0"],
        v0=arrays["v0"],
        link_state=link_state,
        leader_up=flags("leader_up"),
        active=flags("active"),
        u_prev=arrays["u"].reshape(n, m) if has_u else None,
        u0_prev=arrays["u0"] if has_u0 else None,
    )


# --------------------------------------------------------------------------------------------
# world -> recorder: the tick's lockstep traffic in one message (a recorded or live run only)
# --------------------------------------------------------------------------------------------

RELAY = "relay"  # world -> recorder: copies of the messages it sent and received (docs/logs.md)


def encode_relay(k: int, seq: int, msgs: list[tuple[str, bytes]]) -> bytes:
    """``msgs``: (key relative to the run prefix, exact payload bytes), in the world's order."""
    return pack(
        {
            "ver": SCHEMA_VERSION,
            "type": RELAY,
            "k": k,
            "seq": seq,
            "src": "world",
            "msgs": [[key, payload] for key, payload in msgs],
        }
    )


def decode_relay(payload: bytes) -> tuple[dict[str, Any], list[tuple[str, bytes]]]:
    obj = unpack(payload, RELAY)
    msgs = obj.get("msgs")
    if not isinstance(msgs, list) or not all(
        isinstance(m, list) and len(m) == 2 and isinstance(m[0], str) and isinstance(m[1], bytes)
        for m in msgs
    ):
        raise MessageError("malformed", "field 'msgs' is not a list of [key, bytes] pairs")
    return obj, [(m[0], m[1]) for m in msgs]
