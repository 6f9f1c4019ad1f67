"""Every message type of a run: msgpack maps with a schema version, a type, a tick and a
per-publisher sequence number. Encoders take plain values; decoders check everything and raise
:class:`MessageError` (never anything else) so a receiver can drop and count a bad message.

Common fields: ``ver`` (schema version), ``type``, ``k`` (the tick it belongs to), ``seq``
(the publisher's message number, from 0), ``src`` (the sender: a follower id, or a role).

Vectors are lists of m float64 (msgpack float 64: exact). A neighbour row in a follower's inbox
is ``[j, p(m), v(m), p0hat(m), v0hat(m)]`` flattened; a sensed row is ``[j, p_j - p_i (m),
v_j - v_i (m)]`` flattened.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

SCHEMA_VERSION = 1

# Message types.
INBOX = "inbox"  # world -> follower i: everything follower i receives for tick k
OUT = "out"  # follower i -> world: u_i(k) and the estimates for tick k+1
HELLO = "hello"  # follower i -> world: its estimates at the tick it (re)joins
LEADER = "leader"  # leader -> world: p0, v0 at tick k and u0(k-1)
CLOCK = "clock"  # world -> leader: tick k has started (the leader then sends tick k+1)
PROGRESS = "progress"  # world -> orchestrator: a few times a second
EVENT = "event"  # world / orchestrator -> all: join, loss, rejoin, end, fault
BYE = "bye"  # any process -> world at the end: its counters
FAULT = "fault"  # world -> orchestrator: execute a process fault (kill, freeze, restart) now
FAULT_DONE = "fault_done"  # orchestrator -> world: done (or not, with why)

_EMPTY = np.zeros((0, 0))


class MessageError(Exception):
    """A payload that is not a valid message of the expected type; ``cause`` is a short tag."""

    def __init__(self, cause: str, detail: str) -> None:
        self.cause = cause
        super().__init__(f"{cause}: {detail}")


def pack(obj: dict[str, Any]) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def unpack(payload: bytes, expected_type: str | tuple[str, ...]) -> dict[str, Any]:
    """Decode and check the envelope (version, type, tick, seq)."""
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several types for garbage
        raise MessageError("undecodable", f"not msgpack ({type(exc).__name__})") from None
    if not isinstance(obj, dict):
        raise MessageError("malformed", f"expected a map, got {type(obj).__name__}")
    if obj.get("ver") != SCHEMA_VERSION:
        raise MessageError("version", f"schema version {obj.get('ver')!r}, expected {SCHEMA_VERSION}")
    kinds = (expected_type,) if isinstance(expected_type, str) else expected_type
    if obj.get("type") not in kinds:
        raise MessageError("malformed", f"type {obj.get('type')!r}, expected {'/'.join(kinds)}")
    for name in ("k", "seq"):
        value = obj.get(name)
        if isinstance(value, bool) or not isinstance(value, int):
            raise MessageError("malformed", f"field {name!r} is not an integer")
    return obj


def vec(obj: dict[str, Any], name: str, dim: int) -> Array:
    """A finite float64 vector of length dim from field ``name``."""
    value = obj.get(name)
    if not isinstance(value, list) or len(value) != dim:
        raise MessageError("malformed", f"field {name!r} is not a vector of {dim} numbers")
    if dim <= 4:
        # Fast path for the per-tick vectors (u, p, v, estimates): msgpack float64s, all finite
        # (x - x is 0.0 only for a finite x). Same float64 values as below, a third of the time.
        for x in value:
            if type(x) is not float or x - x != 0.0:
                break
        else:
            return np.array(value)
    if any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in value):
        raise MessageError("malformed", f"field {name!r} holds non-numbers")
    out = np.array(value, dtype=np.float64)
    if not np.isfinite(out).all():
        raise MessageError("malformed", f"field {name!r} is not finite")
    return out


def rows(obj: dict[str, Any], name: str, width: int) -> Array:
    """A (n, width) float64 array from a list of equal-length numeric rows."""
    value = obj.get(name)
    if not isinstance(value, list):
        raise MessageError("malformed", f"field {name!r} is not a list of rows")
    if not value:
        return np.zeros((0, width))
    try:
        raw = np.array(value)
    except (TypeError, ValueError):
        raise MessageError("malformed", f"field {name!r} has ragged or non-numeric rows") from None
    if raw.dtype.kind not in "fiu":  # strings, booleans, mixed objects: not numbers
        raise MessageError("malformed", f"field {name!r} has ragged or non-numeric rows")
    out = raw.astype(np.float64)
    if out.ndim != 2 or out.shape[1] != width:
        raise MessageError("malformed", f"field {name!r} rows are not of width {width}")
    if not np.isfinite(out).all():
        raise MessageError("malformed", f"field {name!r} is not finite")
    return out


# --------------------------------------------------------------------------------------------
# world -> follower i
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Inbox:
    """What follower i receives for tick k (see FollowerInputs for the meaning of each part).

    ``nbrs`` rows: [j, p, v, p0hat, v0hat] of the neighbours whose data arrived over a live link,
    sorted by j; ``sensed`` rows: [j, p_j - p_i, v_j - v_i] of the agents within r_bar, sorted by
    j; ``leader``: [p0, v0] or None; ``delayed``: (j, n) for each neighbour whose row is its
    tick k-n data (a delayed link).
    """

    k: int
    seq: int
    p: Array
    v: Array
    nbrs: Array
    sensed: Array
    leader: Array | None
    delayed: tuple[tuple[int, int], ...] = ()


def encode_inbox(
    k: int,
    seq: int,
    p: Array,
    v: Array,
    nbr_rows: list[list[float]],
    sensed_rows: list[list[float]],
    leader: list[float] | None,
    delayed: tuple[tuple[int, int], ...] = (),
) -> bytes:
    msg: dict[str, Any] = {
        "ver": SCHEMA_VERSION,
        "type": INBOX,
        "k": k,
        "seq": seq,
        "src": "world",
        "p": p if isinstance(p, list) else p.tolist(),
        "v": v if isinstance(v, list) else v.tolist(),
        "nb": nbr_rows,
        "ca": sensed_rows,
        "ld": leader,
    }
    if delayed:
        msg["dl"] = [list(pair) for pair in delayed]
    return pack(msg)


def decode_inbox(payload: bytes, dim: int) -> Inbox:
    obj = unpack(payload, INBOX)
    leader_raw = obj.get("ld")
    leader = None
    if leader_raw is not None:
        leader = vec(obj, "ld", 2 * dim)
    delayed = obj.get("dl", [])
    if not isinstance(delayed, list) or not all(
        isinstance(x, list) and len(x) == 2 and all(isinstance(y, int) and not isinstance(y, bool) for y in x)
        for x in delayed
    ):
        raise MessageError("malformed", "field 'dl' is not a list of [id, ticks] pairs")
    return Inbox(
        k=obj["k"],
        seq=obj["seq"],
        p=vec(obj, "p", dim),
        v=vec(obj, "v", dim),
        nbrs=rows(obj, "nb", 1 + 4 * dim),
        sensed=rows(obj, "ca", 1 + 2 * dim),
        leader=leader,
        delayed=tuple((x[0], x[1]) for x in delayed),
    )


# --------------------------------------------------------------------------------------------
# follower i -> world
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Out:
    """Follower i's answer for tick k: u_i(k) and p0hat_i, v0hat_i for tick k+1.

    A HELLO has no ``u`` and carries the estimates for the tick the follower (re)joins at.
    """

    type: str
    k: int
    seq: int
    src: int
    u: Array | None
    p0hat: Array
    v0hat: Array


def encode_out(k: int, seq: int, src: int, u: Array, p0hat: Array, v0hat: Array) -> bytes:
    return pack(
        {
            "ver": SCHEMA_VERSION,
            "type": OUT,
            "k": k,
            "seq": seq,
            "src": src,
            "u": u.tolist(),
            "p0hat": p0hat.tolist(),
            "v0hat": v0hat.tolist(),
        }
    )


def encode_hello(k: int, seq: int, src: int, p0hat: Array, v0hat: Array, pid: int) -> bytes:
    return pack(
        {
            "ver": SCHEMA_VERSION,
            "type": HELLO,
            "k": k,
            "seq": seq,
            "src": src,
            "p0hat": p0hat.tolist(),
            "v0hat": v0hat.tolist(),
            "pid": pid,
        }
    )


def decode_out(payload: bytes, dim: int) -> Out:
    obj = unpack(payload, (OUT, HELLO))
    src = obj.get("src")
    if isinstance(src, bool) or not isinstance(src, int):
        raise MessageError("malformed", "field 'src' is not a follower id")
    u = vec(obj, "u", dim) if obj["type"] == OUT else None
    return Out(
        type=obj["type"],
        k=obj["k"],
        seq=obj["seq"],
        src=src,
        u=u,
        p0hat=vec(obj, "p0hat", dim),
        v0hat=vec(obj, "v0hat", dim),
    )


# --------------------------------------------------------------------------------------------
# leader, clock, progress, events, bye
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class LeaderState:
    """p0, v0 at tick k, and u0 applied over tick k-1 (None at the first tick sent)."""

    k: int
    seq: int
    p0: Array
    v0: Array
    u0_prev: Array | None


def encode_leader(k: int, seq: int, p0: Array, v0: Array, u0_prev: Array | None) -> bytes:
    return pack(
        {
            "ver": SCHEMA_VERSION,
            "type": LEADER,
            "k": k,
            "seq": seq,
            "src": "leader",
            "p0": p0.tolist(),
            "v0": v0.tolist(),
            "u0": None if u0_prev is None else u0_prev.tolist(),
        }
    )


def decode_leader(payload: bytes, dim: int) -> LeaderState:
    obj = unpack(payload, LEADER)
    u0 = None if obj.get("u0") is None else vec(obj, "u0", dim)
    return LeaderState(k=obj["k"], seq=obj["seq"], p0=vec(obj, "p0", dim), v0=vec(obj, "v0", dim), u0_prev=u0)


def encode_clock(k: int, seq: int, t: float, end: bool = False) -> bytes:
    return pack({"ver": SCHEMA_VERSION, "type": CLOCK, "k": k, "seq": seq, "src": "world", "t": t, "end": end})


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
        {"ver": SCHEMA_VERSION, "type": PROGRESS, "k": k, "seq": seq, "src": "world", "ticks": ticks, "wall": wall_s}
    )


def decode_progress(payload: bytes) -> dict[str, Any]:
    return unpack(payload, PROGRESS)


def encode_event(k: int, seq: int, src: str, event: str, **fields: Any) -> bytes:
    return pack(
        {"ver": SCHEMA_VERSION, "type": EVENT, "k": k, "seq": seq, "src": src, "event": event, **fields}
    )


def decode_event(payload: bytes) -> dict[str, Any]:
    obj = unpack(payload, EVENT)
    if not isinstance(obj.get("event"), str):
        raise MessageError("malformed", "field 'event' is not a string")
    return obj


def encode_bye(k: int, seq: int, src: str | int, counters: dict[str, Any]) -> bytes:
    return pack({"ver": SCHEMA_VERSION, "type": BYE, "k": k, "seq": seq, "src": src, "counters": counters})


def decode_bye(payload: bytes) -> dict[str, Any]:
    obj = unpack(payload, BYE)
    if not isinstance(obj.get("counters"), dict):
        raise MessageError("malformed", "field 'counters' is not a map")
    return obj


def encode_fault(k: int, seq: int, action: str, role: str, follower: int | None, duration: float) -> bytes:
    return pack({"ver": SCHEMA_VERSION, "type": FAULT, "k": k, "seq": seq, "src": "world", "action": action,
                 "role": role, "follower": follower, "duration": duration})


def encode_fault_done(k: int, seq: int, action: str, role: str, follower: int | None, ok: bool,
                      detail: str = "") -> bytes:
    return pack({"ver": SCHEMA_VERSION, "type": FAULT_DONE, "k": k, "seq": seq, "src": "orchestrator",
                 "action": action, "role": role, "follower": follower, "ok": ok, "detail": detail})


def decode_fault(payload: bytes, expected: str = FAULT) -> dict[str, Any]:
    obj = unpack(payload, expected)
    if obj.get("action") not in ("kill", "freeze", "restart") or obj.get("role") not in ("agent", "world", "leader"):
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
    """Row k of the run's trajectory as the world holds it (``orchestrator.results.Trajectory``).

    p, v, p0hat, v0hat: (n, m); p0, v0: (m,); link_state: (E,) int8 (0 up, 1 range, 2 injected,
    3 lost); leader_up, active: (n,) bool; u_prev: u(k-1) (n, m) and u0_prev: u0(k-1) (m,), None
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
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def decode_world_state(payload: bytes) -> WorldState:
    obj = unpack(payload, STATE)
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
            raise MessageError("malformed", f"field {name!r} is not {count} float64 (bin of {8 * count} bytes)")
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
        if not isinstance(value, list) or len(value) != n or not all(x is True or x is False for x in value):
            raise MessageError("malformed", f"field {name!r} is not {n} booleans")
        return np.array(value, dtype=bool)

    links = obj.get("links")
    try:
        link_state = np.array(links, dtype=np.int8)
    except (TypeError, ValueError, OverflowError):
        raise MessageError("malformed", "field 'links' is not a list of link states 0..3") from None
    if not isinstance(links, list) or link_state.ndim != 1 or (link_state.size and (
            link_state.min() < 0 or link_state.max() > 3)) or any(isinstance(x, (bool, float)) for x in links):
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
    return pack({"ver": SCHEMA_VERSION, "type": RELAY, "k": k, "seq": seq, "src": "world",
                 "msgs": [[key, payload] for key, payload in msgs]})


def decode_relay(payload: bytes) -> tuple[dict[str, Any], list[tuple[str, bytes]]]:
    obj = unpack(payload, RELAY)
    msgs = obj.get("msgs")
    if not isinstance(msgs, list) or not all(
        isinstance(m, list) and len(m) == 2 and isinstance(m[0], str) and isinstance(m[1], bytes) for m in msgs
    ):
        raise MessageError("malformed", "field 'msgs' is not a list of [key, bytes] pairs")
    return obj, [(m[0], m[1]) for m in msgs]
