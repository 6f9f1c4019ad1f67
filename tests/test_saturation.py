"""Telling a late neighbour from a starved machine (docs/results.md, "CPU saturation").

The classifier runs on recorded timings in the fast tier: ticks with their wall time, the
host's CPU stall time within them and the network drops their outs reported. The slow test
starves a real network-links run with CPU hogs and a tight link timeout: every network drop it
reports must come at a tick the world saw saturated.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import subprocess
from pathlib import Path
from typing import Any

import pytest

from formation.world.saturation import (
    PRESSURE_FILE,
    CpuPressure,
    Saturation,
    TickWindows,
    stall_us,
)
from tests.helpers import FORMATION, no_orphans  # noqa: F401  (autouse)

PSI = (
    b"some avg10=97.45 avg60=96.07 avg300=89.08 total=1518143877\n"
    b"full avg10=0.00 avg60=0.00 avg300=0.00 total=0\n"
)


@pytest.mark.fast
def test_the_pressure_file_is_read_for_its_some_total() -> None:
    assert stall_us(PSI) == 1518143877
    assert stall_us(b"full avg10=0.00 total=5\n") is None
    assert stall_us(b"some total=abc\n") is None
    assert stall_us(b"") is None


@pytest.mark.fast
def test_recorded_ticks_are_classified_by_their_share_of_stall() -> None:
    # (wall s, stall s, network drops): a quiet tick, a starved one with drops, a half-starved
    # one (with the two before it, its 100 ms span: 70 %), a slow tick whose CPU was free (a
    # real network delay)
    ticks = [(0.010, 0.001, 0), (0.050, 0.045, 3), (0.020, 0.010, 0), (0.200, 0.002, 2)]
    s = Saturation()
    flags = [s.tick(w, st, d) for w, st, d in ticks]
    assert flags == [False, True, True, False]
    assert s.as_dict() == {
        "cpu_saturated_ticks": 2,
        "cpu_measured_ticks": 4,
        "cpu_max_stall_share": 0.767,  # tick 1 with tick 0 (a span of 100 ms or all there is)
        "network_drops_while_saturated": 3,
    }
    line = s.warning()
    assert line is not None and line.startswith("3 of 5 network drops came at ticks")


@pytest.mark.fast
def test_the_pressure_is_read_once_a_tick_in_back_to_back_windows() -> None:
    """K ticks take K + 1 readings (the first tick's start, then each tick's end), and each
    tick's figures are the differences of consecutive readings."""
    clock = iter([0.0, 0.010, 0.060, 0.080])  # s: the start, then the end of ticks 0, 1, 2
    stall = iter([5.0, 5.001, 5.046, 5.057])  # the host's stall so far, s
    reads: list[float] = []

    def read() -> float:
        reads.append(next(stall))
        return reads[-1]

    windows, s = TickWindows(read, lambda: next(clock)), Saturation()
    flags = []
    for drops in (0, 3, 0):
        windows.start()  # every tick's begin: a reading before the first only
        wall, stalled = windows.end()
        flags.append(s.tick(wall, stalled, drops))
    assert len(reads) == 4
    assert flags == [False, True, True]
    assert s.as_dict() == {
        "cpu_saturated_ticks": 2,
        "cpu_measured_ticks": 3,
        "cpu_max_stall_share": 0.767,  # tick 1 with tick 0 (a span of 100 ms or all there is)
        "network_drops_while_saturated": 3,
    }
    unmeasured = TickWindows(lambda: None, iter([0.0, 0.01]).__next__)
    assert unmeasured.end()[1] is None  # no PSI: no stall figure


@pytest.mark.fast
def test_no_pressure_file_leaves_the_ticks_unmeasured_and_says_nothing() -> None:
    s = Saturation()
    assert s.tick(0.05, None, 4) is False
    assert s.as_dict()["cpu_saturated_ticks"] is None and s.network_drops == 4
    assert s.warning() is None
    missing = CpuPressure("/nonexistent/pressure")
    assert not missing.available and missing.stall_s() is None


@pytest.mark.fast
def test_drops_only_at_free_ticks_give_no_warning() -> None:
    s = Saturation()
    s.tick(0.3, 0.0, 5)
    s.tick(0.12, 0.108, 0)
    assert s.saturated_ticks == 1 and s.drops_while_saturated == 0 and s.warning() is None


@pytest.mark.fast
def test_short_ticks_are_judged_over_the_last_100_ms() -> None:
    """Ticks of 4 ms whose pressure readings step between 0 % and 100 % (the kernel's totals
    advance in steps of a few ms): judged over 100 ms, every one of a starved stretch (2 in 3
    read 100 %) is saturated, and a drop at a tick that read 0 % is flagged; a quiet stretch
    (1 in 5) is free again once the starved ticks are out of its span."""
    s = Saturation()
    starved = [(0.004, 0.004 if (k + 1) % 3 else 0.0, 1 if k == 8 else 0) for k in range(30)]
    quiet = [(0.004, 0.004 if k % 5 == 0 else 0.0, 0) for k in range(60)]
    flags = [s.tick(w, st, d) for w, st, d in starved + quiet]
    assert all(flags[:30]) and not any(flags[-30:]), flags
    assert starved[8][1] == 0.0 and s.drops_while_saturated == 1 == s.network_drops


def _hog(seconds: float, spinning: Any) -> None:
    import time

    end = time.monotonic() + seconds
    spinning.release()  # the run starts once every hog spins (a run starts in a fraction of a
    while time.monotonic() < end:  # second: its first ticks would otherwise go unstarved)
        pass


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists(PRESSURE_FILE), reason="the kernel has no CPU pressure file")
@pytest.mark.timeout(300)  # a 20-follower run on a machine starved on purpose
def test_network_drops_of_a_starved_run_are_all_flagged(tmp_path: Path) -> None:
    """Four CPU hogs beside a 20-follower network-links run with a 2 ms link timeout: the run
    reports network drops (late data of starved processes), and every one of them came at a
    tick the world saw saturated; the warning line says so."""
    ctx = multiprocessing.get_context("spawn")
    spinning = ctx.Semaphore(0)
    hogs = [ctx.Process(target=_hog, args=(120.0, spinning), daemon=True) for _ in range(4)]
    for h in hogs:
        h.start()
    try:
        for i in range(len(hogs)):
            assert spinning.acquire(timeout=60), f"hog {i + 1} of {len(hogs)} did not start"
        proc = subprocess.run(
            [
                *FORMATION,
                "run",
                "ring-20",
                "--set",
                "run.T=2",
                "--links",
                "network",
                "--set",
                "run.link_timeout_ms=2",
                "--set",
                "run.on_agent_loss=continue",
                "--no-record",
                "--json",
            ],
            capture_output=True,
            text=True,
            timeout=240,
            check=False,
            cwd=tmp_path,
        )
    finally:
        for h in hogs:
            h.kill()
            h.join(5)
    assert proc.returncode == 0, proc.stderr[-3000:]
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    drops = sum(row["network_drops"].values())
    assert drops > 0, row  # the starved processes' data was late
    assert row["cpu_saturated_ticks"] > 0
    said = {k: row[k] for k in ("network_drops", "cpu_saturated_ticks", "cpu_measured_ticks")}
    assert row["network_drops_while_saturated"] == drops, said
    assert "network drops came at ticks" in proc.stderr
    assert row["cpu_saturation_warning"] and row["neighbour_lateness_ms"]
