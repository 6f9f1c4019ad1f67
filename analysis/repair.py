"""``formation log recover``: a damaged log made whole again (docs/logs.md, "A killed recorder").

* ``recover DAMAGED OUT``: a valid MCAP file ``OUT`` from what is readable in ``DAMAGED``
  (``analysis.logfile.recover``: record by record up to the first unreadable one);
* ``recover DAMAGED`` (no OUT): in place: the repaired file takes ``DAMAGED``'s name, the
  damaged original is kept beside it as ``DAMAGED.damaged`` (a finished file is refused);
* ``recover RUN_FOLDER`` (or any segment of a log in segments): every segment that is not
  finished (the open segment of a killed recorder) repaired in place; the others are complete
  and left as they are.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from formation.analysis.logfile import LogError, recover
from formation.analysis.segments import finished, segment_set

DAMAGED_SUFFIX = ".damaged"


def repair(src: str | Path, dst: str | Path | None = None) -> list[dict[str, Any]]:
    """Recover ``src`` into ``dst``, or in place (``dst`` None); a run folder or a segment: each
    unfinished segment in place. One result per file written (``analysis.logfile.recover``'s,
    with ``in_place`` and ``kept``: where the damaged original went)."""
    src = Path(src)
    segments = segment_set(src)
    if dst is not None:
        if src.is_dir():
            raise LogError(f"{src}: a folder; give a file to recover into {dst}, or no OUT")
        return [{**recover(src, dst), "in_place": False, "kept": None}]
    if segments is not None:
        todo = [p for p in segments if not finished(p)]
        if not todo:
            raise LogError(
                f"{src}: every one of its {len(segments)} segments is complete: nothing to repair"
            )
        return [_in_place(p) for p in todo]
    if src.is_dir():
        raise LogError(f"{src}: a folder without a run log (no run.mcap, no run_0000.mcap, ...)")
    if finished(src):
        raise LogError(
            f"{src}: a finished MCAP file (it ends with the MCAP magic): nothing to repair in "
            "place; give OUT to rewrite it record by record"
        )
    return [_in_place(src)]


def _in_place(path: Path) -> dict[str, Any]:
    """Repair ``path`` where it lies, keeping the damaged original as ``path.damaged``."""
    if not path.is_file():
        raise LogError(f"{path}: no such file")
    kept = path.with_name(path.name + DAMAGED_SUFFIX)
    if kept.exists():
        raise LogError(f"{kept}: already exists (an earlier repair?); move it away first")
    fixed = path.with_name(path.name + ".recovered")
    res = recover(path, fixed)
    path.replace(kept)
    fixed.replace(path)
    return {**res, "dst": str(path), "in_place": True, "kept": str(kept)}
