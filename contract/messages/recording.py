"""What only the recording uses: the world's whole state of a tick (``world/state``) and its
relay of a tick's lockstep messages (``world/relay``), both sent only when the run is recorded
or shown live (docs/logs.md). The recorder writes them, the log readers read them
(``analysis/logfile.py``, ``formation replay --verify``).

One frozen dataclass per message, with ``encode()`` and a static ``decode(payload)`` (as
``control.py``). numpy is imported where a state is packed or read, never by a follower.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from formation.contract.messages.wire import (
    SCHEMA_VERSION,
    MessageError,
    finite_number,
    header,
    pack,
    unpack,
)

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

    Array = NDArray[np.float64]

STATE = "state"  # world -> recorder: every body, estimate and link of tick k (docs/logs.md)
RELAY = "relay"  # world -> recorder: copies of the messages it sent and received (docs/logs.md)


# --------------------------------------------------------------------------------------------
# world -> recorder / live view: the whole state of tick k
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class WorldState:
    """Row k of the run's trajectory as the world holds it (``contract.trajectory.Trajectory``).

    p, v, p0hat, v0hat: (n, m); p0, v0: (m,); link_state: (E,) int8 (0 up, 1 range, 2 a link
    fault, 3 an endpoint lost); leader_up, active: (n,) bool; u_prev: u(k-1) (n, m) and u0_prev:
    u0(k-1) (m,), None at tick 0. A lost follower's body is here too (it drifts with u = 0).

    On the wire the arrays travel as msgpack bin: little-endian float64, row-major, with the
    shape ``n``, ``m`` (exact, and ten times cheaper to pack than lists of floats at every tick).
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

    def encode(self) -> bytes:
        n, m = self.p.shape
        return pack(
            {
                **header(STATE, self.k, self.seq, "world"),
                "t": self.t,
                "n": n,
                "m": m,
                "p": _f8(self.p),
                "v": _f8(self.v),
                "p0hat": _f8(self.p0hat),
                "v0hat": _f8(self.v0hat),
                "p0": _f8(self.p0),
                "v0": _f8(self.v0),
                "links": self.link_state.tolist(),
                "leader_up": self.leader_up.tolist(),
                "active": self.active.tolist(),
                "u": None if self.u_prev is None else _f8(self.u_prev),
                "u0": None if self.u0_prev is None else _f8(self.u0_prev),
            }
        )

    @staticmethod
    def decode(payload: bytes, versions: tuple[int, ...] = (SCHEMA_VERSION,)) -> WorldState:
        """``versions``: the schema versions accepted (a log reader passes ``LOG_VERSIONS``: the
        world state has not changed since version 1)."""
        import numpy as np

        obj = unpack(payload, STATE, versions)
        n, m = obj.get("n"), obj.get("m")
        if isinstance(n, bool) or not isinstance(n, int) or n < 0 or m not in (2, 3):
            raise MessageError(
                "malformed", "fields 'n', 'm' are not a follower count and a dimension"
            )
        t = finite_number(obj, "t")
        has_u = obj.get("u") is not None
        has_u0 = obj.get("u0") is not None
        fields = [
            ("p", n * m),
            ("v", n * m),
            ("p0hat", n * m),
            ("v0hat", n * m),
            ("p0", m),
            ("v0", m),
        ]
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
            raise MessageError(
                "malformed", "field 'links' is not a list of link states 0..3"
            ) from None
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


def _f8(a: Array) -> bytes:
    import numpy as np

    return np.ascontiguousarray(a, dtype="<f8").tobytes()


# --------------------------------------------------------------------------------------------
# world -> recorder: the tick's lockstep traffic in one message (a recorded or live run only)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Relay:
    """Copies of the lockstep messages the world sent and received in a tick, in its order:
    (the key relative to the run's prefix, the exact payload bytes). The recorder records each
    as if it had received it itself; the relay is transport, not in the log (docs/logs.md)."""

    k: int
    seq: int
    msgs: tuple[tuple[str, bytes], ...]

    def encode(self) -> bytes:
        return pack(
            {
                **header(RELAY, self.k, self.seq, "world"),
                "msgs": [[key, payload] for key, payload in self.msgs],
            }
        )

    @staticmethod
    def decode(payload: bytes) -> Relay:
        obj = unpack(payload, RELAY)
        msgs = obj.get("msgs")
        if not isinstance(msgs, list) or not all(
            isinstance(m, list)
            and len(m) == 2
            and isinstance(m[0], str)
            and isinstance(m[1], bytes)
            for m in msgs
        ):
            raise MessageError("malformed", "field 'msgs' is not a list of [key, bytes] pairs")
        return Relay(obj["k"], obj["seq"], tuple((m[0], m[1]) for m in msgs))
