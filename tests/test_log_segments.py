"""A real run recorded in segments (``formation run --split``, docs/logs.md "Logs in segments"),
read as one log by info, report, --verify and the log tools; and a recorder SIGKILLed mid-run,
whose earlier segments stay complete and whose open one ``formation log recover`` repairs in
place. Real processes, real Zenoh on 127.0.0.1; every wait has a deadline (the tests poll the
file system and /proc); nothing is left running (``log_helpers.nothing_left``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
import uuid
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from formation.analysis.doctor import CHECKS, examine_file
from formation.contract.logformat import META_RECORDING, META_RUN, META_SCENARIO
from formation.contract.segments import META_SEGMENT, segment_files
from tests.helpers import FORMATION, no_orphans  # noqa: F401
from tests.log_helpers import nothing_left  # noqa: F401

pytestmark = pytest.mark.processes


def _cli(*args: Any, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*FORMATION, *map(str, args)], capture_output=True, text=True, timeout=timeout, check=False
    )


def _last_json(text: str) -> dict[str, Any]:
    return json.loads(text.strip().splitlines()[-1])


def _run_counts(path: Path) -> dict[str, int]:
    """Messages per topic of one file, counted by reading it (not from its statistics)."""
    counts: dict[str, int] = {}
    with open(path, "rb") as fh:
        for _s, channel, _m in make_reader(fh).iter_messages(log_time_order=False):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


@pytest.fixture(scope="module")
def split_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """paper-example-1 for 1.5 s, recorded in segments of 0.5 s of simulated time."""
    base = tmp_path_factory.mktemp("split")
    out = base / "run"
    proc = _cli(
        "run", "paper-example-1", "--set", "run.T=1.5", "--split", "0.5", "--out", out,
        "--run-id", f"split-{uuid.uuid4().hex[:8]}", "--json",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return {"dir": out, "base": base, "row": _last_json(proc.stdout), "stderr": proc.stderr}


def test_a_split_run_writes_complete_segments_with_the_metadata_in_each(
    split_run: dict[str, Any],
) -> None:
    folder = split_run["dir"]
    files = segment_files(folder)
    # ticks 0-49, 50-99, 100-149, and tick 150 with the byes
    assert [f.name for f in files] == [f"run_{i:04d}.mcap" for i in range(4)]
    assert f"recording: {folder}/ in 4 segments" in split_run["stderr"]
    assert f"next: formation report {folder}" in split_run["stderr"]
    for i, f in enumerate(files):
        assert all(not fails for fails in examine_file(f).failures.values()), f
        with open(f, "rb") as fh:
            meta = [(m.name, dict(m.metadata)) for m in make_reader(fh).iter_metadata()]
        names = {n for n, _ in meta}
        assert {META_RUN, META_SCENARIO, "formation.builds", META_SEGMENT} <= names, f
        assert (META_RECORDING in names) == (i == len(files) - 1)
        assert [r["index"] for n, r in meta if n == META_SEGMENT][0] == str(i)


def test_info_verify_report_and_cat_read_the_segments_as_one(
    split_run: dict[str, Any], tmp_path: Path
) -> None:
    folder, row = split_run["dir"], split_run["row"]
    counts: dict[str, int] = {}
    for f in segment_files(folder):
        for topic, n in _run_counts(f).items():
            counts[topic] = counts.get(topic, 0) + n
    run_keys = sum(n for t, n in counts.items() if t.startswith("formation/"))
    info = _cli("info", folder, "--json")
    assert info.returncode == 0, info.stderr
    got = _last_json(info.stdout)
    assert got["recording_complete"] and got["messages_lost"] == 0
    assert got["run_messages"] == run_keys == row["messages_recorded"]
    assert got["messages"] == sum(counts.values())
    ver = _cli("replay", folder / "run_0002.mcap", "--verify", "--json")  # any segment: the set
    assert ver.returncode == 0, ver.stderr
    res = _last_json(ver.stdout)
    assert res["ok"] and res["checked"] == res["expected"] == 5 * 150
    rep = _cli("report", folder, "--out", tmp_path / "fig", "--json")
    assert rep.returncode == 0, rep.stderr
    from formation.analysis.metrics import METRIC_KEYS

    rrow = _last_json(rep.stdout)
    for key in METRIC_KEYS:
        assert rrow[key] == row[key], key
    cat = _cli("log", "cat", folder, "--topics", "world/state")
    assert cat.returncode == 0, cat.stderr
    ks = [json.loads(line)["data"]["k"] for line in cat.stdout.splitlines()]
    assert ks == list(range(151))


def test_doctor_and_filter_on_the_segments(split_run: dict[str, Any], tmp_path: Path) -> None:
    folder = split_run["dir"]
    doc = _cli("log", "doctor", folder)
    assert doc.returncode == 0, doc.stdout + doc.stderr
    lines = [ln.split() for ln in doc.stdout.splitlines()[1:-1]]
    assert [ln[0] for ln in lines] == ["ok"] * len(CHECKS), doc.stdout
    raw = tmp_path / "raw.mcap"  # the Foxglove scene left out: every message of the run kept
    f1 = _cli("log", "filter", folder, raw, "-n", "/scene/.*", "-n", "/events")
    assert f1.returncode == 0 and "every message of the run kept" in f1.stdout, f1.stderr
    ver = _cli("replay", raw, "--verify", "--json")
    assert ver.returncode == 0 and _last_json(ver.stdout)["ok"], ver.stderr
    window = tmp_path / "window.mcap"  # half a second: a run log for info, not for --verify
    f2 = _cli("log", "filter", folder, window, "--start", "0.5", "--end", "1")
    assert f2.returncode == 0, f2.stderr
    assert _cli("info", window).returncode == 0
    ver = _cli("replay", window, "--verify")
    assert ver.returncode == 2 and "--verify needs every message of the run" in ver.stderr
    assert len(ver.stderr.strip().splitlines()) == 1 and "Traceback" not in ver.stderr


def test_a_run_that_reaches_the_chunk_bound_turns_into_segments_read_as_one(
    tmp_path: Path,
) -> None:
    """The default split (docs/logs.md, "A bound by default"), at a bound a short run reaches:
    the recorder process closes run.mcap, renames it run_0000.mcap and goes on; the row's
    recording (run.mcap) and --verify read the set as one log, every message there."""
    out = tmp_path / "run"
    proc = _cli(
        "run", "paper-example-1", "--set", "run.T=1", "--max-chunks", "4", "--out", out,
        "--run-id", f"chunks-{uuid.uuid4().hex[:8]}", "--json",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    row = _last_json(proc.stdout)
    files = segment_files(out)
    assert len(files) >= 2 and not (out / "run.mcap").exists(), sorted(out.iterdir())
    assert row["recording"] == str(out / "run.mcap") and row["messages_lost"] == 0, row
    for f in files:
        with open(f, "rb") as fh:
            assert make_reader(fh).get_summary().statistics.chunk_count <= 4, f
    ver = _cli("replay", out / "run.mcap", "--verify", "--json")
    assert ver.returncode == 0, ver.stderr
    res = _last_json(ver.stdout)
    assert res["ok"] and res["checked"] == res["expected"] == 5 * 100


def test_max_chunks_below_zero_is_one_line_and_exit_2(tmp_path: Path) -> None:
    proc = _cli("run", "paper-example-1", "--max-chunks", "-1", "--out", tmp_path / "r")
    assert proc.returncode == 2 and "--max-chunks -1: must be >= 0" in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def _recorder_of(parent: int, timeout_s: float = 30.0) -> int:
    from tests.helpers import children_of

    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        for p in children_of(parent):  # through the run's fork server
            if "formation.recorder" in p.argv:
                return p.pid
        time.sleep(0.02)
    pytest.fail("no recorder process appeared within 30 s")


def test_a_sigkilled_recorder_costs_only_its_open_segment(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [*FORMATION, "run", "paper-example-1", "--set", "run.T=20", "--split", "1",
         "--out", str(out), "--run-id", f"segkill-{uuid.uuid4().hex[:8]}", "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        pid = _recorder_of(proc.pid)
        end = time.monotonic() + 60.0
        while not (out / "run_0003.mcap").exists():  # segments 0-2 closed: 3 s of the run
            assert proc.poll() is None, proc.communicate()
            if time.monotonic() > end:
                pytest.fail("the recorder did not reach its 4th segment within 60 s")
            time.sleep(0.02)
        os.kill(pid, signal.SIGKILL)
        _out, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 5, err
    files = segment_files(out)
    assert len(files) >= 4
    *closed, open_one = files
    for f in closed:  # every earlier segment is a complete MCAP file
        assert all(not fails for fails in examine_file(f).failures.values()), f
    assert examine_file(open_one).failures[CHECKS[0]], "the open segment should be cut"
    info = _cli("info", out)
    assert info.returncode == 2 and open_one.name in info.stderr
    assert f"formation log recover {open_one}" in info.stderr and "Traceback" not in info.stderr
    rec = _cli("log", "recover", out, "--json")
    assert rec.returncode == 0, rec.stderr
    res = _last_json(rec.stdout)
    assert res["dst"] == str(open_one) and res["kept"] == str(open_one) + ".damaged"
    with open(open_one, "rb") as fh:
        assert "formation log recover" in make_reader(fh).get_header().library
    report = examine_file(open_one)  # whole, with a data-section CRC of its own
    assert all(not fails for fails in report.failures.values()) and CHECKS[3] in report.counted
    info = _cli("info", out, "--json")
    assert info.returncode == 0, info.stderr
    assert not _last_json(info.stdout)["finished"]  # the end counts died with the recorder
