"""The control plane's messages: how a run starts, is followed, faulted and ends. None of them is
on a tick's critical path (``lockstep.py`` holds those).

One frozen dataclass per message, as mcap's ``records.py``: ``encode()`` gives the wire bytes (a
msgpack map: the common header of ``wire.py``, then the message's fields in a fixed order), and
the static ``decode(payload)`` checks every field and raises :class:`MessageError` (never
anything else), so a receiver drops and counts a bad message.

=================  ==================================  =============================================
message            from -> to (key)                    fields (wire name where it differs)
=================  ==================================  =============================================
``ScenarioReply``  orchestrator -> every process       the validated scenario: ``source``, ``raw``
                   (its reply on ``scenario``)
``Progress``       world -> orchestrator               ``ticks`` of the run, ``wall_s`` (``wall``)
                   (``world/progress``)
``Event``          world -> followers, recorder        ``name`` (``event``): join, lost, rejoin,
                   (``events``)                        end, abort; and what it is about
``Fault``          world -> orchestrator               a process fault to execute now (``action``,
                   (``faults/request``)                ``role``, ``follower``, ``duration``)
``FaultDone``      orchestrator -> world               its confirmation (``ok``, ``detail``)
                   (``faults/done``)
``Heartbeat``      world, recorder -> orchestrator     the sender's loop runs (``src``: its role)
                   (``heartbeat/<role>``)
``Bye``            every process -> world, recorder    its ``counters`` at its end
                   (``bye/<role>[/<i>]``)
``Builds``         orchestrator -> recorder            every process's build (``ProcessBuild``)
                   (``builds``)                        and platform (``platforms``), checked at join
=================  ==================================  =============================================

A process's join request, which its scenario query carries, is not here: it is its own small
map outside the schema version, so that every build reads it alike (``contract/version.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from formation.contract.fingerprint import PlatformInfo
from formation.contract.messages.wire import (
    SCHEMA_VERSION,
    MessageError,
    finite_number,
    follower_ids,
    header,
    integer,
    pack,
    role_src,
    sender,
    unpack,
)
from formation.contract.version import BuildInfo

# Message types.
SCENARIO = "scenario"  # orchestrator -> a process joining: the scenario (its query's reply)
PROGRESS = "progress"  # world -> orchestrator: a few times a second
EVENT = "event"  # world -> followers, recorder: join, lost, rejoin, end, abort
BYE = "bye"  # any process -> world at the end: its counters
FAULT = "fault"  # world -> orchestrator: execute a process fault (kill, freeze, restart) now
FAULT_DONE = "fault_done"  # orchestrator -> world: done (or not, with why)
HEARTBEAT = "heartbeat"  # world / recorder -> orchestrator: my loop runs (every HEARTBEAT_S)
BUILDS = "builds"  # orchestrator -> recorder: every process's build, checked at join

EVENTS = ("join", "lost", "rejoin", "end", "abort")  # the world's events, in a run's order
FAULT_ACTIONS = ("kill", "freeze", "restart")
FAULT_ROLES = ("agent", "world", "leader")


# --------------------------------------------------------------------------------------------
# orchestrator -> a joining process
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ScenarioReply:
    """The orchestrator's answer to a process's scenario query: the validated scenario as its
    raw table (overrides and ``--fault``s applied) and where it came from."""

    source: str
    raw: dict[str, Any]

    def encode(self) -> bytes:
        return pack(
            {**header(SCENARIO, 0, 0, "orchestrator"), "source": self.source, "raw": self.raw}
        )

    @staticmethod
    def decode(payload: bytes) -> ScenarioReply:
        obj = unpack(payload, SCENARIO)
        raw = obj.get("raw")
        if not isinstance(raw, dict):
            raise MessageError("malformed", "field 'raw' is not a scenario table")
        return ScenarioReply(str(obj.get("source", "<orchestrator>")), raw)


# --------------------------------------------------------------------------------------------
# world -> orchestrator, followers, recorder
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Progress:
    """The world is at tick k of ``ticks``, ``wall_s`` seconds after tick 0 (at most 10 a
    second, and once at the end)."""

    k: int
    seq: int
    ticks: int
    wall_s: float

    def encode(self) -> bytes:
        return pack(
            {
                **header(PROGRESS, self.k, self.seq, "world"),
                "ticks": self.ticks,
                "wall": self.wall_s,
            }
        )

    @staticmethod
    def decode(payload: bytes) -> Progress:
        obj = unpack(payload, PROGRESS)
        return Progress(obj["k"], obj["seq"], integer(obj, "ticks"), finite_number(obj, "wall"))


@dataclass(frozen=True, slots=True)
class Event:
    """One of the world's events at tick k (only the world sends them), ``name`` on the wire
    ``event``:

    * ``join`` (tick 0): the ``followers`` that said hello;
    * ``lost``: ``follower`` is lost, and why (``cause``);
    * ``rejoin``: ``follower`` is back (a restarted process);
    * ``end``: the run's last tick;
    * ``abort``: the run stops early: a ``follower`` lost under ``on_agent_loss = "abort"``, a
      failed path (``receiver`` got no data from ``senders``), or a ``role`` that left; with its
      ``cause``.

    A field the event does not carry is None (absent on the wire).
    """

    k: int
    seq: int
    name: str
    followers: tuple[int, ...] | None = None
    follower: int | None = None
    receiver: int | None = None
    senders: tuple[int, ...] | None = None
    role: str | None = None
    cause: str | None = None
    src: str = "world"

    def details(self) -> dict[str, Any]:
        """The fields the event carries, in the wire's order (as a run's events list holds them)."""
        out: dict[str, Any] = {}
        if self.followers is not None:
            out["followers"] = list(self.followers)
        if self.follower is not None:
            out["follower"] = self.follower
        if self.receiver is not None:
            out["receiver"] = self.receiver
        if self.senders is not None:
            out["senders"] = list(self.senders)
        if self.role is not None:
            out["role"] = self.role
        if self.cause is not None:
            out["cause"] = self.cause
        return out

    def encode(self) -> bytes:
        return pack(
            {**header(EVENT, self.k, self.seq, self.src), "event": self.name, **self.details()}
        )

    @staticmethod
    def decode(payload: bytes, versions: tuple[int, ...] = (SCHEMA_VERSION,)) -> Event:
        """``versions``: the schema versions accepted (a log reader passes ``LOG_VERSIONS``:
        events have not changed since version 1)."""
        obj = unpack(payload, EVENT, versions)
        name = obj.get("event")
        if not isinstance(name, str):
            raise MessageError("malformed", "field 'event' is not a string")
        return Event(
            obj["k"],
            obj["seq"],
            name,
            followers=follower_ids(obj, "followers") if "followers" in obj else None,
            follower=_optional_id(obj, "follower"),
            receiver=_optional_id(obj, "receiver"),
            senders=follower_ids(obj, "senders") if "senders" in obj else None,
            role=_optional_text(obj, "role"),
            cause=_optional_text(obj, "cause"),
            src=role_src(obj),
        )


def _optional_id(obj: dict[str, Any], name: str) -> int | None:
    value = obj.get(name)
    if value is not None and type(value) is not int:
        raise MessageError("malformed", f"field {name!r} is not a follower id")
    return value


def _optional_text(obj: dict[str, Any], name: str) -> str | None:
    value = obj.get(name)
    if value is not None and not isinstance(value, str):
        raise MessageError("malformed", f"field {name!r} is not a string")
    return value


# --------------------------------------------------------------------------------------------
# process faults: world -> orchestrator -> world
# --------------------------------------------------------------------------------------------


def _fault_target(obj: dict[str, Any]) -> tuple[str, str, int | None]:
    action, role, follower = obj.get("action"), obj.get("role"), obj.get("follower")
    if action not in FAULT_ACTIONS or role not in FAULT_ROLES:
        raise MessageError("malformed", "not a fault action")
    if follower is not None and type(follower) is not int:
        raise MessageError("malformed", "field 'follower' is not an id")
    return action, role, follower


@dataclass(frozen=True, slots=True)
class Fault:
    """The world asks the orchestrator to execute a process fault at tick k: ``action`` (kill,
    freeze, restart) of ``role`` (agent, world, leader; ``follower``: an agent's id), a freeze
    for ``duration`` seconds of wall clock (docs/faults.md)."""

    k: int
    seq: int
    action: str
    role: str
    follower: int | None
    duration: float

    def encode(self) -> bytes:
        return pack(
            {
                **header(FAULT, self.k, self.seq, "world"),
                "action": self.action,
                "role": self.role,
                "follower": self.follower,
                "duration": self.duration,
            }
        )

    @staticmethod
    def decode(payload: bytes) -> Fault:
        obj = unpack(payload, FAULT)
        action, role, follower = _fault_target(obj)
        return Fault(obj["k"], obj["seq"], action, role, follower, finite_number(obj, "duration"))


@dataclass(frozen=True, slots=True)
class FaultDone:
    """The orchestrator's confirmation of a :class:`Fault` of tick k: ``ok``, or not and why
    (``detail``)."""

    k: int
    seq: int
    action: str
    role: str
    follower: int | None
    ok: bool
    detail: str = ""

    def encode(self) -> bytes:
        return pack(
            {
                **header(FAULT_DONE, self.k, self.seq, "orchestrator"),
                "action": self.action,
                "role": self.role,
                "follower": self.follower,
                "ok": self.ok,
                "detail": self.detail,
            }
        )

    @staticmethod
    def decode(payload: bytes) -> FaultDone:
        obj = unpack(payload, FAULT_DONE)
        action, role, follower = _fault_target(obj)
        ok, detail = obj.get("ok"), obj.get("detail", "")
        if not isinstance(ok, bool) or not isinstance(detail, str):
            raise MessageError("malformed", "fields 'ok', 'detail' are not a boolean and a text")
        return FaultDone(obj["k"], obj["seq"], action, role, follower, ok, detail)


# --------------------------------------------------------------------------------------------
# every process: its loop runs; its end
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """The sender's node loop runs (``src``: world or recorder), at tick k (docs/faults.md)."""

    k: int
    seq: int
    src: str

    def encode(self) -> bytes:
        return pack(header(HEARTBEAT, self.k, self.seq, self.src))

    @staticmethod
    def decode(payload: bytes) -> Heartbeat:
        obj = unpack(payload, HEARTBEAT)
        return Heartbeat(obj["k"], obj["seq"], role_src(obj))


@dataclass(frozen=True, slots=True)
class Bye:
    """A process's counters at its end (``src``: its role, or a follower's id): messages dropped
    by cause (``dropped``), sent per key (``sent_by_key``), and what its role counts besides
    (docs/architecture.md, docs/logs.md). The counters are a map: each role has its own."""

    k: int
    seq: int
    src: str | int
    counters: dict[str, Any]

    def encode(self) -> bytes:
        return pack({**header(BYE, self.k, self.seq, self.src), "counters": self.counters})

    @staticmethod
    def decode(payload: bytes, versions: tuple[int, ...] = (SCHEMA_VERSION,)) -> Bye:
        """``versions``: as :meth:`Event.decode` (byes have not changed since version 1)."""
        obj = unpack(payload, BYE, versions)
        counters = obj.get("counters")
        if not isinstance(counters, dict):
            raise MessageError("malformed", "field 'counters' is not a map")
        return Bye(obj["k"], obj["seq"], sender(obj), counters)


# --------------------------------------------------------------------------------------------
# orchestrator -> recorder: every process's build
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ProcessBuild:
    """One process's build as the orchestrator checked it at join (``contract/version.py``), its
    host (as it names itself), its pid (None for the orchestrator's own) and where the run
    placed it ('on this host', 'on lab2 (10.0.0.2)')."""

    build: BuildInfo
    host: str
    where: str
    pid: int | None = None

    def as_dict(self) -> dict[str, Any]:
        """The wire's map (and the log's ``formation.builds`` JSON)."""
        pid = {} if self.pid is None else {"pid": self.pid}
        return {**self.build.as_dict(), "host": self.host, **pid, "where": self.where}

    @staticmethod
    def from_dict(data: dict[str, Any]) -> ProcessBuild:
        build = BuildInfo.from_dict(data)
        host, where, pid = data.get("host"), data.get("where"), data.get("pid")
        if (
            build is None
            or not isinstance(host, str)
            or not isinstance(where, str)
            or (pid is not None and type(pid) is not int)
        ):
            raise MessageError("malformed", "field 'builds' holds a process that is not a build")
        return ProcessBuild(build, host, where, pid)


@dataclass(frozen=True, slots=True)
class Builds:
    """Every process's build by its name ('orchestrator', 'agent 3', a restart's 'agent 3 #2'),
    sent to the recorder once all have joined and again on a restart; ``platforms``: every
    process's platform by the same names (``contract/fingerprint.py``; absent in a message of a
    build from before it was sent: empty)."""

    k: int
    seq: int
    builds: dict[str, ProcessBuild]
    platforms: dict[str, PlatformInfo] = field(default_factory=dict)

    def encode(self) -> bytes:
        builds = {name: b.as_dict() for name, b in self.builds.items()}
        # "platforms" after "builds", and only when there are any (a message without them has
        # the bytes it always had)
        platforms = {name: p.as_dict() for name, p in self.platforms.items()}
        extra = {"platforms": platforms} if platforms else {}
        return pack({**header(BUILDS, self.k, self.seq, "orchestrator"), "builds": builds, **extra})

    @staticmethod
    def decode(payload: bytes) -> Builds:
        obj = unpack(payload, BUILDS)
        builds = obj.get("builds")
        if not isinstance(builds, dict) or not all(isinstance(v, dict) for v in builds.values()):
            raise MessageError("malformed", "field 'builds' is not a map of maps")
        raw = obj.get("platforms", {})
        platforms = (
            {str(n): PlatformInfo.from_dict(p) for n, p in raw.items()}
            if isinstance(raw, dict)
            else None
        )
        if platforms is None or any(p is None for p in platforms.values()):
            raise MessageError("malformed", "field 'platforms' holds a process without a platform")
        return Builds(
            obj["k"],
            obj["seq"],
            {str(n): ProcessBuild.from_dict(b) for n, b in builds.items()},
            {n: p for n, p in platforms.items() if p is not None},
        )
