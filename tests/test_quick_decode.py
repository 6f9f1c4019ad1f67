"""The per-tick decoders' quick paths (``contract/messages/lockstep.py``, ``wire.well_formed``)
give what their checked paths give, message for message: the same record for a good message,
the same cause for a bad one; and the encoders' bytes are those of ``msgpack.packb`` over the
header's map (the wire format, log format "2", is unchanged)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import msgpack
import pytest

from formation.contract.messages import lockstep
from formation.contract.messages.lockstep import (
    NBR,
    OUT,
    decode_inbox,
    decode_nbr,
    decode_out,
    encode_inbox,
    encode_nbr,
    encode_out,
)
from formation.contract.messages.wire import MessageError, header

DIM = 2
BAD_NUMBERS: list[Any] = [float("nan"), float("inf"), 1, True, 2**64 - 1, "x", None, [1.0]]


def _inbox(**fields: Any) -> dict[str, Any]:
    msg = {
        **header("inbox", 7, 3, "world"),
        "p": [1.0, -2.0],
        "v": [0.5, 0.25],
        "ca": [[4.0, 1.0, 2.0, 0.1, 0.2]],
        "ld": [0.0, 1.0, 2.0, 3.0],
        "ln": [0, 3, 1],
    }
    msg.update(fields)
    return msg


def _out(**fields: Any) -> dict[str, Any]:
    vec = [1.5, -0.5]
    msg = {**header(OUT, 7, 3, 4), "u": vec, "p0hat": vec, "v0hat": vec, "p": vec, "v": vec}
    msg.update(fields)
    return msg


def _nbr(**fields: Any) -> dict[str, Any]:
    msg = {**header(NBR, 7, 3, 4), "d": [0.5 * i for i in range(4 * DIM)]}
    msg.update(fields)
    return msg


def _variants(make: Callable[..., dict[str, Any]], vectors: list[str]) -> list[dict[str, Any]]:
    """A good message and many bad or unusual ones: every header field and vector spoiled."""
    out = [make()]
    for name in ("ver", "type", "k", "seq", "src"):
        for value in (None, "2", 2.0, True, -1, 3, "out", "nbr", "inbox", []):
            out.append(make(**{name: value}))
    for name in vectors:
        for bad in BAD_NUMBERS:
            out.append(make(**{name: [bad, 1.0]}))
        out.append(make(**{name: [1.0]}))
        out.append(make(**{name: None}))
        out.append(make(**{name: "ab"}))
    return out


INBOXES = _variants(_inbox, ["p", "v", "ld"]) + [
    _inbox(ld=None),
    _inbox(ca=[]),
    _inbox(ca=[[4.0, 1.0, 2.0, 0.1]]),
    _inbox(ca=[[4.0, 1.0, 2.0, 0.1, float("nan")]]),
    _inbox(ca=[[4.0, 1.0, 2.0, 0.1, 1]]),
    _inbox(ca=None),
    _inbox(ln=[0, 5]),
    _inbox(ln=[0, True]),
    _inbox(ln=None),
    _inbox(dl=[[2, 1]]),
    _inbox(dl=None),
    _inbox(dl=[[2, 1.0]]),
    _inbox(tp=[1.0, 2.0], tv=[0.0, 0.0]),
    _inbox(tp=[1.0, 2.0]),
    _inbox(np=[1.0, 2.0], nv=[0.0, 0.0]),
    _inbox(rj=[3]),
    _inbox(rj=None),
    _inbox(extra="ignored"),
]
OUTS = _variants(_out, ["u", "p0hat", "v0hat", "p", "v"]) + [
    _out(nw=[2]),
    _out(nw=None),
    _out(gn=[3, 5]),
    _out(type="hello", pid=12),
    _out(type="stall", nw=[2], waited=0.5),
    _out(type="conflict", key="agent/2/nbr", ck=4),
]
NBRS = _variants(_nbr, ["d"]) + [
    _nbr(again=True),
    _nbr(again=1),
    _nbr(d=[0.5] * (4 * DIM + 1)),
]


def _result(decode: Callable[[bytes, int], Any], payload: bytes) -> Any:
    try:
        return decode(payload, DIM)
    except MessageError as exc:
        return ("error", exc.cause)


@pytest.mark.fast
@pytest.mark.parametrize(
    ("quick", "checked", "messages"),
    [
        (decode_inbox, lockstep._decode_inbox_checked, INBOXES),
        (decode_out, lockstep._decode_out_checked, OUTS),
        (decode_nbr, lockstep._decode_nbr_checked, NBRS),
    ],
    ids=["inbox", "out", "nbr"],
)
def test_a_quick_path_gives_what_the_checked_path_gives(
    quick: Callable[[bytes, int], Any],
    checked: Callable[[bytes, int], Any],
    messages: list[dict[str, Any]],
) -> None:
    payloads = [msgpack.packb(m, use_bin_type=True) for m in messages]
    payloads += [b"", b"\xc1", b"\x93\x01\x02\x03", msgpack.packb([1, 2]), payloads[0][:-1]]
    for payload in payloads:
        assert _result(quick, payload) == _result(checked, payload), payload
    assert not isinstance(_result(quick, payloads[0]), tuple)  # the good one decodes


@pytest.mark.fast
def test_the_encoders_bytes_are_the_header_s_map_packed() -> None:
    """Written without ``header()``, with one packer for the process: the same bytes."""
    vec, other = [1.5, -0.5], [0.25, 3.0]
    assert encode_out(7, 3, 4, vec, other, vec, other, vec, (2,), (5,)) == msgpack.packb(
        {
            **header(OUT, 7, 3, 4),
            **{"u": vec, "p0hat": other, "v0hat": vec, "p": other, "v": vec},
            **{"nw": [2], "gn": [5]},
        },
        use_bin_type=True,
    )
    assert encode_nbr(7, 3, 4, vec, other, vec, other, again=True) == msgpack.packb(
        {**header(NBR, 7, 3, 4), "d": [*vec, *other, *vec, *other], "again": True},
        use_bin_type=True,
    )
    box = decode_inbox(msgpack.packb(_inbox(dl=[[2, 1]], rj=[3]), use_bin_type=True), DIM)
    assert encode_inbox(box, 9) == msgpack.packb(
        {
            **header("inbox", 7, 9, "world"),
            **{"p": box.p, "v": box.v, "ca": box.ca_rows, "ld": box.leader, "ln": [0, 3, 1]},
            **{"dl": [[2, 1]], "rj": [3]},
        },
        use_bin_type=True,
    )
