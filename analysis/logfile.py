"""Reading run logs (``run.mcap``): open and check them, summarise them, rebuild the trajectory,
and recover a damaged one. Every failure to read is a :class:`LogError`: one line, exit code 2.

A run log is an MCAP file holding (``docs/logs.md``):

* one channel per Zenoh key of the run (topic = the key ``formation/<run>/...``, message
  encoding ``msgpack``): the exact payload bytes of every message, in arrival order, with
  ``log_time`` = the message's simulated time (tick k -> k dt in ns);
* ``/liveliness`` (msgpack): every liveliness token that came or went;
* ``/metrics`` (JSON, with its JSON schema): one message a tick (``recorder/metrics.py``);
* Foxglove channels (``/scene/swarm``, ``/scene/shells``, ``/events``; protobuf; with
  foxglove-sdk only);
* metadata ``formation.run`` (log format, run id, versions, git commit...),
  ``formation.scenario`` (the scenario as run, JSON), ``formation.builds`` and
  ``formation.platforms`` (every process's build and platform, once all joined) and, once the
  recorder finished, ``formation.recording`` (counts, loss).

Every log format this version knows (``contract/logformat.py``: ``READABLE_FORMATS``) is read:
the raw channels, the metadata and the log times are the same in all of them, so the readers
here serve each alike; ``RunLog.format`` says what differs (the viewing channels' clock, the
``/metrics`` schema). A log of an unknown format is a :class:`LogError` naming it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from formation.contract.errors import UserError
from formation.contract.faults import Fault
from formation.contract.keys import EVENTS, WORLD_STATE, parse_rel_agent
from formation.contract.logformat import (  # noqa: F401  (re-exported for readers of logs)
    FORMATS,
    LIVELINESS_TOPIC,
    LOG_FORMAT,
    MAGIC,
    META_PLATFORMS,
    META_RECORDING,
    META_RUN,
    META_SCENARIO,
    RAW_ENCODING,
    READABLE_FORMATS,
    LogFormat,
)
from formation.contract.messages.control import Event
from formation.contract.messages.lockstep import OUT, decode_out
from formation.contract.messages.recording import WorldState
from formation.contract.messages.wire import LOG_VERSIONS, MessageError
from formation.contract.scenario import Scenario, scenario_from_dict


class LogError(UserError):
    """A log that cannot be read (missing, empty, truncated, foreign): one line, exit code 2."""


@dataclass
class ChannelInfo:
    id: int
    topic: str
    message_encoding: str
    schema_name: str
    count: int

    @property
    def is_run_key(self) -> bool:
        """A channel of the run's own messages (a Zenoh key), as opposed to a derived one."""
        return self.topic.startswith("formation/") and self.message_encoding == RAW_ENCODING


@dataclass
class RunLog:
    """An opened, checked run log. Iterate messages with :meth:`messages`."""

    path: Path
    run: dict[str, str]
    scenario: Scenario
    recording: dict[str, Any] | None
    channels: list[ChannelInfo]
    start_ns: int
    end_ns: int
    message_count: int
    metadata_names: list[str] = field(default_factory=list)
    # every process's platform by its name, with its "host" (formation.platforms; empty in a log
    # written before it was there)
    platforms: dict[str, dict[str, str]] = field(default_factory=dict)
    # a log in segments (analysis/segments.py): its files in order; empty: one file, ``path``
    files: list[Path] = field(default_factory=list)

    @property
    def paths(self) -> list[Path]:
        """The log's files, in order: its segments, or ``path`` alone."""
        return self.files or [self.path]

    @property
    def format(self) -> LogFormat:
        """The log's format (``contract/logformat.py``): metadata ``formation.run`` ``format``;
        open_log has checked that this version reads it."""
        return FORMATS[log_format_name(self.run)]

    @property
    def run_id(self) -> str:
        return self.run.get("run_id", "?")

    @property
    def prefix(self) -> str:
        return self.run.get("prefix", f"formation/{self.run_id}")

    @property
    def run_channels(self) -> list[ChannelInfo]:
        return [c for c in self.channels if c.is_run_key]

    @property
    def run_message_count(self) -> int:
        return sum(c.count for c in self.run_channels)

    def messages(self, topics: set[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
        """(topic, log_time ns, payload) in file (arrival) order, of the given topics or all."""
        from mcap.reader import make_reader

        for path in self.paths:  # a segmented log's files in order: one stream
            try:
                with open(path, "rb") as fh:
                    reader = make_reader(fh)
                    for _schema, channel, message in reader.iter_messages(
                        topics=None if topics is None else sorted(topics), log_time_order=False
                    ):
                        yield channel.topic, message.log_time, message.data
            except LogError:
                raise
            except Exception as exc:  # noqa: BLE001  (mcap raises several types for damaged data)
                raise LogError(
                    f"{path}: damaged MCAP data ({type(exc).__name__}: {exc}); "
                    f"try 'formation log recover {path} OUT'"
                ) from None

    @property
    def schema_version(self) -> int | None:
        """The message schema version of the run's messages (``contract/messages/wire.py``): from
        the metadata, or (logs written before it was there) from the first run message."""
        ver = self.run.get("schema_version")
        if ver is not None and str(ver).isdigit():
            return int(ver)
        import msgpack

        for _topic, _ns, payload in self.messages({c.topic for c in self.run_channels}):
            try:
                obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
            except (ValueError, msgpack.UnpackException):
                obj = None  # a message that does not decode says nothing
            if isinstance(obj, dict) and type(obj.get("ver")) is int:
                return int(obj["ver"])
        return None

    def relative(self, topic: str) -> str:
        head = self.prefix + "/"
        return topic.removeprefix(head)


def _fail(path: Path, message: str) -> LogError:
    return LogError(f"{path}: {message}")


def log_format_name(run: dict[str, str]) -> str:
    """The format a log's ``formation.run`` metadata names ("1" where it names none: the first
    logs)."""
    return str(run.get("format", "1"))


def open_log(path: str | Path) -> RunLog:
    """Open a run log and check that it is one: a clear :class:`LogError` otherwise. A log in
    segments (a run folder of ``run_0000.mcap``, ..., one of them, or the absent ``run.mcap``
    beside them) is opened as one log (``analysis/segments.py``)."""
    from formation.analysis.segments import SegmentError, open_segments, segment_set

    path = Path(path)
    segments = segment_set(path)  # a log in segments (run_0000.mcap, ...): read as one
    if segments is not None:
        try:
            return open_segments(segments, open_file)
        except SegmentError as exc:
            raise LogError(str(exc)) from None
    return open_file(path)


def open_file(path: Path) -> RunLog:
    """Open one MCAP file of a run log (the whole log, or one of its segments) and check it."""
    from mcap.reader import make_reader

    if not path.exists():
        raise _fail(path, "no such file")
    if path.is_dir():
        candidate = path / "run.mcap"
        if candidate.is_file():
            path = candidate
        else:
            raise _fail(path, "is a directory without a run.mcap")
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            head = fh.read(len(MAGIC))
            if size >= 2 * len(MAGIC):
                fh.seek(size - len(MAGIC))
                tail = fh.read(len(MAGIC))
            else:
                tail = b""
    except OSError as exc:
        raise _fail(path, f"cannot read: {exc.strerror or exc}") from None
    if size == 0:
        raise _fail(path, "empty file (0 bytes): not a run log")
    if head != MAGIC:
        raise _fail(path, "not an MCAP file (it does not start with the MCAP magic bytes)")
    if tail != MAGIC:
        raise _fail(
            path,
            "truncated MCAP file (no end magic: the recorder did not finish); "
            f"repair it with 'formation log recover {path} OUT'",
        )
    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            summary = reader.get_summary()
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    except Exception as exc:  # noqa: BLE001  (mcap raises several types for a damaged file)
        raise _fail(
            path,
            f"damaged MCAP file ({type(exc).__name__}: {exc}); "
            f"try 'formation log recover {path} OUT'",
        ) from None
    if summary is None:
        raise _fail(
            path,
            "MCAP file without a summary section (truncated or unfinished); "
            f"repair it with 'formation log recover {path} OUT'",
        )
    if META_RUN not in metadata or META_SCENARIO not in metadata:
        raise _fail(
            path,
            f"an MCAP file, but not a formation run log (no '{META_RUN}' metadata: "
            "written by another tool?)",
        )
    fmt = log_format_name(metadata[META_RUN])
    if fmt not in FORMATS:
        raise _fail(
            path,
            f"log format {fmt!r}, written by formation "
            f"{metadata[META_RUN].get('package_version', '?')}; this version reads log formats "
            f"{', '.join(READABLE_FORMATS)} (upgrade formation to read it)",
        )
    try:
        raw = json.loads(metadata[META_SCENARIO]["json"])
        overrides = json.loads(metadata[META_SCENARIO].get("overrides", "[]"))
        scenario = scenario_from_dict(
            raw,
            source=metadata[META_SCENARIO].get("source", str(path)),
            applied=[str(o) for o in overrides],
        )
    except UserError as exc:
        raise _fail(path, f"its scenario does not validate: {exc}") from None
    except (KeyError, ValueError, TypeError) as exc:
        raise _fail(
            path, f"its scenario metadata is unreadable ({type(exc).__name__}: {exc})"
        ) from None
    recording = None
    if META_RECORDING in metadata:
        try:
            recording = json.loads(metadata[META_RECORDING]["json"])
        except (KeyError, ValueError):
            recording = None
    platforms = _platforms(metadata.get(META_PLATFORMS))
    counts = dict(summary.statistics.channel_message_counts) if summary.statistics else {}
    channels = []
    for cid, ch in sorted(summary.channels.items()):
        schema = summary.schemas.get(ch.schema_id)
        channels.append(
            ChannelInfo(
                cid,
                ch.topic,
                ch.message_encoding,
                schema.name if schema else "",
                int(counts.get(cid, 0)),
            )
        )
    stats = summary.statistics
    return RunLog(
        path=path,
        run=metadata[META_RUN],
        scenario=scenario,
        recording=recording,
        channels=channels,
        start_ns=int(stats.message_start_time) if stats else 0,
        end_ns=int(stats.message_end_time) if stats else 0,
        message_count=int(stats.message_count) if stats else sum(c.count for c in channels),
        metadata_names=sorted(metadata),
        platforms=platforms,
    )


def _platforms(record: dict[str, str] | None) -> dict[str, dict[str, str]]:
    """The processes' platforms of a ``formation.platforms`` record (none when it is missing or
    unreadable: a log of an older build)."""
    try:
        data = json.loads((record or {}).get("json", "{}"))
    except ValueError:
        return {}
    if not isinstance(data, dict):
        return {}
    return {
        str(name): {str(k): str(v) for k, v in p.items()}
        for name, p in data.items()
        if isinstance(p, dict)
    }


def platforms_by_host(platforms: dict[str, dict[str, str]]) -> list[tuple[str, list[str], str]]:
    """(host, its processes, the platform in one line) for each host and platform of a log, the
    processes in the run's order: orchestrator, world, leader, followers by id, recorder
    (``contract/fingerprint.py``)."""
    from formation.contract.fingerprint import PlatformInfo

    roles = ("orchestrator", "world", "leader", "agent", "recorder")

    def order(name: str) -> tuple[int, int, str]:
        role, _, rest = name.partition(" ")
        digits = rest.split(" ")[0]
        rank = roles.index(role) if role in roles else len(roles)
        return rank, int(digits) if digits.isdigit() else 0, name

    groups: dict[tuple[str, str], list[str]] = {}
    for name, data in sorted(platforms.items(), key=lambda item: order(item[0])):
        info = PlatformInfo.from_dict(data)
        line = info.describe() if info is not None else "unreadable"
        groups.setdefault((data.get("host", "?"), line), []).append(name)
    return [(host, names, line) for (host, line), names in groups.items()]


# --------------------------------------------------------------------------------------------
# The trajectory and events of a log
# --------------------------------------------------------------------------------------------


def load_trajectory(log: RunLog) -> tuple[Any, list[dict[str, Any]]]:
    """The run's Trajectory, rebuilt from its ``world/state`` messages, and its loss / rejoin
    events (for ``analysis.metrics.compute_metrics``)."""
    from formation.contract.trajectory import Trajectory

    sc = log.scenario
    state_topic, events_topic = f"{log.prefix}/{WORLD_STATE}", f"{log.prefix}/{EVENTS}"
    rows: dict[int, WorldState] = {}
    events: list[dict[str, Any]] = []
    for topic, _t, payload in log.messages({state_topic, events_topic}):
        try:
            if topic == state_topic:
                st = WorldState.decode(payload, LOG_VERSIONS)
                rows[st.k] = st
            else:
                ev = Event.decode(payload, LOG_VERSIONS)
                if ev.src != "world":
                    continue
                if ev.name in ("lost", "rejoin"):
                    events.append({"k": ev.k, "event": ev.name, **ev.details()})
                elif ev.name == "abort" and ev.follower is not None:
                    events.append(
                        {
                            "k": ev.k,
                            "event": "lost",
                            "follower": ev.follower,
                            "cause": ev.cause or "",
                        }
                    )
        except MessageError as exc:
            raise LogError(f"{log.path}: a {topic} message does not decode ({exc})") from None
    if not rows:
        raise LogError(
            f"{log.path}: no world states in the log (recorded with an older version, or "
            "the run never started)"
        )
    last = max(rows)
    missing = [k for k in range(last + 1) if k not in rows]
    if missing:
        raise LogError(
            f"{log.path}: world states of {len(missing)} ticks are missing (first: tick "
            f"{missing[0]}); the log is incomplete"
        )
    n, m = sc.n, sc.dim
    traj = Trajectory.empty(last, n, m, list(sc.topology.edges))
    for k in range(last + 1):
        st = rows[k]
        if st.p.shape != (n, m) or st.link_state.shape != (len(sc.topology.edges),):
            raise LogError(
                f"{log.path}: tick {k}'s world state does not fit the scenario "
                f"({st.p.shape[0]} followers, {st.link_state.shape[0]} links)"
            )
        traj.t[k] = st.t
        traj.p[k], traj.v[k] = st.p, st.v
        traj.p0hat[k], traj.v0hat[k] = st.p0hat, st.v0hat
        traj.p0[k], traj.v0[k] = st.p0, st.v0
        traj.record_links(k, st.link_state, st.leader_up, st.active)
        if k > 0:
            traj.u[k - 1] = st.u_prev if st.u_prev is not None else np.zeros((n, m))
            traj.u0[k - 1] = st.u0_prev if st.u0_prev is not None else np.zeros(m)
    events.sort(key=lambda e: e["k"])
    return traj, events


def network_drops(log: RunLog) -> dict[str, int]:
    """Network links: per path "j->i", the ticks follower i's law went without j's data because
    it did not arrive in time (each out's ``nw``); a log of emulated links has none."""
    topics = {
        c.topic for c in log.run_channels if parse_rel_agent(log.relative(c.topic)) is not None
    }
    drops: dict[tuple[int, int], int] = {}
    for _topic, _ns, payload in log.messages(topics):
        try:
            out = decode_out(payload, log.scenario.dim)
        except MessageError:
            continue  # an older schema, or a message the run dropped too
        for j in out.unheard if out.type == OUT else ():
            drops[(out.src, j)] = drops.get((out.src, j), 0) + 1
    return {f"{j}->{i}": n for (i, j), n in sorted(drops.items())}


# --------------------------------------------------------------------------------------------
# formation info
# --------------------------------------------------------------------------------------------


def log_info(path: str | Path) -> dict[str, Any]:
    """What ``formation info`` shows, as a dict."""
    log = open_log(path)
    sc = log.scenario
    rec = log.recording or {}
    dt = sc.run.dt
    return {
        "log": str(log.path),
        "bytes": sum(os.path.getsize(p) for p in log.paths),
        "segments": [str(p) for p in log.files],
        "run_id": log.run_id,
        "scenario": sc.name,
        "seed": sc.run.seed,
        "overrides": list(sc.overrides),
        "faults": [f.as_dict() for f in sc.faults],
        "followers": sc.n,
        "dim": sc.dim,
        "dt": dt,
        "ticks_planned": sc.run.ticks,
        "duration_s": round((log.end_ns - log.start_ns) / 1e9, 9),
        "start_s": log.start_ns / 1e9,
        "end_s": log.end_ns / 1e9,
        "messages": log.message_count,
        "run_messages": log.run_message_count,
        "finished": bool(rec),  # the recorder wrote its counts
        "complete": bool(rec.get("complete")),  # ... after every process said bye
        "messages_sent": rec.get("messages_sent"),
        "messages_recorded": rec.get("messages_recorded"),
        "messages_lost": rec.get("messages_lost"),
        "lost_by_key": rec.get("lost_by_key", {}),
        "unverified": rec.get("unverified", []),
        "recorder_note": rec.get("note"),
        "run": log.run,
        "schema_version": log.schema_version,
        "log_format": log.format.name,
        "platforms": log.platforms,
        "channels": [
            {
                "topic": c.topic,
                "encoding": c.message_encoding,
                "schema": c.schema_name,
                "messages": c.count,
            }
            for c in log.channels
        ],
    }


def print_info(info: dict[str, Any]) -> None:
    run = info["run"]
    lines = [
        (
            f"{info['log']}: run {info['run_id']} of scenario {info['scenario']} "
            f"({info['followers']} followers, {info['dim']}-D, dt {info['dt']:g} s)"
        ),
        f"  inputs        seed {info['seed']}"
        + "".join(f"; --set {o}" for o in info["overrides"])
        + "".join(f"; fault {Fault.from_dict(f).describe()}" for f in info["faults"]),
        (
            f"  recorded      {run.get('started_utc', '?')} by formation "
            f"{run.get('package_version', '?')} (git {run.get('git_commit', 'unknown')[:12]}), "
            f"zenoh {run.get('zenoh_version', '?')}, python {run.get('python_version', '?')}"
        ),
        (
            f"  duration      {info['duration_s']:.3f} s simulated "
            f"({info['start_s']:g} .. {info['end_s']:g} s; {info['ticks_planned']} ticks planned)"
        ),
        (
            f"  messages      {info['messages']:,} in all; {info['run_messages']:,} of the run on "
            f"{sum(1 for c in info['channels'] if c['topic'].startswith('formation/'))} keys"
        ),
        f"  size          {info['bytes']:,} bytes"
        + (f" in {len(info['segments'])} segments" if info.get("segments") else ""),
        f"  messages of   schema version {info['schema_version']}",
        f"  log format    {info['log_format']} ({FORMATS[info['log_format']].summary})",
    ]
    hosts = platforms_by_host(info.get("platforms") or {})
    for n, (host, names, line) in enumerate(hosts):
        head = "  platform      " if n == 0 else " " * 16
        lines.append(f"{head}{host} ({', '.join(names)}): {line}")
    if not hosts:
        lines.append(
            "  platform      not in the log (an older build's, or the run stopped before every "
            "process joined)"
        )
    if not info["finished"]:
        lines.append(
            "  loss          unknown: the recorder did not finish (no final counts in the log)"
        )
    elif info["messages_lost"]:
        lines.append(
            f"  loss          LOST {info['messages_lost']:,} of {info['messages_sent']:,} "
            "messages sent: "
            + ", ".join(f"{k} {v}" for k, v in sorted(info["lost_by_key"].items()))
        )
    elif not info["complete"]:
        lines.append(
            f"  loss          none found in the {info['messages_recorded']:,} messages recorded, "
            "but the recording ended before every process said bye"
        )
    else:
        lines.append(
            f"  loss          none: {info['messages_recorded']:,} of {info['messages_sent']:,} "
            "messages sent were recorded"
        )
    for item in info["unverified"]:
        lines.append(f"  unverified    {item}")
    if info.get("recorder_note"):
        lines.append(f"  note          {info['recorder_note']}")
    lines.append("  channels")
    width = max((len(c["topic"]) for c in info["channels"]), default=10)
    for c in info["channels"]:
        lines.append(
            f"    {c['topic']:<{width}}  {c['encoding']:<8}  {c['schema']:<22} {c['messages']:>9,}"
        )
    print("\n".join(lines))


# --------------------------------------------------------------------------------------------
# formation log recover
# --------------------------------------------------------------------------------------------


def recover(src: str | Path, dst: str | Path) -> dict[str, Any]:
    """Write to ``dst`` a valid MCAP file with everything readable in ``src`` (a log whose writer
    was killed, or cut short): schemas, channels, metadata and messages up to the first damaged
    record. Raises :class:`LogError` if ``src`` is not an MCAP file at all."""
    from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise _fail(src, "no such file")
    if dst.exists():
        raise LogError(f"{dst}: already exists; give another output path")
    size = src.stat().st_size
    with open(src, "rb") as fh:
        if fh.read(len(MAGIC)) != MAGIC:
            raise _fail(
                src,
                "not an MCAP file (it does not start with the MCAP magic bytes): nothing to "
                "recover",
            )
    tmp = dst.with_name(dst.name + ".part")
    counts = {"messages": 0, "channels": 0, "schemas": 0, "metadata": 0, "attachments": 0}
    stopped = None
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    header = None
    dst.parent.mkdir(parents=True, exist_ok=True)
    # the writer string is this project's (the original's is gone with its header: the mcap
    # library writes its own), and the data section carries a CRC the original did not
    from formation.contract.version import build_info

    library = f"formation {build_info().version} (formation log recover, mcap)"
    with open(src, "rb") as fin, open(tmp, "wb") as fout:
        writer = Writer(
            fout, chunk_size=1 << 20, compression=CompressionType.ZSTD, enable_data_crcs=True
        )
        started = False

        def start(profile: str = "") -> None:
            nonlocal started
            if not started:
                writer.start(profile=profile, library=library)
                started = True

        reader = StreamReader(fin, skip_magic=False, emit_chunks=False)
        try:
            for record in reader.records:
                if isinstance(record, Header):
                    header = record
                    start(record.profile)
                elif isinstance(record, Schema):
                    start()
                    if record.id not in schema_ids:
                        schema_ids[record.id] = writer.register_schema(
                            record.name, record.encoding, record.data
                        )
                        counts["schemas"] += 1
                elif isinstance(record, Channel):
                    start()
                    if record.id not in channel_ids:
                        channel_ids[record.id] = writer.register_channel(
                            record.topic,
                            record.message_encoding,
                            schema_ids.get(record.schema_id, 0),
                            dict(record.metadata),
                        )
                        counts["channels"] += 1
                elif isinstance(record, Message):
                    start()
                    if record.channel_id in channel_ids:
                        writer.add_message(
                            channel_ids[record.channel_id],
                            record.log_time,
                            record.data,
                            record.publish_time,
                            record.sequence,
                        )
                        counts["messages"] += 1
                elif isinstance(record, Metadata):
                    start()
                    writer.add_metadata(record.name, dict(record.metadata))
                    counts["metadata"] += 1
                elif isinstance(record, Attachment):
                    start()
                    writer.add_attachment(
                        record.create_time,
                        record.log_time,
                        record.name,
                        record.media_type,
                        record.data,
                    )
                    counts["attachments"] += 1
        except Exception as exc:  # noqa: BLE001  (the first damaged or cut record ends the salvage)
            name = type(exc).__name__
            if name in ("EndOfFile", "RecordLengthLimitExceeded"):
                stopped = (
                    f"an unfinished record at byte {fin.tell():,} of {size:,} (the writer was "
                    "killed before it closed its last chunk)"
                )
            else:
                stopped = f"{name}: {exc}" if str(exc) else name
        start()
        writer.finish()
    tmp.replace(dst)
    return {
        "src": str(src),
        "dst": str(dst),
        "src_bytes": size,
        "dst_bytes": dst.stat().st_size,
        "complete": stopped is None,
        "stopped_at": stopped,
        "profile": header.profile if header else None,
        "library": header.library if header else None,  # the original's writer
        **counts,
    }
