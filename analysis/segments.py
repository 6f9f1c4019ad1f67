"""A run log in segments (``formation run --split``; ``contract/segments.py``) opened as one
log: :func:`open_segments` checks every segment and returns one :class:`RunLog` whose messages
are every segment's in order, so ``info``, ``report``, ``replay``, ``--verify`` and the ``log``
tools read the one stream of the run, keyed by (key, seq) across the files.

* the run's metadata (``formation.run``, ``formation.scenario``) is repeated in every segment;
  it is taken from the first, and every other must name the same run;
* the end counts (``formation.recording``) are in the last segment (none if the recorder did
  not finish it), and the latest ``formation.builds`` and ``formation.platforms`` count;
* the segments run 0, 1, 2, ... without a gap, each a complete MCAP file: a truncated one (the
  open segment of a killed recorder) is refused naming it and ``formation log recover``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from formation.contract.errors import UserError
from formation.contract.logformat import MAGIC, META_RECORDING
from formation.contract.segments import (
    META_SEGMENT,
    SEGMENT_RE,
    STEM,
    segment_files,
)

Log = TypeVar("Log")  # analysis.logfile.RunLog (this module is below it: no import cycle)


class SegmentError(UserError):
    """A log in segments that cannot be read as one (``analysis.logfile.open_log`` says it as a
    ``LogError``): one line, exit code 2."""


def segment_set(path: Path) -> list[Path] | None:
    """The segments ``path`` names, in order, or None when it names no log in segments: a run
    folder with ``run_0000.mcap``, ... and no ``run.mcap``; one segment (its whole set); or an
    absent ``run.mcap`` with segments beside it."""
    if path.is_dir():
        if (path / f"{STEM}.mcap").is_file():
            return None
        return segment_files(path) or None
    m = SEGMENT_RE.match(path.name)
    if path.is_file():
        return segment_files(path.parent, m["stem"]) if m else None
    if not path.exists() and path.suffix == ".mcap":
        return segment_files(path.parent, path.stem) or None
    return None


def is_run_folder(path: Path) -> bool:
    """A folder that holds a run log (``run.mcap`` or its segments), not a sweep."""
    return path.is_dir() and ((path / f"{STEM}.mcap").is_file() or bool(segment_files(path)))


def finished(path: Path) -> bool:
    """Whether a file ends with the MCAP magic (its writer finished it)."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            if size < 2 * len(MAGIC):
                return False
            fh.seek(size - len(MAGIC))
            return fh.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


def metadata_records(path: Path) -> list[tuple[str, dict[str, str]]]:
    """Every metadata record of a complete MCAP file, in order."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return [(m.name, dict(m.metadata)) for m in make_reader(fh).iter_metadata()]


def open_segments(files: list[Path], open_file: Callable[[Path], Log]) -> Log:
    """The segments as one run log (``open_file``: ``analysis.logfile.open_file``, which opens
    and checks one file); a clear :class:`SegmentError` naming the segment otherwise."""
    folder = files[0].parent
    for i, f in enumerate(files):
        m = SEGMENT_RE.match(f.name)
        if m is None or int(m["index"]) != i:
            raise SegmentError(
                f"{folder}: segment {i} of the run log is missing (the segments there: "
                f"{', '.join(p.name for p in files)})"
            )
    logs: list[Any] = []
    last_records: dict[str, dict[str, str]] = {}
    for i, f in enumerate(files):
        if not finished(f):
            raise SegmentError(
                f"{f}: segment {i} of the {len(files)} in {folder} is truncated (no end magic: "
                "the recorder did not finish it); repair it in place with "
                f"'formation log recover {f}'"
            )
        log: Any = open_file(f)
        records = metadata_records(f)
        seg = [r for name, r in records if name == META_SEGMENT]
        if not seg or seg[0].get("index") != str(i):
            raise SegmentError(
                f"{f}: not segment {i} of a run log (its '{META_SEGMENT}' metadata says "
                f"{seg[0].get('index') if seg else 'nothing'})"
            )
        if logs and log.run_id != logs[0].run_id:
            raise SegmentError(
                f"{f}: a segment of run {log.run_id}, not of run {logs[0].run_id} "
                f"({files[0].name}): segments of two runs in {folder}"
            )
        last_records = {name: r for name, r in records}
        logs.append(log)
    first, last = logs[0], logs[-1]
    closed = last_records.get(META_SEGMENT, {}).get("last") == "true"
    recording = None
    if closed and META_RECORDING in last_records:
        try:
            recording = json.loads(last_records[META_RECORDING]["json"])
        except (KeyError, ValueError):
            recording = None
    channels: dict[str, Any] = {}
    for log in logs:
        for c in log.channels:
            have = channels.get(c.topic)
            if have is None:
                channels[c.topic] = dataclasses.replace(c)
            else:
                have.count += c.count
    counted = [log for log in logs if log.message_count]
    run = dict(first.run)
    run.update({k: v for k, v in last.run.items() if k not in run})
    merged: Log = dataclasses.replace(
        first,
        path=files[0],
        run=run,
        scenario=first.scenario,
        recording=recording if recording is not None else (last.recording if closed else None),
        channels=list(channels.values()),
        start_ns=min((log.start_ns for log in counted), default=0),
        end_ns=max((log.end_ns for log in counted), default=0),
        message_count=sum(log.message_count for log in logs),
        metadata_names=sorted({n for log in logs for n in log.metadata_names}),
        files=list(files),
    )
    for later in reversed(logs):  # the latest processes' platforms, once they all joined
        if getattr(later, "platforms", None):
            merged = dataclasses.replace(merged, platforms=later.platforms)  # type: ignore[type-var]
            break
    return merged
