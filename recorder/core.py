"""The recorder's node: every message of a run's key space into ``run.mcap``, and the live view.

``RecorderCore`` takes the messages as they arrive (``on_sample``, ``on_liveliness``), keeps the
books (channels, sequence numbers, byes, the loss) and hands what it writes to one sink
(``recorder/sinks.py``): with the Foxglove scene (the default when foxglove-sdk is installed,
and always with the live view) foxglove-sdk's MCAP writer and live server on one Context;
without foxglove-sdk the ``mcap`` library's ``Writer`` (the raw channels, ``/liveliness`` and
``/metrics`` only). No Zenoh inside (tests feed it directly). The process around it is
``recorder/process.py``. What it writes (``docs/logs.md``):

* one channel per key, topic = the key, encoding ``msgpack``: the exact payload bytes, log_time =
  the message's tick k as simulated time k dt (ns); a message without a tick at the latest
  simulated time seen;
* ``/liveliness``: tokens that came and went; the Foxglove scene (``recorder/scene.py``);
* metadata: the scenario as run, versions, git commit; at the end the counts and the loss.

The world relays (``--relay``) each tick's lockstep messages (inboxes, clock, state, outs,
hellos, leader states) in one ``world/relay`` message of exact copies: each is recorded as if
received.

Losslessness: every publisher numbers its messages per key (``seq``) and says in its ``bye``
how many it sent on each key (the world in ``bye/world``, the orchestrator in
``bye/orchestrator``). The core counts gaps in the numbers and compares its counts with the
byes; any difference is a loss (the process reports it loudly, exit code 5).

The writer uses small chunks (32 KiB) and is flushed every 0.2 s, so a SIGKILLed recorder loses
at most the last chunk (about 150 messages); ``formation log recover`` rewrites what is readable.
"""

from __future__ import annotations

import collections
import json
import platform
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

import msgpack
from msgpack import unpackb

from formation.contract.accept import CONFLICT, KEY, accept
from formation.contract.fingerprint import PlatformInfo, platform_info
from formation.contract.keys import (
    AGENT_HEAD,
    EVENTS,
    FAULT_DONE,
    FAULT_REQUEST,
    LEADER_STATE,
    WORLD_CLOCK,
    WORLD_PROGRESS,
    WORLD_RELAY,
    WORLD_STATE,
    Keys,
    rel_alive,
    rel_bye,
    rel_world_to,
)
from formation.contract.logformat import (
    LIVELINESS_TOPIC,
    LOG_FORMAT,
    META_BUILDS,
    META_PLATFORMS,
    META_RECORDING,
    META_RUN,
    META_SCENARIO,
    RAW_ENCODING,
)
from formation.contract.messages.wire import SCHEMA_VERSION
from formation.contract.scenario import Scenario
from formation.contract.segments import SplitRule
from formation.contract.version import build_info
from formation.recorder.intake import recorder_gate
from formation.recorder.segments import SegmentedSink
from formation.recorder.sinks import CHUNK_BYTES, Sink, foxglove_available, open_sink

FLUSH_EVERY_S = 0.2
BYE_GRACE_S = 3.0  # after the orchestrator's bye, how long to wait for the byes still in flight

_SCHEMAS = (
    (rel_world_to(""), "formation.inbox"),
    (AGENT_HEAD, "formation.out"),
    (LEADER_STATE, "formation.leader"),
    (WORLD_CLOCK, "formation.clock"),
    (WORLD_PROGRESS, "formation.progress"),
    (WORLD_STATE, "formation.state"),
    (EVENTS, "formation.event"),
    (FAULT_REQUEST, "formation.fault"),
    (FAULT_DONE, "formation.fault_done"),
    (rel_bye(""), "formation.bye"),
)


def schema_name(rel: str) -> str:
    for head, name in _SCHEMAS:
        if rel.startswith(head):
            return name
    return "formation.msgpack"


@dataclass
class _Stream:
    """One publisher's messages on one key: (key, src)."""

    last: int = -1
    received: int = 0
    gaps: int = 0
    instances: int = 1


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python_version": platform.python_version()}
    for key, dist in (
        ("package_version", "formation-swarm"),
        ("zenoh_version", "eclipse-zenoh"),
        ("foxglove_sdk_version", "foxglove-sdk"),
        ("mcap_version", "mcap"),
        ("msgpack_version", "msgpack"),
    ):
        try:
            out[key] = version(dist)
        except PackageNotFoundError:
            out[key] = "unknown"
    return out


class RecorderCore:
    """Writes a run's messages as they arrive; no Zenoh inside (tests feed it directly).

    ``out`` is a path or a seekable binary stream for the MCAP file (None: no file, e.g. only
    the live view); ``live`` a (host, port) to serve the Foxglove channels on (needs
    foxglove-sdk). ``scene``: write the Foxglove scene channels (``/scene/swarm``,
    ``/scene/shells``, ``/events``) and use foxglove-sdk's writer; default: when foxglove-sdk
    is installed. Without it the file is written with the ``mcap`` library: the raw channels,
    ``/liveliness`` and ``/metrics`` (docs/logs.md). ``direct``: every key of the run may reach
    it (its gate's keys, ``recorder/intake.py``); False: only the relay and the keys it is not
    given in it (the recorder process without ``--direct``).
    """

    def __init__(
        self,
        keys: Keys,
        scenario: Scenario,
        out: str | Path | IO[bytes] | None = None,
        live: tuple[str, int] | None = None,
        chunk_bytes: int = CHUNK_BYTES,
        scene: bool | None = None,
        split: SplitRule | None = None,
        direct: bool = True,
    ) -> None:
        from formation.recorder.metrics import (
            METRICS_SCHEMA_NAME,
            METRICS_TOPIC,
            SCHEMA_BYTES,
            TickMetrics,
        )

        self.keys = keys
        self.scenario = scenario
        self.head = keys.prefix + "/"
        # what it lets into its books (recorder/intake.py; docs/architecture.md, "Threat model")
        self.dropped: collections.Counter[str] = collections.Counter()
        self.gate = recorder_gate(keys, scenario.ids, direct, self._drop)
        self.bye_conflicts: list[str] = []  # byes whose sender said two different things
        self.dt_ns = scenario.run.dt * 1e9
        self.last_tick = scenario.run.ticks
        self.with_scene = (foxglove_available() if scene is None else scene) or live is not None
        self.segments: SegmentedSink | None = None
        split = SplitRule() if split is None else split  # the default: the chunk bound
        if split.bounded and isinstance(out, (str, Path)):
            # run_0000.mcap, run_0001.mcap, ... beside where run.mcap would be (docs/logs.md);
            # with only the chunk bound, run.mcap until the bound is reached
            out = Path(out)
            first = SegmentedSink.first_path(out, out.stem, split)
            inner = open_sink(first, live, chunk_bytes, keys.run_id, self.with_scene)
            assert inner is not None
            self.segments = SegmentedSink(inner, out.parent, out.stem, split, chunk_bytes)
        self.sink: Sink | SegmentedSink | None = (
            self.segments
            if self.segments is not None
            else open_sink(out, live, chunk_bytes, keys.run_id, self.with_scene)
        )
        self.writes_file = out is not None
        self.metrics = TickMetrics(scenario)
        self.metrics_ch = self._channel(
            METRICS_TOPIC, "json", METRICS_SCHEMA_NAME, "jsonschema", SCHEMA_BYTES
        )
        self.scene = None
        if self.with_scene:
            from foxglove import messages as fm

            from formation.recorder.scene import (
                EVENTS_TOPIC,
                SHELLS_TOPIC,
                SWARM_TOPIC,
                SceneBuilder,
            )

            self.scene = SceneBuilder(scenario)
            self.scene_ch = {}
            for topic, kind in (
                (SWARM_TOPIC, fm.SceneUpdate),
                (SHELLS_TOPIC, fm.SceneUpdate),
                (EVENTS_TOPIC, fm.Log),
            ):
                sch = kind.get_schema()
                self.scene_ch[topic] = self._channel(
                    topic, sch.encoding, sch.name, sch.encoding, bytes(sch.data)
                )
        self.channels: dict[str, Any] = {}
        self.alive_ch = (
            self._raw_channel(LIVELINESS_TOPIC, "formation.liveliness")
            if self.writes_file
            else None
        )
        self.streams: dict[tuple[str, Any], _Stream] = {}
        self.received: dict[str, int] = {}
        self.byes: dict[
            str, dict[str, Any]
        ] = {}  # 'world', 'agent/3', ...: the bye's counters (+ src)
        self.undecodable: dict[str, int] = {}
        self.latest_ns = 0
        self.frames = 0
        self.metric_messages = 0
        self.last_flush = time.monotonic()
        self.orchestrator_bye_at: float | None = None
        self.closed = False
        self.present: set[str] = set()
        self.seen_orchestrator = False
        self.failures = 0  # messages whose handling raised (reported; should stay 0)
        self.relay_next = 0  # the next world/relay message number
        self.relay_lost = 0
        self.derived = (
            0  # Foxglove, metrics and liveliness messages written (not messages of the run)
        )

    # ---- writing ---------------------------------------------------------------------------

    @property
    def channel_set(self) -> str:
        """What the file holds besides the raw channels, in words."""
        if self.with_scene:
            return (
                "the raw channels, /metrics and the Foxglove scene (/scene/swarm, /scene/shells, "
                "/events)"
            )
        return (
            "the raw channels and /metrics; no Foxglove scene (it needs foxglove-sdk: "
            "pip install 'formation-swarm[foxglove]')"
        )

    def _channel(
        self,
        topic: str,
        message_encoding: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
    ) -> Any:
        if self.sink is None:
            return None
        return self.sink.channel(topic, message_encoding, schema_name, schema_encoding, schema_data)

    def _raw_channel(self, topic: str, schema: str) -> Any:
        """A channel of msgpack bytes (a key of the run, /liveliness): a schema name, no schema
        data."""
        return self._channel(topic, RAW_ENCODING, schema, "", b"")

    def _write(self, channel: Any, data: bytes, log_ns: int) -> None:
        if self.sink is not None and channel is not None:
            self.sink.log(channel, data, log_ns)

    def _derived(self, channel: Any, data: bytes, log_ns: int) -> None:
        """A Foxglove or metrics message (into the file, and to the live view)."""
        self._write(channel, data, log_ns)
        self.derived += 1

    @property
    def server(self) -> Any:
        """The live view's WebSocket server, or None."""
        return getattr(self.sink, "server", None)

    @property
    def writer(self) -> Sink | SegmentedSink | None:
        """The file's writer, or None (no file, or closed)."""
        return self.sink if self.writes_file and not self.closed else None

    def write_metadata(self, name: str, data: dict[str, str]) -> None:
        if self.sink is not None and self.writes_file:
            self.sink.metadata(name, data)
            self.sink.flush()

    def start_metadata(self, extra: dict[str, str] | None = None) -> None:
        """The run's metadata (scenario as run, versions, git commit): written first."""
        sc = self.scenario
        run = {
            "format": LOG_FORMAT,
            "run_id": self.keys.run_id,
            "prefix": self.keys.prefix,
            "scenario_name": sc.name,
            "scenario_source": sc.source,
            "followers": str(sc.n),
            "dim": str(sc.dim),
            "dt": repr(sc.run.dt),
            "ticks": str(sc.run.ticks),
            "seed": str(sc.run.seed),
            "started_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "host": platform.node(),
            "schema_version": str(SCHEMA_VERSION),  # of the run's messages (contract/messages/)
            **versions(),
            **(extra or {}),
        }
        self.write_metadata(META_RUN, run)
        self.write_metadata(
            META_SCENARIO,
            {
                "name": sc.name,
                "source": sc.source,
                "seed": str(sc.run.seed),
                "json": json.dumps(dict(sc.raw), sort_keys=True, default=str),
                "overrides": json.dumps(list(sc.overrides)),
            },
        )

    def _drop(self, cause: str) -> None:
        self.dropped[cause] += 1

    def on_sample(self, key: str, payload: bytes) -> None:
        """One message of the run's key space, as received: through the recorder's gate
        (``recorder/intake.py``): a key of no process of the run is dropped; on a key of the
        run, what fails the checks is written but kept out of the books."""
        if self.closed:
            return
        if key not in self.gate.senders:
            self._drop(KEY)
            return
        rel = key.removeprefix(self.head)
        obj = accept(self.gate, key, payload, None)
        if rel == WORLD_RELAY:
            if obj is not None:
                self._on_relay(payload)
        else:
            self._record(rel, key, payload, obj, checked=True)

    def _record(
        self,
        rel: str,
        key: str | None,
        payload: bytes,
        obj: Any = None,
        checked: bool = False,
    ) -> None:
        """Write one message (``rel``: its key after the run prefix) and do its bookkeeping.
        ``checked``: ``obj`` is what the gate let through (None: refused, written only); else
        the message is a relayed copy, decoded here."""
        if not checked:
            try:
                obj = unpackb(payload, raw=False, strict_map_key=False)
            except Exception:  # noqa: BLE001  whatever msgpack refuses is counted as undecodable
                obj = None
        k = obj.get("k") if type(obj) is dict else None
        if type(k) is int and k >= 0:
            log_ns = int(k * self.dt_ns + 0.5)
            self.latest_ns = max(self.latest_ns, log_ns)
        else:
            log_ns = self.latest_ns
        if self.writes_file:
            cid = self.channels.get(rel)
            if cid is None:
                cid = self.channels[rel] = self._raw_channel(
                    key or self.head + rel, schema_name(rel)
                )
            self._write(cid, payload, log_ns)
        self.received[rel] = self.received.get(rel, 0) + 1
        if checked and obj is None:  # refused by the gate (counted by cause): no books
            return
        if obj is None or type(obj.get("seq")) is not int:
            self.undecodable[rel] = self.undecodable.get(rel, 0) + 1
            return
        src = obj.get("src")
        bye_head = rel_bye("")
        if rel.startswith(bye_head):
            counters = obj.get("counters")
            self._on_bye(
                rel[len(bye_head) :],
                {"src": src, **(counters if isinstance(counters, dict) else {})},
            )
            if rel == rel_bye("orchestrator"):
                self.orchestrator_bye_at = time.monotonic()
            return
        seq = obj["seq"]
        st = self.streams.get((rel, src))
        if st is None:
            st = self.streams[(rel, src)] = _Stream()
        if seq != st.last + 1:
            if seq > st.last + 1:
                st.gaps += seq - st.last - 1
            else:  # the numbering restarted: a new process on this key (a restarted follower)
                st.instances += 1
                st.gaps += seq
        st.last = seq
        st.received += 1
        kind = obj.get("type")
        if kind == "state":
            self._on_state(payload, obj, log_ns)
        elif kind == "builds":
            self._on_builds(payload)
        elif kind == "event" and self.scene is not None:
            from formation.recorder.scene import EVENTS_TOPIC

            log = self.scene.event_log(obj, log_ns, wall_ns=time.time_ns())
            self._derived(self.scene_ch[EVENTS_TOPIC], log.encode(), log_ns)

    def _on_bye(self, name: str, bye: dict[str, Any]) -> None:
        """A process's bye. A second, different bye of one sender is a ``conflict`` (a forgery,
        or a second process of that name): never first come, first served. Its counts of each
        key are merged by the larger (a forged claim shows as a loss, loudly) and the recording
        is marked not verified for it."""
        had = self.byes.get(name)
        if had is None or had == bye:
            self.byes[name] = bye
            return
        self._drop(CONFLICT)
        self.bye_conflicts.append(name)
        merged = {**had, **bye}
        sent = dict(had.get("sent_by_key") or {})
        for rel, count in (bye.get("sent_by_key") or {}).items():
            if type(count) is int and (type(sent.get(rel)) is not int or count > sent[rel]):
                sent[rel] = count
        merged["sent_by_key"] = sent
        self.byes[name] = merged

    def _on_relay(self, payload: bytes) -> None:
        """The world's copies of a tick's lockstep messages: each is recorded as if received."""
        from formation.contract.messages.recording import Relay
        from formation.contract.messages.wire import MessageError

        try:
            relay = Relay.decode(payload)
        except MessageError:
            self.undecodable[WORLD_RELAY] = self.undecodable.get(WORLD_RELAY, 0) + 1
            return
        seq = relay.seq
        if seq != self.relay_next:
            self.relay_lost += max(seq - self.relay_next, 0)
        self.relay_next = seq + 1
        for rel, data in relay.msgs:
            self._record(rel, None, data)

    def _on_builds(self, payload: bytes) -> None:
        """Every process's build as the orchestrator checked it at join, and the recorder's own:
        the metadata record ``formation.builds`` (one line per process, and all of it as JSON)."""
        from formation.contract.messages.control import Builds, ProcessBuild
        from formation.contract.messages.wire import MessageError

        try:
            message = Builds.decode(payload)
        except MessageError:
            return
        own = ProcessBuild(build_info(), platform.node(), "on this host")
        builds = {**message.builds, "recorder": own}
        lines = {
            name: f"{b.build.version} (commit {b.build.commit}, sources {b.build.sources}) "
            f"{b.where}".strip()
            for name, b in builds.items()
        }
        as_json = json.dumps({name: b.as_dict() for name, b in builds.items()}, sort_keys=True)
        self.write_metadata(META_BUILDS, {**lines, "json": as_json})
        self._write_platforms(message.platforms, {name: b.host for name, b in builds.items()})

    def _write_platforms(self, theirs: dict[str, PlatformInfo], hosts: dict[str, str]) -> None:
        """The metadata record ``formation.platforms``: every process's platform (the
        orchestrator's as it checked them at join, and the recorder's own) and host (one line
        each: 'lab2: x86_64 (avx avx2 fma ...), glibc 2.36, ...'), and all of it as JSON."""
        platforms = {**theirs, "recorder": platform_info()}
        lines = {name: f"{hosts.get(name, '?')}: {p.describe()}" for name, p in platforms.items()}
        as_json = json.dumps(
            {name: {**p.as_dict(), "host": hosts.get(name, "?")} for name, p in platforms.items()},
            sort_keys=True,
        )
        self.write_metadata(META_PLATFORMS, {**lines, "json": as_json})

    def _on_state(self, payload: bytes, obj: dict[str, Any], log_ns: int) -> None:
        """A tick's world state: its /metrics message, and a scene frame every few ticks."""
        from formation.contract.messages.recording import WorldState
        from formation.contract.messages.wire import MessageError

        try:
            st = WorldState.decode(payload)
        except MessageError:
            return
        if st.p.shape[0] != self.scenario.n or st.link_state.shape[0] != len(
            self.scenario.topology.edges
        ):
            return
        self._derived(self.metrics_ch, self.metrics.encode(st, log_ns), log_ns)
        self.metric_messages += 1
        k = obj["k"]
        if self.scene is None or not self.scene.wants(k, last=k >= self.last_tick):
            return
        from formation.recorder.scene import SHELLS_TOPIC, SWARM_TOPIC

        self._derived(self.scene_ch[SWARM_TOPIC], self.scene.swarm(st, log_ns).encode(), log_ns)
        self._derived(self.scene_ch[SHELLS_TOPIC], self.scene.shells(st, log_ns).encode(), log_ns)
        self.frames += 1

    def on_liveliness(self, key: str, alive: bool) -> None:
        if self.closed:
            return
        rel = key.removeprefix(self.head)
        if alive:
            self.present.add(rel)
            if rel == rel_alive("orchestrator"):
                self.seen_orchestrator = True
        else:
            self.present.discard(rel)
        if self.alive_ch is not None:
            self._write(
                self.alive_ch,
                msgpack.packb(
                    {"ver": 1, "type": "alive", "key": rel, "alive": alive, "wall": time.time()}
                ),
                self.latest_ns,
            )
            self.derived += 1

    def maybe_flush(self) -> None:
        now = time.monotonic()
        writer = self.writer
        if writer is not None and now - self.last_flush >= FLUSH_EVERY_S:
            writer.flush()
            self.last_flush = now

    # ---- the end -----------------------------------------------------------------------------

    def expected_byes(self) -> set[str]:
        """The byes the recorder must have before it can check the counts."""
        want = {"world", "orchestrator"}
        world = self.byes.get("world")
        if world:
            want |= {str(name) for name in world.get("byes", [])}
        return want

    def complete(self) -> bool:
        """Every bye is in (or the grace after the orchestrator's bye ran out)."""
        if self.orchestrator_bye_at is None:
            return False
        if self.expected_byes() <= set(self.byes):
            return True
        return time.monotonic() - self.orchestrator_bye_at > BYE_GRACE_S

    def summary(self, note: str | None = None) -> dict[str, Any]:
        """The counts: received, lost (gaps + what the byes say was sent and never arrived)."""
        lost_by_key: dict[str, int] = {}
        for (rel, _src), st in self.streams.items():
            if st.gaps:
                lost_by_key[rel] = lost_by_key.get(rel, 0) + st.gaps
        covered: set[tuple[str, Any]] = set()
        relay_lost = self.relay_lost
        for bye in self.byes.values():
            src = bye.get("src")
            for rel, count in (bye.get("sent_by_key") or {}).items():
                if not isinstance(count, int):
                    continue
                if (
                    rel == WORLD_RELAY
                ):  # transport, not a message of the run: its loss shows per key too
                    relay_lost += max(count - self.relay_next, 0)
                    continue
                seen = self.streams.get((rel, src))
                covered.add((rel, src))
                got = 0 if seen is None else seen.last + 1
                if count > got:
                    lost_by_key[rel] = lost_by_key.get(rel, 0) + count - got
        missing_byes = (
            sorted(self.expected_byes() - set(self.byes)) if self.orchestrator_bye_at else []
        )
        unverified = []
        for (rel, src), st in sorted(self.streams.items(), key=lambda x: x[0][0]):
            if (rel, src) not in covered:
                unverified.append(
                    f"{rel}: no final count from its publisher (checked by sequence numbers only)"
                )
            elif st.instances > 1:
                unverified.append(
                    f"{rel}: {st.instances} publisher processes in turn (restart); the ends of "
                    "all but the last checked by sequence numbers only"
                )
        for name in missing_byes:
            unverified.append(f"{rel_bye(name)}: not received")
        for name in sorted(set(self.bye_conflicts)):
            unverified.append(
                f"{rel_bye(name)}: two different byes of one sender (a forgery, or a second "
                "process of that name); its counts merged by the larger"
            )
        lost_by_key = {k: v for k, v in sorted(lost_by_key.items()) if v}
        lost = sum(lost_by_key.values())
        recorded = sum(self.received.values())
        return {
            "messages_recorded": recorded,
            "messages_sent": recorded + lost,
            "messages_lost": lost,
            "lost_by_key": lost_by_key,
            "received_by_key": dict(sorted(self.received.items())),
            "undecodable_by_key": dict(sorted(self.undecodable.items())),
            "dropped_by_cause": dict(sorted(self.dropped.items())),
            "unverified": unverified,
            "byes": sorted(self.byes),
            "scene_frames": self.frames,
            "metrics_messages": self.metric_messages,
            "foxglove_scene": self.with_scene,
            "log_messages_total": recorded + (self.derived if self.writes_file else 0),
            "recorder_failures": self.failures,
            "relay_lost": relay_lost,
            "end_s": self.latest_ns / 1e9,
            "segments": (
                [p.name for p in self.segments.files]
                if self.segments is not None and not self.segments.unsplit
                else []
            ),
            "complete": self.orchestrator_bye_at is not None and not missing_byes,
            "note": note,
        }

    def finish(self, note: str | None = None) -> dict[str, Any]:
        """Write the counts into the log and close it (and the live server)."""
        out = self.summary(note)
        self.closed = True
        if self.sink is not None:
            if self.writes_file:
                self.sink.metadata(
                    META_RECORDING,
                    {
                        "json": json.dumps(out, sort_keys=True),
                        "messages_recorded": str(out["messages_recorded"]),
                        "messages_lost": str(out["messages_lost"]),
                    },
                )
            self.sink.close()
            self.sink = None
        return out
