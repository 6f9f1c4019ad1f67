"""Logs in segments and the log tools, in-process (docs/logs.md: "Logs in segments", "Log tools"):
small logs written in the test by the project's own writer (``RecorderCore``, fed encoded
messages as the recorder process is), read back as one log, filtered, printed, repaired and
checked by ``formation log doctor``. A real run in segments, and a SIGKILLed one, are in
tests/test_log_segments.py.
"""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from formation.analysis.doctor import CHECKS, FAIL, NONE, OK, doctor
from formation.analysis.filter import TimeWindow, TopicSelection, filter_log, verify_blocker
from formation.analysis.logfile import LogError, log_info, open_log
from formation.analysis.repair import repair
from formation.contract.errors import ScenarioError
from formation.contract.keys import Keys
from formation.contract.logformat import META_RECORDING, META_RUN, META_SCENARIO
from formation.contract.messages.control import Bye
from formation.contract.messages.lockstep import encode_hello, encode_inbox, encode_out
from formation.contract.messages.recording import WorldState
from formation.contract.scenario import load_scenario
from formation.contract.segments import META_SEGMENT, SplitRule, segment_files
from formation.leader.core import LeaderCore
from formation.recorder.core import RecorderCore
from formation.world.core import WorldCore
from tests.log_helpers import unpack

pytestmark = pytest.mark.fast

TICKS = 20  # run.T = 0.2 at dt = 0.01
PREFIX = "formation/unit"


def _state(sc: Any, k: int) -> bytes:
    n, m = sc.n, sc.dim
    z = np.zeros((n, m))
    return WorldState(
        k,
        k,
        k * sc.run.dt,
        z + k,
        z,
        z,
        z,
        np.zeros(m),
        np.zeros(m),
        np.zeros(len(sc.topology.edges), dtype=np.int8),
        np.ones(n, dtype=bool),
        np.ones(n, dtype=bool),
        None if k == 0 else z,
        None if k == 0 else np.zeros(m),
    ).encode()


def write_log(
    out: Path, split: SplitRule | None, scene: bool = False, skip: tuple[int, int] | None = None
) -> dict[str, int]:
    """A small run log of paper-example-1 by the recorder's own core: every follower's hello,
    then per tick the world's state, an inbox to each follower and its out; the byes. Returns the
    messages of the run per key (relative). ``skip`` (follower, tick): that out never arrived."""
    sc = load_scenario("paper-example-1", [f"run.T={TICKS * 0.01}"])
    core = RecorderCore(Keys("unit"), sc, out=out, scene=scene, split=split)
    core.start_metadata()
    lead = LeaderCore(sc)
    boxes = [b for b in WorldCore(sc).inboxes(lead.p0, lead.v0) if b is not None]
    z = np.zeros(sc.dim)
    sent: dict[str, int] = {}

    def put(rel: str, payload: bytes) -> None:
        core.on_sample(f"{PREFIX}/{rel}", payload)
        sent[rel] = sent.get(rel, 0) + 1

    for i in sc.ids:
        put(f"agent/{i}/out", encode_hello(0, 0, i, z, z, 100 + i))
    for k in range(TICKS):
        put("world/state", _state(sc, k))
        for i, box in zip(sc.ids, boxes, strict=True):
            box.k = k
            put(f"world/to/{i}", encode_inbox(box, seq=k))
            if (i, k) != skip:
                put(f"agent/{i}/out", encode_out(k, k + 1, i, z, z, z, z, z))
    for i in sc.ids:
        counters = {"sent_by_key": {f"agent/{i}/out": TICKS + 1}}
        put(f"bye/agent/{i}", Bye(TICKS, 0, i, counters).encode())
    core.finish()
    return sent


@pytest.fixture(scope="module")
def segmented(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, int]]:
    folder = tmp_path_factory.mktemp("seg")
    return folder, write_log(folder / "run.mcap", SplitRule(seconds=0.05))


@pytest.fixture(scope="module")
def single(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, int]]:
    folder = tmp_path_factory.mktemp("one")
    return folder / "run.mcap", write_log(folder / "run.mcap", None)


def _metadata(path: Path) -> list[tuple[str, dict[str, str]]]:
    with open(path, "rb") as fh:
        return [(m.name, dict(m.metadata)) for m in make_reader(fh).iter_metadata()]


# --------------------------------------------------------------------------------------------
# Segments: written by the recorder, read as one
# --------------------------------------------------------------------------------------------


def test_a_split_log_is_consecutive_complete_mcap_files_with_the_metadata_in_each(
    segmented: tuple[Path, dict[str, int]],
) -> None:
    folder, _sent = segmented
    files = segment_files(folder)
    # 20 ticks of 0.01 s split every 0.05 s: ticks 0-4, 5-9, 10-14, 15-19, and the byes (tick 20)
    assert [f.name for f in files] == [f"run_{i:04d}.mcap" for i in range(5)]
    assert not (folder / "run.mcap").exists()
    for i, f in enumerate(files):
        with open(f, "rb") as fh:
            assert make_reader(fh).get_summary() is not None  # each one complete by itself
        meta = _metadata(f)
        names = [n for n, _ in meta]
        assert {META_RUN, META_SCENARIO, META_SEGMENT} <= set(names)
        segs = [r for n, r in meta if n == META_SEGMENT]
        assert segs[0]["index"] == str(i) and segs[0]["last"] == "false"
        last = i == len(files) - 1
        assert (META_RECORDING in names) == last  # the end counts only in the last
        assert (segs[-1]["last"] == "true") == last
        if last:
            assert segs[-1]["count"] == str(len(files))


@pytest.mark.parametrize("name", [".", "run.mcap", "run_0002.mcap"])
def test_a_split_log_reads_as_one_from_its_folder_its_name_or_any_segment(
    segmented: tuple[Path, dict[str, int]], single: tuple[Path, dict[str, int]], name: str
) -> None:
    folder, sent = segmented
    log = open_log(folder / name)
    assert [p.name for p in log.paths] == [f"run_{i:04d}.mcap" for i in range(5)]
    assert log.recording is not None and log.recording["messages_lost"] == 0
    counts = {log.relative(c.topic): c.count for c in log.run_channels}
    assert counts == sent
    # one stream keyed by (key, seq): every publisher's numbers run on across the files
    seqs = [unpack(b)["seq"] for _t, _ns, b in log.messages({f"{PREFIX}/agent/3/out"})]
    assert seqs == list(range(TICKS + 1))
    one = open_log(single[0])
    assert [(t, ns, b) for t, ns, b in log.messages() if t.startswith(PREFIX)] == [
        (t, ns, b) for t, ns, b in one.messages() if t.startswith(PREFIX)
    ]
    info = log_info(folder / name)
    assert info["run_messages"] == sum(sent.values()) and len(info["segments"]) == 5
    assert info["bytes"] == sum(p.stat().st_size for p in log.paths)


def test_split_by_size_starts_a_segment_once_the_open_one_is_full(tmp_path: Path) -> None:
    sent = write_log(tmp_path / "run.mcap", SplitRule(megabytes=0.004))
    files = segment_files(tmp_path)
    assert len(files) >= 2
    log = open_log(tmp_path)
    assert {log.relative(c.topic): c.count for c in log.run_channels} == sent


@pytest.mark.parametrize("scene", [False, True])
def test_a_log_that_reaches_the_chunk_bound_goes_on_in_segments(
    tmp_path: Path, scene: bool
) -> None:
    """The default split (docs/logs.md): run.mcap until a file holds ``chunks`` chunks, then it
    is run_0000.mcap and the log goes on in run_0001.mcap, ...; read as one, every message."""
    from mcap.reader import make_reader

    sent = write_log(tmp_path / "run.mcap", SplitRule(chunks=1), scene=scene)
    files = segment_files(tmp_path)
    assert len(files) >= 2 and not (tmp_path / "run.mcap").exists(), sorted(tmp_path.iterdir())
    for f in files:
        with open(f, "rb") as fh:
            stats = make_reader(fh).get_summary().statistics
        assert stats.chunk_count <= 1, (f.name, stats.chunk_count)  # the bound held
    log = open_log(tmp_path / "run.mcap")  # the name the row gives: the whole set
    assert log.recording is not None and log.recording["messages_lost"] == 0
    assert {log.relative(c.topic): c.count for c in log.run_channels} == sent


def test_a_log_below_the_chunk_bound_is_one_file_as_before(tmp_path: Path) -> None:
    sent = write_log(tmp_path / "run.mcap", None)  # the recorder's default: 4096 chunks a file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]
    assert META_SEGMENT not in open_log(tmp_path / "run.mcap").metadata_names
    log = open_log(tmp_path / "run.mcap")
    assert {log.relative(c.topic): c.count for c in log.run_channels} == sent


def test_a_missing_or_foreign_segment_is_one_line(
    segmented: tuple[Path, dict[str, int]], tmp_path: Path
) -> None:
    import shutil

    folder, _ = segmented
    gap = tmp_path / "gap"
    shutil.copytree(folder, gap)
    (gap / "run_0001.mcap").unlink()
    with pytest.raises(LogError, match=r"segment 1 of the run log is missing"):
        open_log(gap)


def test_the_split_rule_and_the_record_table_refuse_a_negative_split() -> None:
    with pytest.raises(ValueError, match="must be >= 0"):
        SplitRule(seconds=-1)
    with pytest.raises(ScenarioError, match=r"record\.split_s.*must be >= 0"):
        load_scenario("paper-example-1", ["record.split_s=-1"])
    sc = load_scenario("paper-example-1", ["record.split_s=5", "record.split_mb=2"])
    assert (sc.record.split_s, sc.record.split_mb) == (5.0, 2.0)
    assert sc.name == "paper-example-1"
    from formation.orchestrator.recording import RecordOptions

    assert RecordOptions().split(sc) == SplitRule(5.0, 2.0)
    assert RecordOptions(split_s=0.0).split(sc) == SplitRule(0.0, 2.0)  # the flag wins


# --------------------------------------------------------------------------------------------
# recover: a truncated segment repaired in place, this project's writer string, a data CRC
# --------------------------------------------------------------------------------------------


def _truncate(path: Path) -> None:
    """Cut the file as a SIGKILL before ``finish`` does: just before the end counts (the
    metadata record formation.recording: opcode, length, the name's length, the name; the mcap
    library writes it before the open chunk, which the kill loses)."""
    data = path.read_bytes()
    path.write_bytes(data[: data.index(b"formation.recording") - 13])


def test_recover_repairs_the_open_segment_in_place(
    segmented: tuple[Path, dict[str, int]], tmp_path: Path
) -> None:
    import shutil

    folder = tmp_path / "killed"
    shutil.copytree(segmented[0], folder)
    last = folder / "run_0004.mcap"
    _truncate(last)
    with pytest.raises(LogError, match=r"segment 4 of the 5 .* truncated.*formation log recover"):
        open_log(folder)
    verdicts = {v.check: v for v in doctor(folder)}
    assert verdicts[CHECKS[0]].status == FAIL and "run_0004.mcap" in verdicts[CHECKS[0]].detail
    (res,) = repair(folder)
    assert res["in_place"] and res["dst"] == str(last) and not res["complete"]
    assert (folder / "run_0004.mcap.damaged").is_file()
    with open(last, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().library.startswith("formation ")
        assert "log recover" in reader.get_header().library
    log = open_log(folder)  # whole again; the end counts went with the open segment
    assert len(log.paths) == 5 and log.recording is None
    verdicts = {v.check: v for v in doctor(folder)}
    assert all(v.status != FAIL for v in verdicts.values()), verdicts
    data = last.read_bytes()
    # the Data End record, right before the summary: its CRC covers everything before it
    (crc,) = struct.unpack_from("<I", data, _data_end(data) + 9)
    assert crc != 0 and crc == zlib.crc32(data[: _data_end(data)])
    with pytest.raises(LogError, match="nothing to repair"):
        repair(folder)


def _data_end(data: bytes) -> int:
    """The offset of the Data End record (opcode 0x0f) of a finished file, from its Footer."""
    (summary_start,) = struct.unpack_from("<Q", data, len(data) - 8 - 29 + 9)
    return summary_start - (9 + 4)


def test_recover_into_a_new_file_keeps_the_old_usage(
    single: tuple[Path, dict[str, int]], tmp_path: Path
) -> None:
    with pytest.raises(LogError, match="nothing to repair in place; give OUT"):
        repair(single[0])
    (res,) = repair(single[0], tmp_path / "copy.mcap")
    assert res["complete"] and not res["in_place"] and res["messages"] > 0
    assert open_log(tmp_path / "copy.mcap").run_message_count == sum(single[1].values())


# --------------------------------------------------------------------------------------------
# filter
# --------------------------------------------------------------------------------------------


def test_filter_keeps_the_metadata_and_says_what_verify_lacks(
    segmented: tuple[Path, dict[str, int]], tmp_path: Path
) -> None:
    folder, sent = segmented
    out = tmp_path / "states.mcap"
    res = filter_log(folder, out, TopicSelection(("world/state",)), TimeWindow(0.05, 0.15))
    assert res.messages == 10  # ticks 5 .. 14
    log = open_log(out)  # still a run log: info reads it
    assert {META_RUN, META_SCENARIO, META_RECORDING} <= set(log.metadata_names)
    assert META_SEGMENT not in log.metadata_names  # one file now
    assert [log.relative(c.topic) for c in log.run_channels] == ["world/state"]
    why = verify_blocker(log)
    assert why is not None and "--verify needs every message of the run" in why
    assert f"agent/3/out {sent['agent/3/out']:,}" in why
    # only derived channels left out: nothing verify needs is missing
    kept = tmp_path / "raw.mcap"
    filter_log(
        folder, kept, TopicSelection(exclude_regex=("/metrics", "/liveliness")), TimeWindow()
    )
    assert verify_blocker(open_log(kept)) is None
    assert {open_log(kept).relative(c.topic): c.count for c in open_log(kept).run_channels} == sent


def test_filter_topics_by_glob_regex_and_exclusion() -> None:
    keep = TopicSelection(("agent/*/out", "/metrics")).matcher(PREFIX)
    assert keep(f"{PREFIX}/agent/3/out") and keep("/metrics")
    assert not keep(f"{PREFIX}/world/to/3") and not keep("/scene/swarm")
    keep = TopicSelection(include_regex=("/scene/.*",), exclude_regex=(".*shells",)).matcher(PREFIX)
    assert keep("/scene/swarm") and not keep("/scene/shells") and not keep("/metrics")
    with pytest.raises(LogError, match="topic regex"):
        TopicSelection(include_regex=("(",)).matcher(PREFIX)


@pytest.mark.parametrize(
    ("topics", "window", "what"),
    [
        (TopicSelection(("nothing/*",)), TimeWindow(), "matches none of its"),
        (TopicSelection(), TimeWindow(5.0, 6.0), "keeps no message"),
    ],
)
def test_a_filter_that_keeps_nothing_writes_nothing(
    single: tuple[Path, dict[str, int]], tmp_path: Path, topics: Any, window: Any, what: str
) -> None:
    out = tmp_path / "empty.mcap"
    with pytest.raises(LogError, match=what):
        filter_log(single[0], out, topics, window)
    assert not out.exists() and not list(tmp_path.glob("*.part"))


# --------------------------------------------------------------------------------------------
# cat, and the command line (in-process): one line and exit 2 on bad input
# --------------------------------------------------------------------------------------------


def test_cat_prints_decoded_json_lines_of_any_channel(
    segmented: tuple[Path, dict[str, int]], capsys: pytest.CaptureFixture[str]
) -> None:
    from formation.cli.main import main

    folder, _ = segmented
    assert (
        main(["log", "cat", str(folder), "--topics", "world/state,/metrics", "--start", "0.1"]) == 0
    )
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    states = [x for x in lines if x["topic"].endswith("world/state")]
    assert [x["data"]["k"] for x in states] == list(range(10, TICKS))
    # msgpack bins are this project's float64 arrays: printed as numbers
    assert states[0]["data"]["p"] == [10.0] * 10 and states[0]["t"] == pytest.approx(0.1)
    metrics = [x for x in lines if x["topic"] == "/metrics"]
    assert len(metrics) == TICKS - 10 and metrics[0]["data"]["tick"] == 10


@pytest.mark.parametrize(
    "argv",
    [
        ["log", "cat", "{txt}"],
        ["log", "doctor", "{missing}"],
        ["log", "filter", "{txt}", "{out}"],
        ["log", "filter", "{log}", "{out}", "--topics", "nothing"],
        ["log", "filter", "{log}", "{out}", "--start", "2", "--end", "1"],
        ["log", "filter", "{log}"],
        ["info", "{cut}"],
        ["log", "recover", "{txt}"],
    ],
)
def test_bad_input_is_one_line_and_a_non_zero_exit(
    single: tuple[Path, dict[str, int]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    argv: list[str],
) -> None:
    from formation.cli.main import main

    txt = tmp_path / "notes.txt"
    txt.write_text("not a log\n")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(single[0].read_bytes()[:5000])
    names = {
        "txt": txt,
        "missing": tmp_path / "nope.mcap",
        "out": tmp_path / "o.mcap",
        "log": single[0],
        "cut": cut,
    }
    code = main([a.format(**names) for a in argv])
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err


# --------------------------------------------------------------------------------------------
# doctor
# --------------------------------------------------------------------------------------------


def test_doctor_passes_a_good_log_of_either_writer(
    segmented: tuple[Path, dict[str, int]], single: tuple[Path, dict[str, int]]
) -> None:
    for path in (segmented[0], single[0]):
        verdicts = doctor(path)
        assert [v.check for v in verdicts] == list(CHECKS)
        assert all(v.status in (OK, NONE) for v in verdicts), [v.line() for v in verdicts]
        assert {v.check: v.status for v in verdicts}["seq gaps"] == OK
        assert {v.check: v.status for v in verdicts}["pairing"] == OK


def _flip(path: Path, at: int) -> None:
    data = bytearray(path.read_bytes())
    data[at] ^= 0xFF
    path.write_bytes(bytes(data))


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, offset, length) of every top-level record."""
    out, at = [], 8
    while at + 9 <= len(data) - 8:
        op, length = struct.unpack_from("<BQ", data, at)
        out.append((op, at, length))
        at += 9 + length
    return out


def test_doctor_names_each_kind_of_damage(
    single: tuple[Path, dict[str, int]], tmp_path: Path
) -> None:
    src = single[0].read_bytes()
    recs = _records(src)

    def damaged(name: str, edit: Any) -> dict[str, str]:
        p = tmp_path / f"{name}.mcap"
        p.write_bytes(src)
        edit(p)
        return {v.check: v.status for v in doctor(p)}

    chunk = next(r for r in recs if r[0] == 0x06)
    # the last byte of the chunk's compressed records: its CRC (or its zstd frame) no longer holds
    got = damaged("chunk", lambda p: _flip(p, chunk[1] + 9 + chunk[2] - 1))
    assert got["chunk CRCs"] == FAIL
    meta = next(r for r in recs if r[0] == 0x0C)
    # a byte of a metadata record's value: only the data-section CRC sees it
    got = damaged("meta", lambda p: _flip(p, meta[1] + 9 + meta[2] - 1))
    assert got["data-section CRC"] == FAIL and got["chunk CRCs"] == OK
    index = next(r for r in recs if r[0] == 0x07)
    # a message index entry's offset (the last 8 bytes of the record)
    got = damaged("index", lambda p: _flip(p, index[1] + 9 + index[2] - 2))
    assert got["message indexes"] == FAIL
    stats = next(r for r in recs if r[0] == 0x0B)
    # the message count of the Statistics record (and so the summary CRC)
    got = damaged("stats", lambda p: _flip(p, stats[1] + 9))
    assert got["statistics"] == FAIL and got["summary offsets"] == FAIL
    got = damaged("cut", lambda p: p.write_bytes(src[: len(src) // 2]))
    assert got["magic, header and footer"] == FAIL and got["seq gaps"] == NONE


def test_doctor_finds_a_sequence_gap_and_an_unanswered_inbox(tmp_path: Path) -> None:
    src = tmp_path / "run.mcap"
    write_log(src, None, skip=(3, 7))  # follower 3's out of tick 7 (seq 8) never arrived
    got = {v.check: v for v in doctor(src)}
    assert (
        got["seq gaps"].status == FAIL
        and "agent/3/out: message seq 8 missing" in got["seq gaps"].detail
    )
    assert got["pairing"].status == FAIL and "follower 3, tick 7" in got["pairing"].detail
    assert all(v.status == OK for c, v in got.items() if c in CHECKS[:3])


def test_run_refuses_an_out_folder_that_holds_a_log_in_segments(
    segmented: tuple[Path, dict[str, int]], capsys: pytest.CaptureFixture[str]
) -> None:
    from formation.cli.main import main

    folder, _ = segmented
    assert main(["run", "paper-example-1", "--out", str(folder), "--split", "1"]) == 2
    err = capsys.readouterr().err
    assert "run_0000.mcap already exists (a log in segments)" in err, err
    assert main(["run", "paper-example-1", "--split", "-1"]) == 2
    assert "--split -1: must be >= 0" in capsys.readouterr().err
