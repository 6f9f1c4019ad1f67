"""A log in segments (``formation run --split S`` / ``--split-mb M``; the names and the rule:
``contract/segments.py``): :class:`SegmentedSink` wraps the recorder's sink
(``recorder/sinks.py``) and, when the rule says, closes the open file as a complete MCAP and goes
on in the next one, with the run's metadata written again at its head.

A segment starts at the first message whose log time reaches the next multiple of ``seconds``
after the first message's, at the first check (every ``SIZE_CHECK_EVERY`` messages) after
the open file reached ``megabytes``, or once the open file holds ``chunks`` chunks: the bound
on the MCAP writer's memory, which keeps one chunk index per chunk until the file is finished
(on by default: ``contract/segments.py``, ``DEFAULT_MAX_CHUNKS``). The chunks are counted as
the writer makes them: a chunk ends once it holds ``chunk_bytes`` of records (a message record
is its data and ``RECORD_BYTES``; a channel's first message in a file brings its schema and
channel records), and at each flush that has something to write.

With only the chunk bound (no ``seconds``, no ``megabytes``: the default), the first file is
``run.mcap``, as an unsplit log: a run that never reaches the bound leaves exactly the file it
always did. The first rotation closes it, with its ``formation.segment`` record (index 0), renames
it ``run_0000.mcap`` (before the next file is opened: at every moment the folder holds either
``run.mcap`` or segments) and goes on in ``run_0001.mcap``.

A SIGKILL thus costs only the open segment, which ``formation log recover`` repairs; every
earlier one is complete.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from formation.contract.logformat import META_RECORDING
from formation.contract.segments import META_SEGMENT, SplitRule, segment_name
from formation.recorder.sinks import Sink

SIZE_CHECK_EVERY = 200  # messages between two looks at the open file's size
RECORD_BYTES = 31  # an MCAP message record beside its data: opcode, length, channel, seq, 2 times


class SegmentedSink:
    """The recorder's sink, writing ``<stem>_0000.mcap``, ``<stem>_0001.mcap``, ... in ``folder``.

    ``inner`` is a sink already open on ``first_path`` (segment 0's, or ``<stem>.mcap`` when
    the rule splits only at its chunk bound). It answers the sinks' five calls; every metadata
    record but the end counts is kept and written again at the head of each segment."""

    def __init__(
        self, inner: Sink, folder: Path, stem: str, rule: SplitRule, chunk_bytes: int
    ) -> None:
        self.inner = inner
        self.folder, self.stem, self.rule = folder, stem, rule
        self.chunk_bytes = chunk_bytes
        self.index = 0
        # only the chunk bound: run.mcap until it is reached (the module's docstring)
        self.unsplit = not rule.active
        self.files = [self.first_path(folder / f"{stem}.mcap", stem, rule)]
        self.kept: dict[str, dict[str, str]] = {}
        self.origin_ns: int | None = None
        self.next_ns = 0
        self.since_check = 0
        self.chunks = 0  # the chunks of the open file, ended or open
        self.pending = 0  # the bytes of records in the open chunk
        # per channel: the bytes of its schema and channel records, which the writer puts in
        # the chunk of its first message in each file (a Foxglove scene's schema is kilobytes)
        self.header_bytes: dict[int, int] = {}
        self.in_file: set[int] = set()  # the channels with a message in the open file
        self.live = inner.live
        if not self.unsplit:
            self._segment_record(last=False)

    @staticmethod
    def first_path(out: Path, stem: str, rule: SplitRule) -> Path:
        """Where the first file goes: ``out`` itself (``run.mcap``) when only the chunk bound
        splits, else segment 0's name beside it."""
        return out if not rule.active else out.parent / segment_name(0, stem)

    @property
    def server(self) -> Any:
        return getattr(self.inner, "server", None)

    def _segment_record(self, last: bool) -> None:
        record = {
            "index": str(self.index),
            "split": self.rule.describe(),
            "last": str(last).lower(),
        }
        if last:
            record["count"] = str(self.index + 1)
        self.inner.metadata(META_SEGMENT, record)

    def _rotate(self) -> None:
        if self.unsplit:  # run.mcap becomes segment 0
            self._segment_record(last=False)
            self.files[0] = self.folder / segment_name(0, self.stem)
            self.unsplit = False
            self.inner.reopen(self.folder / segment_name(1, self.stem), rename_to=self.files[0])
        else:
            self.inner.reopen(self.folder / segment_name(self.index + 1, self.stem))
        self.index += 1
        path = self.folder / segment_name(self.index, self.stem)
        self.files.append(path)
        self._segment_record(last=False)
        for name, data in self.kept.items():
            self.inner.metadata(name, data)
        self.inner.flush()
        self.since_check = 0
        self.chunks = self.pending = 0
        self.in_file = set()

    def _due(self, log_ns: int) -> bool:
        if self.rule.chunks and self.chunks >= self.rule.chunks:
            return True
        if self.rule.seconds > 0:
            if self.origin_ns is None:
                self.origin_ns = log_ns
                self.next_ns = log_ns + int(self.rule.seconds * 1e9)
            elif log_ns >= self.next_ns:
                period = int(self.rule.seconds * 1e9)
                self.next_ns += period * ((log_ns - self.next_ns) // period + 1)
                return True
        if self.rule.max_bytes:
            self.since_check += 1
            if self.since_check >= SIZE_CHECK_EVERY:
                self.since_check = 0
                return self.inner.bytes_written() >= self.rule.max_bytes
        return False

    # ---- the sinks' calls ------------------------------------------------------------------

    def channel(
        self,
        topic: str,
        message_encoding: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
    ) -> Any:
        channel = self.inner.channel(
            topic, message_encoding, schema_name, schema_encoding, schema_data
        )
        self.header_bytes[id(channel)] = (
            len(schema_data) + len(schema_name) + len(topic) + 2 * RECORD_BYTES
        )
        return channel

    def log(self, channel: Any, data: bytes, log_ns: int) -> None:
        if self._due(log_ns):
            self._rotate()
        self.inner.log(channel, data, log_ns)
        if self.pending == 0:
            self.chunks += 1  # this message opens a chunk
        self.pending += len(data) + RECORD_BYTES
        if id(channel) not in self.in_file:  # its schema and channel records come first
            self.in_file.add(id(channel))
            self.pending += self.header_bytes.get(id(channel), 0)
        if self.pending > self.chunk_bytes:
            self.pending = 0  # the writer ends the chunk

    def metadata(self, name: str, data: dict[str, str]) -> None:
        if name != META_RECORDING:  # the end counts go into the last segment only
            self.kept[name] = data
        self.inner.metadata(name, data)

    def flush(self) -> None:
        self.inner.flush()
        self.pending = 0  # a flush ends the open chunk

    def close(self) -> None:
        if not self.unsplit:  # run.mcap that never reached the bound: the file it always was
            self._segment_record(last=True)
        self.inner.close()
