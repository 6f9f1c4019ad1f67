"""A run log in segments (``formation run --split S`` / ``--split-mb M``, docs/logs.md): the
names of the files, the split rule, and the metadata record each segment carries. Shared by the
recorder that writes the segments and the tools that read them as one log.

A segmented log is a run folder holding ``run_0000.mcap``, ``run_0001.mcap``, ... (they sort by
name), each a complete MCAP file with the run's metadata repeated and a ``formation.segment``
record naming its index. The last one also carries the end counts (``formation.recording``) and
a second ``formation.segment`` record saying it is the last (the last record of a name counts).
An unsplit log is ``run.mcap``, as before. Segmentation adds records and files; it changes
nothing an older reader of one file reads, so it needs no new log format.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

META_SEGMENT = (
    "formation.segment"  # {index, split, last ("true" in the last segment's closing record)}
)
STEM = "run"  # run.mcap unsplit; run_0000.mcap, run_0001.mcap, ... split
SEGMENT_RE = re.compile(r"^(?P<stem>.+)_(?P<index>\d{4,})\.mcap$")


def segment_name(index: int, stem: str = STEM) -> str:
    """The file name of segment ``index`` (from 0): ``run_0003.mcap``."""
    return f"{stem}_{index:04d}.mcap"


def segment_index(path: Path) -> int | None:
    """The index in a segment's file name, or None for a file not named as a segment."""
    m = SEGMENT_RE.match(path.name)
    return int(m["index"]) if m else None


def segment_files(folder: Path, stem: str = STEM) -> list[Path]:
    """The segments of ``stem`` in ``folder``, in order (empty: none)."""
    found = []
    for p in folder.glob(f"{stem}_*.mcap"):
        m = SEGMENT_RE.match(p.name)
        if m and m["stem"] == stem and p.is_file():
            found.append((int(m["index"]), p))
    return [p for _i, p in sorted(found)]


# The default bound on one file's chunks (docs/logs.md, "Logs in segments"; docs/architecture.md,
# "Memory"): the MCAP writer keeps one chunk index per chunk until the file is finished, 740 to
# 950 B each at N = 5 (about 250 B + 27 B per channel in the chunk: 2.6 KB at N = 50), so a file
# of at most 4096 chunks holds at most 3.7 MiB of them at N = 5 (10.5 MiB at N = 50). A chunk
# ends at 32 KiB or at a flush (every 0.2 s): 4096 chunks are 34,000 ticks at N = 5, or 13.6
# minutes when the flushes end them, so every short run stays one file, run.mcap.
DEFAULT_MAX_CHUNKS = 4096


@dataclass(frozen=True)
class SplitRule:
    """When the recorder starts a new segment: every ``seconds`` of simulated time, or once the
    open one holds ``megabytes`` (0: not by that measure), or once it holds ``chunks`` chunks
    (the bound on the writer's memory; 0: none). ``seconds`` or ``megabytes``: segments from the
    start (``run_0000.mcap``, ...). Only ``chunks``: the log is ``run.mcap`` until the bound is
    reached, then it becomes ``run_0000.mcap`` and goes on in ``run_0001.mcap``. All 0: one
    file, ``run.mcap``, whatever its length."""

    seconds: float = 0.0
    megabytes: float = 0.0
    chunks: int = DEFAULT_MAX_CHUNKS

    def __post_init__(self) -> None:
        for name, value in (
            ("seconds", self.seconds),
            ("megabytes", self.megabytes),
            ("chunks", self.chunks),
        ):
            if not value >= 0:
                raise ValueError(f"split {name} must be >= 0, got {value!r}")

    @property
    def active(self) -> bool:
        """Segments from the start (the user asked for them)."""
        return self.seconds > 0 or self.megabytes > 0

    @property
    def bounded(self) -> bool:
        """Segments at least once the chunk bound is reached."""
        return self.active or self.chunks > 0

    @property
    def max_bytes(self) -> int:
        return int(self.megabytes * 1e6) if self.megabytes > 0 else 0

    def describe(self) -> str:
        parts = []
        if self.seconds > 0:
            parts.append(f"every {self.seconds:g} s of simulated time")
        if self.megabytes > 0:
            parts.append(f"at {self.megabytes:g} MB")
        if self.chunks > 0:
            parts.append(f"at {self.chunks} chunks")
        return " or ".join(parts) if parts else "none"
