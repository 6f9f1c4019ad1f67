"""``formation log doctor LOG``: a run log checked from its bytes up, one line per check, exit 0
when every check holds and 1 otherwise (docs/logs.md, "Log tools"). The checks, in order:

1. ``magic, header and footer``: the MCAP magic at both ends, a Header first, a Footer last;
2. ``summary offsets``: the Footer's summary start and summary-offset start, each Summary Offset
   record's group (its records all of its opcode, ending where it says), the summary CRC;
3. ``chunk CRCs``: each chunk decompressed to its size and its CRC;
4. ``data-section CRC``: the Data End record's CRC of everything before it (0: none stored);
5. ``message indexes``: each chunk's Message Index records point at messages of their channel
   and log time, and index every message of the chunk; the Chunk Index records point at chunks;
6. ``statistics``: the Statistics record's counts and times against the records counted;
7. ``schema and channel references``: every message's channel, every channel's schema, defined
   before use; the summary's schemas and channels those of the data section;
8. ``seq gaps`` and ``pairing``: this project's own, as ``formation replay --verify`` checks them
   (``analysis/verify/pairing.py``): every publisher's messages numbered without a gap, every
   out paired with its inbox. Only on a complete run log.

A log in segments is checked file by file (1-7; a failing line names the file) and as one
stream (8). A verdict is ``ok``, ``FAIL`` or ``none`` (nothing to check: no data CRC stored,
not a run log); only a ``FAIL`` makes the exit code 1.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any

from formation.analysis.logfile import LogError
from formation.contract.logformat import MAGIC

OK, FAIL, NONE = "ok", "FAIL", "none"
CHECKS = (
    "magic, header and footer",
    "summary offsets",
    "chunk CRCs",
    "data-section CRC",
    "message indexes",
    "statistics",
    "schema and channel references",
    "seq gaps",
    "pairing",
)
# opcodes (the MCAP specification)
HEADER, FOOTER, SCHEMA, CHANNEL, MESSAGE, CHUNK, MESSAGE_INDEX, CHUNK_INDEX = 1, 2, 3, 4, 5, 6, 7, 8
ATTACHMENT, ATTACHMENT_INDEX, STATISTICS, METADATA, METADATA_INDEX = 9, 10, 11, 12, 13
SUMMARY_OFFSET, DATA_END = 14, 15


@dataclass(frozen=True)
class Verdict:
    check: str
    status: str  # ok, FAIL, none
    detail: str

    def line(self) -> str:
        return f"  {self.status:<4}  {self.check}: {self.detail}"


@dataclass
class Record:
    op: int
    offset: int  # of the opcode byte
    body: bytes

    @property
    def end(self) -> int:
        return self.offset + 9 + len(self.body)


def _stream(body: bytes) -> Any:
    from mcap.data_stream import ReadDataStream

    return ReadDataStream(BytesIO(body))


def _walk(data: bytes, start: int, end: int) -> tuple[list[Record], int | None]:
    """The records of ``data[start:end]``; and where a record runs past ``end`` (None: all
    whole)."""
    out: list[Record] = []
    at = start
    while at < end:
        if at + 9 > end:
            return out, at
        op, length = struct.unpack_from("<BQ", data, at)
        if at + 9 + length > end:
            return out, at
        out.append(Record(op, at, data[at + 9 : at + 9 + length]))
        at += 9 + length
        if op == FOOTER:
            break
    return out, None


def _chunk_records(chunk: Any) -> bytes:
    """A chunk's records, decompressed (the mcap library's decompressors: zstd, lz4, none)."""
    from mcap.stream_reader import get_chunk_data_stream

    stream, length = get_chunk_data_stream(chunk)
    return bytes(stream.read(length))


@dataclass
class FileReport:
    """Checks 1-7 of one file: per check, its failures and what it counted."""

    path: Path
    failures: dict[str, list[str]] = field(default_factory=lambda: {c: [] for c in CHECKS})
    counted: dict[str, str] = field(default_factory=dict)
    none: dict[str, str] = field(default_factory=dict)
    complete: bool = False
    is_mcap: bool = True

    def fail(self, check: str, what: str) -> None:
        self.failures[check].append(what)


def examine_file(path: Path) -> FileReport:
    """Checks 1-7 of one MCAP file."""
    from mcap.records import (
        Channel,
        Chunk,
        ChunkIndex,
        DataEnd,
        Footer,
        Message,
        MessageIndex,
        Schema,
        Statistics,
        SummaryOffset,
    )

    rep = FileReport(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise LogError(f"{path}: cannot read: {exc.strerror or exc}") from None
    size = len(data)
    c1 = CHECKS[0]
    if data[: len(MAGIC)] != MAGIC:
        rep.is_mcap = False
        rep.fail(c1, "not an MCAP file (it does not start with the MCAP magic bytes)")
        return rep
    records, cut = _walk(data, len(MAGIC), size)
    if not records or records[0].op != HEADER:
        rep.fail(c1, "the first record is not a Header")
    footer_rec = records[-1] if records and records[-1].op == FOOTER else None
    if cut is not None or footer_rec is None:
        where = f"at byte {cut:,} of {size:,}" if cut is not None else f"at byte {size:,}"
        rep.fail(
            c1,
            f"no Footer: the file ends inside a record {where} (its writer did not finish); "
            f"repair it with 'formation log recover {path}'",
        )
    elif footer_rec.end + len(MAGIC) != size or data[footer_rec.end :] != MAGIC:
        rep.fail(c1, f"no end magic right after the Footer (byte {footer_rec.end:,} of {size:,})")
    else:
        rep.complete = True
    rep.counted[c1] = f"{size:,} bytes, {len(records):,} records"

    # ---- the data section: chunks, their indexes, references --------------------------------
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    refs = CHECKS[6]
    idx = CHECKS[4]
    crc = CHECKS[2]
    counts = {"messages": 0, "chunks": 0, "metadata": 0, "attachments": 0}
    per_channel: dict[int, int] = {}
    times: list[int] = []
    index_entries = 0
    chunk_offsets: set[int] = set()
    mi_offsets: dict[int, int] = {}  # offset -> channel id of each message index record
    data_end: Record | None = None
    summary_records: list[Record] = []
    current_chunk: tuple[Record, dict[int, list[tuple[int, int]]]] | None = None

    def define(rec_op: int, body: bytes, where: str) -> None:
        if rec_op == SCHEMA:
            s = Schema.read(_stream(body))
            schemas.setdefault(s.id, s)
        else:
            ch = Channel.read(_stream(body))
            if ch.schema_id and ch.schema_id not in schemas:
                rep.fail(
                    refs,
                    f"channel {ch.id} ({ch.topic}) names schema {ch.schema_id}, "
                    f"not defined before it ({where})",
                )
            channels.setdefault(ch.id, ch)

    def message(body: bytes, where: str) -> Any:
        m = Message.read(_stream(body), len(body))
        if m.channel_id not in channels:
            rep.fail(refs, f"a message on channel {m.channel_id}, not defined before it ({where})")
        counts["messages"] += 1
        per_channel[m.channel_id] = per_channel.get(m.channel_id, 0) + 1
        times.append(m.log_time)
        return m

    def close_chunk() -> None:
        """The message indexes that followed the chunk against its messages."""
        nonlocal index_entries
        if current_chunk is None:
            return
        rec, indexes = current_chunk
        where = f"chunk at byte {rec.offset:,}"
        try:
            chunk = Chunk.read(_stream(rec.body))
            inner = _chunk_records(chunk)
        except Exception as exc:  # noqa: BLE001  (a damaged chunk is a verdict)
            rep.fail(crc, f"{where}: does not decompress ({type(exc).__name__}: {exc})")
            return
        if len(inner) != chunk.uncompressed_size:
            rep.fail(
                crc,
                f"{where}: {len(inner):,} bytes decompressed, it says {chunk.uncompressed_size:,}",
            )
        elif chunk.uncompressed_crc and zlib.crc32(inner) != chunk.uncompressed_crc:
            rep.fail(
                crc,
                f"{where}: CRC {zlib.crc32(inner):#010x}, it says {chunk.uncompressed_crc:#010x}",
            )
        inner_recs, inner_cut = _walk(inner, 0, len(inner))
        if inner_cut is not None:
            rep.fail(crc, f"{where}: its records end inside a record at byte {inner_cut:,}")
        at_offset: dict[int, Any] = {}
        for r in inner_recs:
            if r.op in (SCHEMA, CHANNEL):
                define(r.op, r.body, where)
            elif r.op == MESSAGE:
                at_offset[r.offset] = message(r.body, where)
        indexed: dict[int, int] = {}
        for cid, entries in indexes.items():
            for log_time, off in entries:
                index_entries += 1
                m = at_offset.get(off)
                if m is None:
                    rep.fail(
                        idx,
                        f"{where}: channel {cid}'s index points at byte {off:,}, not at a message",
                    )
                elif m.channel_id != cid or m.log_time != log_time:
                    rep.fail(
                        idx,
                        f"{where}: channel {cid}'s index entry (t {log_time}, byte {off:,}) "
                        f"points at a message of channel {m.channel_id}, t {m.log_time}",
                    )
                indexed[cid] = indexed.get(cid, 0) + 1
        have: dict[int, int] = {}
        for m in at_offset.values():
            have[m.channel_id] = have.get(m.channel_id, 0) + 1
        if indexes and have != indexed:
            rep.fail(
                idx,
                f"{where}: {sum(have.values())} messages, {sum(indexed.values())} indexed "
                f"(per channel {have} against {indexed})",
            )

    in_summary = False
    for r in records[1:]:
        if r.op == DATA_END:
            close_chunk()
            current_chunk = None
            data_end = r
            in_summary = True
            continue
        if in_summary:
            if r.op != FOOTER:
                summary_records.append(r)
            continue
        if r.op == MESSAGE_INDEX and current_chunk is not None:
            mi = MessageIndex.read(_stream(r.body))
            current_chunk[1][mi.channel_id] = list(mi.records)
            mi_offsets[r.offset] = mi.channel_id
            continue
        close_chunk()
        current_chunk = None
        if r.op == CHUNK:
            counts["chunks"] += 1
            chunk_offsets.add(r.offset)
            current_chunk = (r, {})
        elif r.op in (SCHEMA, CHANNEL):
            define(r.op, r.body, f"byte {r.offset:,}")
        elif r.op == MESSAGE:
            message(r.body, f"byte {r.offset:,}")
        elif r.op == METADATA:
            counts["metadata"] += 1
        elif r.op == ATTACHMENT:
            counts["attachments"] += 1
    close_chunk()
    rep.counted[crc] = f"{counts['chunks']:,} chunks"
    rep.counted[idx] = f"{index_entries:,} index entries in {counts['chunks']:,} chunks"
    rep.counted[refs] = (
        f"{len(schemas)} schemas, {len(channels)} channels, {counts['messages']:,} messages"
    )

    # ---- the data-section CRC ---------------------------------------------------------------
    dcrc = CHECKS[3]
    if data_end is None:
        rep.none[dcrc] = "no Data End record (the file is not finished)"
    else:
        stored = DataEnd.read(_stream(data_end.body)).data_section_crc
        if stored == 0:
            rep.none[dcrc] = "none stored (0; 'formation log recover' and 'log filter' write one)"
        else:
            actual = zlib.crc32(data[: data_end.offset])
            if actual != stored:
                rep.fail(dcrc, f"{actual:#010x} over the data section, it says {stored:#010x}")
            rep.counted[dcrc] = f"{stored:#010x} over {data_end.offset:,} bytes"

    # ---- the summary ------------------------------------------------------------------------
    summ = CHECKS[1]
    stat = CHECKS[5]
    if footer_rec is None:
        rep.none[summ] = "no Footer, so no summary"
        rep.none[stat] = "no summary, so no Statistics record"
        return rep
    footer = Footer.read(_stream(footer_rec.body))
    by_offset = {r.offset: r for r in summary_records}
    first_summary = summary_records[0].offset if summary_records else None
    if footer.summary_start == 0:
        rep.none[summ] = "no summary section"
    else:
        if footer.summary_start != first_summary:
            rep.fail(
                summ,
                f"the Footer's summary start {footer.summary_start:,} is not the first "
                f"summary record ({first_summary})",
            )
        if footer.summary_crc:
            calc = zlib.crc32(data[footer.summary_start : footer_rec.offset + 9 + 16])
            if calc != footer.summary_crc:
                rep.fail(
                    summ, f"summary CRC {calc:#010x}, the Footer says {footer.summary_crc:#010x}"
                )
        offsets = [r for r in summary_records if r.op == SUMMARY_OFFSET]
        if footer.summary_offset_start:
            if not offsets or offsets[0].offset != footer.summary_offset_start:
                rep.fail(
                    summ,
                    f"the Footer's summary-offset start {footer.summary_offset_start:,} "
                    "is not a Summary Offset record",
                )
        groups = 0
        for r in offsets:
            so = SummaryOffset.read(_stream(r.body))
            groups += 1
            at = so.group_start
            stop = so.group_start + so.group_length
            while at < stop:
                g = by_offset.get(at)
                if g is None or g.op != so.group_opcode:
                    rep.fail(
                        summ,
                        f"the group of opcode {so.group_opcode:#04x} at {so.group_start:,} "
                        f"holds no such record at byte {at:,}",
                    )
                    break
                at = g.end
            if at != stop and by_offset.get(so.group_start) is not None:
                rep.fail(
                    summ,
                    f"the group of opcode {so.group_opcode:#04x} at {so.group_start:,} "
                    f"does not end at {stop:,}",
                )
        rep.counted[summ] = f"{len(summary_records):,} summary records in {groups} groups" + (
            ", summary CRC checked" if footer.summary_crc else ""
        )
    # the summary's chunk indexes, schemas and channels
    for r in summary_records:
        if r.op == CHUNK_INDEX:
            ci = ChunkIndex.read(_stream(r.body))
            if ci.chunk_start_offset not in chunk_offsets:
                rep.fail(
                    idx, f"a Chunk Index points at byte {ci.chunk_start_offset:,}, not at a chunk"
                )
            for cid, off in ci.message_index_offsets.items():
                if mi_offsets.get(off) != cid:
                    rep.fail(
                        idx,
                        f"a Chunk Index points at byte {off:,} for channel {cid}'s "
                        "message index: none there",
                    )
        elif r.op == SCHEMA:
            s = Schema.read(_stream(r.body))
            if s.id not in schemas or (schemas[s.id].name, schemas[s.id].data) != (s.name, s.data):
                rep.fail(refs, f"the summary's schema {s.id} ({s.name}) is not the data section's")
        elif r.op == CHANNEL:
            ch = Channel.read(_stream(r.body))
            if ch.id not in channels or channels[ch.id].topic != ch.topic:
                rep.fail(
                    refs, f"the summary's channel {ch.id} ({ch.topic}) is not the data section's"
                )
    stats = [r for r in summary_records if r.op == STATISTICS]
    if not stats:
        rep.none[stat] = "no Statistics record"
        return rep
    st = Statistics.read(_stream(stats[0].body))
    want = {
        "messages": (st.message_count, counts["messages"]),
        "schemas": (st.schema_count, len(schemas)),
        "channels": (st.channel_count, len(channels)),
        "chunks": (st.chunk_count, counts["chunks"]),
        "metadata": (st.metadata_count, counts["metadata"]),
        "attachments": (st.attachment_count, counts["attachments"]),
    }
    if times:
        want["first log time"] = (st.message_start_time, min(times))
        want["last log time"] = (st.message_end_time, max(times))
    for what, (said, found) in want.items():
        if said != found:
            rep.fail(stat, f"{what}: the Statistics say {said:,}, the file holds {found:,}")
    stated = {k: v for k, v in st.channel_message_counts.items() if v}
    if stated != {k: v for k, v in per_channel.items() if v}:
        diff = sorted(set(stated) | set(per_channel))
        bad = [
            f"channel {c}: {stated.get(c, 0)} said, {per_channel.get(c, 0)} held"
            for c in diff
            if stated.get(c, 0) != per_channel.get(c, 0)
        ]
        rep.fail(stat, "per channel " + "; ".join(bad[:3]))
    rep.counted[stat] = f"{st.message_count:,} messages on {len(stated)} channels"
    return rep


def project_checks(path: Path) -> list[Verdict]:
    """Checks 8: seq gaps and pairing, on the run log as one stream (``analysis/verify``)."""
    from formation.analysis.logfile import open_log
    from formation.analysis.verify.checks import Tally
    from formation.analysis.verify.pairing import RunRecord

    try:
        log = open_log(path)
        t = Tally()
        rec = RunRecord(log, t)
        rec.read()
        K = rec.extent()
        rec.activity(K)
        rec.check_pairs(K)
    except LogError as exc:
        why = str(exc).split(": ", 1)[-1]
        return [Verdict(c, NONE, f"not checked: {why}") for c in CHECKS[7:]]
    out = []
    for check, name, what in (
        ("sequence", CHECKS[7], "messages numbered"),
        ("pairing", CHECKS[8], "outs and inboxes paired"),
    ):
        n, bad = t.checked[check], t.failed[check]
        if bad:
            out.append(Verdict(name, FAIL, f"{bad:,} of {n:,} failed; first: {t.first[check][1]}"))
        else:
            out.append(Verdict(name, OK, f"{n:,} {what}"))
    return out


def doctor(path: str | Path) -> list[Verdict]:
    """Every check of ``formation log doctor``, one verdict each (a not-MCAP file: one)."""
    from formation.analysis.segments import segment_set

    path = Path(path)
    if path.is_dir() and (path / "run.mcap").is_file():
        path = path / "run.mcap"
    files = segment_set(path) or [path]
    if not files[0].exists():
        raise LogError(f"{files[0]}: no such file")
    if files[0].is_dir():
        raise LogError(f"{files[0]}: a folder without a run log (no run.mcap, no run_0000.mcap)")
    reports = [examine_file(f) for f in files]
    if not all(r.is_mcap for r in reports):
        bad = next(r for r in reports if not r.is_mcap)
        return [Verdict(CHECKS[0], FAIL, f"{bad.path}: {bad.failures[CHECKS[0]][0]}")]
    many = len(reports) > 1
    verdicts = []
    for check in CHECKS[:7]:
        fails = [(r.path, f) for r in reports for f in r.failures[check]]
        if fails:
            p, first = fails[0]
            more = f" ({len(fails)} failures in all)" if len(fails) > 1 else ""
            verdicts.append(Verdict(check, FAIL, (f"{p.name}: " if many else "") + first + more))
            continue
        counted = [r.counted[check] for r in reports if check in r.counted]
        nones = [r.none[check] for r in reports if check in r.none]
        if not counted and nones:
            verdicts.append(
                Verdict(check, NONE, nones[0] + (f" (in {len(nones)} files)" if many else ""))
            )
        else:
            detail = counted[0] if not many else f"{len(counted)} files (the first: {counted[0]})"
            if nones:
                detail += f"; {nones[0]} in {len(nones)} files"
            verdicts.append(Verdict(check, OK, detail))
    if all(r.complete for r in reports):
        verdicts += project_checks(files[0])
    else:
        verdicts += [
            Verdict(c, NONE, "not checked: a file is not complete (repair it first)")
            for c in CHECKS[7:]
        ]
    return verdicts
