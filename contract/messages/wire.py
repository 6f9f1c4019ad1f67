"""The wire of every message: a msgpack map with a common header, and the checks every decoder
shares. Decoders raise :class:`MessageError` (never anything else), so a receiver can drop and
count a bad message.

The header: ``ver`` (schema version), ``type``, ``k`` (the tick it belongs to), ``seq`` (the
publisher's message number, from 0), ``src`` (the sender: a follower id, or a role). Vectors are
lists of m float64 (msgpack float 64: exact).

Schema version 2 (issue 13): the inbox lost its neighbour rows (``nb``) and gained the link codes
(``ln``) and, with noise on, the follower's true state and its next tick's noise (``tp``, ``tv``,
``np``, ``nv``); an out carries the follower's data of tick k + 1 (``p``, ``v``) and, with
network links, the neighbours it did not hear (``nw``); new types ``nbr`` and ``stall``. Logs of
version 1 are read by ``formation report`` and ``formation info`` (their world states, events and
byes are the same) and refused by ``formation replay --verify`` (``LOG_VERSIONS``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, TypeGuard

import msgpack

Vector = Sequence[float]

SCHEMA_VERSION = 2
# Versions whose world states, events and byes a log reader still decodes (unchanged since 1).
LOG_VERSIONS = (1, 2)


class MessageError(Exception):
    """A payload that is not a valid message of the expected type; ``cause`` is a short tag."""

    def __init__(self, cause: str, detail: str) -> None:
        self.cause = cause
        super().__init__(f"{cause}: {detail}")


# ---- framing --------------------------------------------------------------------------------


def header(kind: str, k: int, seq: int, src: str | int) -> dict[str, Any]:
    """The common header of a message of type ``kind``; the encoder adds its fields after it (a
    msgpack map keeps its insertion order: the wire's bytes follow it)."""
    return {"ver": SCHEMA_VERSION, "type": kind, "k": k, "seq": seq, "src": src}


# One packer for the process: ``msgpack.packb`` builds a Packer at every call (a third of what
# packing a per-tick message costs). Its ``pack`` runs in C under the GIL from start to end (no
# Python hook is set), so threads may share it; it resets itself after an error. The bytes are
# those of ``msgpack.packb(obj, use_bin_type=True)``.
_pack = msgpack.Packer(use_bin_type=True).pack


def pack(obj: dict[str, Any]) -> bytes:
    return _pack(obj)


def unpack(
    payload: bytes,
    expected_type: str | tuple[str, ...] | None,
    versions: tuple[int, ...] = (SCHEMA_VERSION,),
) -> dict[str, Any]:
    """Decode and check the envelope (version, type, tick, seq); ``versions``: the schema
    versions accepted (a log reader passes ``LOG_VERSIONS`` for the messages that never changed);
    ``expected_type`` None: of any type (the recorder's gate, which writes every kind)."""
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
    if (
        expected_type is not None
        and kind != expected_type
        and (type(expected_type) is str or kind not in expected_type)
    ):
        kinds = (expected_type,) if isinstance(expected_type, str) else expected_type
        raise MessageError("malformed", f"type {kind!r}, expected {'/'.join(kinds)}")
    if type(obj.get("k")) is not int:  # (bool is not int here: type(True) is bool)
        raise MessageError("malformed", "field 'k' is not an integer")
    if type(obj.get("seq")) is not int:
        raise MessageError("malformed", "field 'seq' is not an integer")
    return obj


def well_formed(payload: bytes, kind: str) -> dict[str, Any] | None:
    """The map of ``payload`` if its envelope is that of a message of type ``kind`` and schema
    version ``SCHEMA_VERSION`` (what :func:`unpack` checks), else None: a decoder's quick path,
    which hands anything else to its checked path (that one names the cause).

    A decoder's quick path accepts a message only where its checked path does, with the same
    result; it may send a good one to the checked path (an optional field present), never the
    other way round."""
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:  # noqa: BLE001  (the checked path says why)
        return None
    if (
        type(obj) is dict
        and obj.get("type") == kind
        and type(obj.get("ver")) is int
        and obj["ver"] == SCHEMA_VERSION
        and type(obj.get("k")) is int
        and type(obj.get("seq")) is int
    ):
        return obj
    return None


def floats_ok(value: Any, dim: int) -> TypeGuard[list[float]]:
    """Whether ``value`` is a list of ``dim`` finite float64s (what :func:`vector` accepts)."""
    if type(value) is not list or len(value) != dim:
        return False
    for x in value:
        if type(x) is not float or x - x != 0.0:
            return False
    return True


def as_list(x: Any) -> list[float]:
    """A vector as the list msgpack packs (lists pass as they are; numpy arrays, tuples convert)."""
    if type(x) is list:
        return x
    tolist = getattr(x, "tolist", None)
    return tolist() if tolist is not None else [float(c) for c in x]


# ---- the sender -----------------------------------------------------------------------------


def follower_src(obj: dict[str, Any]) -> int:
    """The ``src`` of a follower's message: its id."""
    src = obj.get("src")
    if type(src) is not int:
        raise MessageError("malformed", "field 'src' is not a follower id")
    return src


def role_src(obj: dict[str, Any]) -> str:
    """The ``src`` of a role's message (world, leader, orchestrator, recorder)."""
    src = obj.get("src")
    if not isinstance(src, str):
        raise MessageError("malformed", "field 'src' is not a role")
    return src


def sender(obj: dict[str, Any]) -> str | int:
    """The ``src`` of a message any process sends: a role, or a follower's id."""
    src = obj.get("src")
    if not isinstance(src, str) and type(src) is not int:
        raise MessageError("malformed", "field 'src' is not a role or a follower id")
    return src


# ---- numbers --------------------------------------------------------------------------------


# The causes of a number that is not a finite float64 (the law takes only those: an int, even a
# small one, is not what any sender of the run puts on the wire, and a msgpack uint64 such as
# 2**64 - 1 would pass float() as 1.8e19).
CAUSE_BOOL = "bool"  # a msgpack true/false where a number should be
CAUSE_INT = "int"  # a msgpack integer (int64 range)
CAUSE_UINT64 = "uint64"  # a msgpack integer beyond int64: only a uint64 encodes one
CAUSE_NONFINITE = "nonfinite"  # a float64 NaN, inf or -inf
NUMBER_CAUSES = (CAUSE_BOOL, CAUSE_INT, CAUSE_UINT64, CAUSE_NONFINITE)
_INT64_MAX = 2**63 - 1


def number_cause(x: Any) -> str:
    """Why ``x`` (an item of a decoded vector) is not a finite float64: one of NUMBER_CAUSES, or
    ``malformed`` for anything that is not a number at all."""
    if type(x) is bool:
        return CAUSE_BOOL
    if type(x) is int:
        return CAUSE_UINT64 if x > _INT64_MAX else CAUSE_INT
    if type(x) is float:
        return CAUSE_NONFINITE
    return "malformed"


def finite_floats(value: list[Any], name: str) -> list[float]:
    """The items of a decoded list, all finite float64s, or MessageError by cause: ``bool``,
    ``int``, ``uint64``, ``nonfinite`` (NaN, inf), ``malformed`` (strings, lists, None...)."""
    for x in value:
        # msgpack float64s only (not int, not bool), all finite (x - x is 0.0 only for a finite x)
        if type(x) is not float or x - x != 0.0:
            cause = number_cause(x)
            raise MessageError(cause, f"field {name!r} holds a {cause} where a float64 should be")
    return value


def vec(obj: dict[str, Any], name: str, dim: int) -> list[float]:
    """A vector of dim finite floats from field ``name`` (a list: no numpy on the hot path)."""
    return vector(obj.get(name), name, dim)


def vector(value: Any, name: str, dim: int) -> list[float]:
    """``value`` as a vector of dim finite floats (``name`` says which field, for the error)."""
    if type(value) is not list or len(value) != dim:
        raise MessageError("malformed", f"field {name!r} is not a vector of {dim} numbers")
    return finite_floats(value, name)


def optional_vec(obj: dict[str, Any], name: str, dim: int) -> list[float] | None:
    """Field ``name`` as a vector of dim finite floats, or None when it is absent or None."""
    return None if obj.get(name) is None else vec(obj, name, dim)


def rows(obj: dict[str, Any], name: str, width: int) -> list[list[float]]:
    """A list of rows of ``width`` finite floats each from field ``name``."""
    value = obj.get(name)
    if type(value) is not list:
        raise MessageError("malformed", f"field {name!r} is not a list of rows")
    out = value
    for r, row in enumerate(value):
        if type(row) is not list or len(row) != width:
            raise MessageError("malformed", f"field {name!r} rows are not lists of width {width}")
        checked = finite_floats(row, name)
        if checked is not row:
            if out is value:
                out = list(value)
            out[r] = checked
    return out


def finite_number(obj: dict[str, Any], name: str) -> float:
    """Field ``name`` as a finite number (an int or a float, not a boolean), as it came."""
    value = obj.get(name)
    if isinstance(value, float) and value - value == 0.0:
        return value
    if type(value) is int:
        try:
            float(value)
        except OverflowError:
            pass
        else:
            return value
    raise MessageError("malformed", f"field {name!r} is not a finite number")


def integer(obj: dict[str, Any], name: str) -> int:
    """Field ``name`` as an integer (not a boolean)."""
    value = obj.get(name)
    if type(value) is not int:
        raise MessageError("malformed", f"field {name!r} is not an integer")
    return value


def follower_ids(obj: dict[str, Any], name: str) -> tuple[int, ...]:
    """Field ``name`` as a list of follower ids (absent: none)."""
    value = obj.get(name, [])
    if type(value) is not list or not all(type(x) is int for x in value):
        raise MessageError("malformed", f"field {name!r} is not a list of follower ids")
    return tuple(value)
