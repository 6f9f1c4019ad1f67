"""``formation log filter IN OUT``: a run log cut down to some topics and a window of simulated
time, that is still a run log (docs/logs.md, "Log tools").

Unlike ``mcap filter`` (which drops them unless asked), it keeps every metadata record (the run,
the scenario, the builds, the recorder's counts) and every attachment, so ``formation info``
reads the result, and it writes a ``formation.filter`` record saying what it left out: per key of
the run, the messages dropped. ``formation replay --verify`` needs every message of the run;
on a filtered log it runs when the filter dropped none of them (only derived channels such as
``/scene/*`` or ``/metrics``), and otherwise says, in one line, what is missing
(:func:`verify_blocker`). A segmented log is filtered into one file.

Topics are chosen by glob (``--topics``, on the whole topic or on the key after the run's prefix:
``world/state``, ``agent/*/out``) or by regex as ``mcap filter`` does (``-y`` include, ``-n``
exclude; anchored at both ends); times are seconds of simulated time, ``start <= t < end``.
"""

from __future__ import annotations

import fnmatch
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from formation.analysis.logfile import LogError, RunLog, open_log
from formation.contract.segments import META_SEGMENT

META_FILTER = "formation.filter"


@dataclass(frozen=True)
class TopicSelection:
    """Which topics: included by glob or regex (none given: every topic), less the excluded."""

    globs: tuple[str, ...] = ()
    include_regex: tuple[str, ...] = ()
    exclude_regex: tuple[str, ...] = ()

    def compiled(self) -> tuple[list[re.Pattern[str]], list[re.Pattern[str]]]:
        def anchored(rx: str) -> re.Pattern[str]:
            try:
                return re.compile(
                    ("" if rx.startswith("^") else "^") + rx + ("" if rx.endswith("$") else "$")
                )
            except re.error as exc:
                raise LogError(f"topic regex {rx!r}: {exc}") from None

        return [anchored(r) for r in self.include_regex], [anchored(r) for r in self.exclude_regex]

    def matcher(self, prefix: str) -> Any:
        """A function topic -> kept?"""
        inc, exc = self.compiled()
        head = prefix + "/"

        def keep(topic: str) -> bool:
            names = (topic, topic.removeprefix(head)) if topic.startswith(head) else (topic,)
            if self.globs or inc:
                hit = any(fnmatch.fnmatchcase(n, g) for n in names for g in self.globs) or any(
                    r.match(n) for n in names for r in inc
                )
                if not hit:
                    return False
            return not any(r.match(n) for n in names for r in exc)

        return keep

    def describe(self) -> str:
        parts = [*(f"--topics {g}" for g in self.globs)]
        parts += [f"-y {r}" for r in self.include_regex] + [f"-n {r}" for r in self.exclude_regex]
        return " ".join(parts) or "every topic"


@dataclass(frozen=True)
class TimeWindow:
    """Seconds of simulated time, ``start <= t < end`` (None: open)."""

    start_s: float | None = None
    end_s: float | None = None

    def __post_init__(self) -> None:
        if self.start_s is not None and self.end_s is not None and self.end_s <= self.start_s:
            raise LogError(f"--end {self.end_s:g} is not after --start {self.start_s:g}")

    def bounds_ns(self, origin_ns: int) -> tuple[int, int | None]:
        lo = origin_ns + (round(self.start_s * 1e9) if self.start_s is not None else 0)
        hi = origin_ns + round(self.end_s * 1e9) if self.end_s is not None else None
        return (lo if self.start_s is not None else -1), hi

    def describe(self) -> str:
        if self.start_s is None and self.end_s is None:
            return "the whole run"
        a = "the start" if self.start_s is None else f"{self.start_s:g} s"
        b = "the end" if self.end_s is None else f"{self.end_s:g} s"
        return f"{a} to {b}"


def time_origin_ns(log: RunLog) -> int:
    """The log time of simulated time 0. Every log format so far logs simulated time from 0
    (k dt; docs/logs.md, "Log formats"), so 0: the one place to change if a format ever
    logs another clock."""
    del log
    return 0


@dataclass
class FilterResult:
    src: str
    dst: str
    messages: int
    channels: int
    metadata: int
    attachments: int
    dropped_run_messages: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def filter_log(
    src: str | Path, dst: str | Path, topics: TopicSelection, window: TimeWindow
) -> FilterResult:
    """Write to ``dst`` the messages of ``src`` (a run log, or a log in segments) on the chosen
    topics within the window, every metadata record and attachment, and a ``formation.filter``
    record. A filter that keeps no message writes nothing and raises :class:`LogError`."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    from formation.contract.version import build_info

    log = open_log(src)
    dst = Path(dst)
    if dst.exists():
        raise LogError(f"{dst}: already exists; give another output path")
    keep_topic = topics.matcher(log.prefix)
    lo, hi = window.bounds_ns(time_origin_ns(log))
    kept_channels = [c for c in log.channels if keep_topic(c.topic)]
    if not kept_channels:
        raise LogError(
            f"{log.path}: the filter ({topics.describe()}) matches none of its "
            f"{len(log.channels)} topics: nothing to write"
        )
    metadata: list[tuple[str, dict[str, str]]] = []
    attachments: list[Any] = []
    seen: set[str] = set()
    for path in log.paths:
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            for m in reader.iter_metadata():
                if m.name == META_SEGMENT:
                    continue  # the output is one file
                mark = json.dumps([m.name, sorted(m.metadata.items())])
                if mark not in seen:
                    seen.add(mark)
                    metadata.append((m.name, dict(m.metadata)))
            for a in reader.iter_attachments():
                mark = json.dumps([a.name, a.media_type, a.log_time, len(a.data)])
                if mark not in seen:
                    seen.add(mark)
                    attachments.append(a)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".part")
    kept = 0
    dropped: dict[str, int] = {}
    run_head = log.prefix + "/"
    try:
        with open(tmp, "wb") as out:
            w = Writer(
                out, chunk_size=1 << 20, compression=CompressionType.ZSTD, enable_data_crcs=True
            )
            w.start(
                profile="", library=f"formation {build_info().version} (formation log filter, mcap)"
            )
            ids: dict[str, int] = {}
            for path in log.paths:
                with open(path, "rb") as fh:
                    for schema, channel, msg in make_reader(fh).iter_messages(log_time_order=False):
                        topic = channel.topic
                        inside = msg.log_time >= lo and (hi is None or msg.log_time < hi)
                        if not (inside and keep_topic(topic)):
                            if topic.startswith(run_head) and channel.message_encoding == "msgpack":
                                rel = topic[len(run_head) :]
                                dropped[rel] = dropped.get(rel, 0) + 1
                            continue
                        cid = ids.get(topic)
                        if cid is None:
                            sid = (
                                w.register_schema(schema.name, schema.encoding, schema.data)
                                if schema is not None
                                else 0
                            )
                            cid = ids[topic] = w.register_channel(
                                topic, channel.message_encoding, sid, dict(channel.metadata)
                            )
                        w.add_message(cid, msg.log_time, msg.data, msg.publish_time, msg.sequence)
                        kept += 1
            if kept == 0:
                raise LogError(
                    f"{log.path}: the filter ({topics.describe()}; {window.describe()}) keeps "
                    "no message: nothing to write"
                )
            for name, data in metadata:
                w.add_metadata(name, data)
            for a in attachments:
                w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
            w.add_metadata(
                META_FILTER,
                {
                    "source": str(log.path if len(log.paths) == 1 else log.path.parent),
                    "topics": topics.describe(),
                    "window": window.describe(),
                    "messages": str(kept),
                    "dropped_run_messages": str(sum(dropped.values())),
                    "dropped_by_key": json.dumps(dict(sorted(dropped.items()))),
                },
            )
            w.finish()
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(dst)
    return FilterResult(
        str(log.path if len(log.paths) == 1 else log.path.parent),
        str(dst),
        kept,
        len(ids),
        len(metadata) + 1,
        len(attachments),
        dict(sorted(dropped.items())),
    )


def filter_record(log: RunLog) -> dict[str, str] | None:
    """The ``formation.filter`` record of a filtered log (the last), or None."""
    if META_FILTER not in log.metadata_names:
        return None
    from formation.analysis.segments import metadata_records

    found = None
    for path in log.paths:
        for name, data in metadata_records(path):
            if name == META_FILTER:
                found = data
    return found


def verify_blocker(log: RunLog) -> str | None:
    """Why ``--verify`` cannot check this filtered log (what the filter left out that it needs),
    or None (not filtered, or no message of the run left out)."""
    rec = filter_record(log)
    if rec is None:
        return None
    try:
        dropped = json.loads(rec.get("dropped_by_key", "{}"))
    except ValueError:
        dropped = {}
    if not dropped:
        return None
    keys = sorted(dropped.items(), key=lambda kv: (-kv[1], kv[0]))
    shown = ", ".join(f"{k} {n:,}" for k, n in keys[:6]) + (
        f", and {len(keys) - 6} more keys" if len(keys) > 6 else ""
    )
    return (
        f"a filtered log ({rec.get('topics', '?')}; {rec.get('window', '?')}; from "
        f"{rec.get('source', '?')}): --verify needs every message of the run, and "
        f"{sum(dropped.values()):,} of them were left out: {shown}; verify the source log, or "
        "filter out only derived channels (/metrics, /scene/*, /events, /liveliness)"
    )


def parse_topics(values: Sequence[str] | None) -> tuple[str, ...]:
    """Globs from ``--topics`` (space- or comma-separated, as ``mcap cat --topics``)."""
    out: list[str] = []
    for v in values or ():
        out += [t for t in v.split(",") if t]
    return tuple(out)
