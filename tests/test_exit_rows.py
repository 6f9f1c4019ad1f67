"""Rows on every exit (issue 25, item 8): ``formation run --json`` prints every documented field
with its documented type (docs/results.md) whatever the exit code: 0 done, 1 a process failed (the
world killed), 3 not joined, 4 a follower lost under "abort" (a single-host kill fault), 5 the
recording incomplete (the recorder killed). ``aborted``, ``ticks_done``, ``followers_lost`` and
``processes`` are filled on each.

One short run per exit code, each cut to what its claim needs (0.3 s of simulated time, faults
in the first ticks, a join deadline of 2 s), run once for the module, four of them at once.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from formation.orchestrator.api import ROW_KEYS
from tests.helpers import (  # noqa: F401 (no_orphans: a fixture)
    FORMATION,
    children_of,
    no_orphans,
    star_port,
    wait_for,
)

pytestmark = pytest.mark.processes

RESULTS_MD = Path(__file__).resolve().parent.parent / "docs" / "results.md"
SHORT = ["--set", "run.T=0.3", "--json"]


def documented_types() -> dict[str, str]:
    """Every top-level key of the row's tables in docs/results.md and its type column."""
    types: dict[str, str] = {}
    for line in RESULTS_MD.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 3 or not cells[0].startswith("`"):
            continue
        keys = re.findall(r"`([^`]+)`", cells[0])
        parts = re.split(r",\s*(?![^\[]*\])", cells[1]) if cells[1] else []
        per_key = len(keys) > 1 and len(parts) == len(keys) and "null" not in parts
        for n, key in enumerate(keys):
            if key in ROW_KEYS and key not in types:
                types[key] = parts[n] if per_key else cells[1]
    return types


def _is(kind: str) -> Callable[[Any], bool]:
    simple: dict[str, Callable[[Any], bool]] = {
        "str": lambda v: isinstance(v, str),
        "int": lambda v: type(v) is int,
        "float": lambda v: type(v) is float,
        "bool": lambda v: type(v) is bool,
        "object": lambda v: isinstance(v, dict),
        "list": lambda v: isinstance(v, list),
        "list of str": lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v),
        "list of objects": lambda v: isinstance(v, list) and all(isinstance(x, dict) for x in v),
        "[int, int]": lambda v: (
            isinstance(v, list) and len(v) == 2 and all(type(x) is int for x in v)
        ),
    }
    return simple[kind]


def check_type(key: str, value: Any, documented: str) -> str | None:
    """Why ``value`` does not have the documented type (None when it does). A key without a type
    in the docs (the recorder's counts) is not checked; null is allowed where the type says so,
    and in a failure's row wherever the run did not get that far (the rules of docs/results.md)."""
    if not documented:
        return None
    kinds = [k for k in re.split(r",\s*(?![^\[]*\])", documented) if k != "null"]
    if value is None or any(_is(k)(value) for k in kinds):
        return None
    return f"{key} = {value!r}: documented {documented}"


def nullable(documented: str) -> bool:
    return not documented or "null" in documented


class Runs:
    """One ``formation run --json`` per exit code: code -> (its row, its stderr)."""

    def __init__(self, cwd: Path) -> None:
        self.cwd = cwd
        self.rows: dict[int, tuple[dict[str, Any], str]] = {}

    def run(self, *args: str) -> subprocess.Popen[str]:
        return subprocess.Popen(
            [*FORMATION, "run", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=self.cwd,
        )

    def finish(self, proc: subprocess.Popen[str], code: int) -> None:
        """The run meant to exit ``code``; one that exits otherwise says how (its stderr)."""
        out, err = proc.communicate(timeout=90)
        lines = out.strip().splitlines()
        assert lines, f"no row on stdout (exit {proc.returncode}): {err}"
        row = json.loads(lines[-1])
        assert proc.returncode == code, (
            f"{proc.args}: exit {proc.returncode}, not {code}:\n{err}\nits faults: {row['faults']}"
        )
        self.rows[code] = (row, err)


@pytest.fixture(scope="module")
def rows(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Runs]:
    runs = Runs(tmp_path_factory.mktemp("exits"))
    procs: list[subprocess.Popen[str]] = []
    codes = [0, 1, 3, 4, 5]
    try:
        for args in (  # at once: each waits mostly for its processes to start
            [*SHORT, "--out", "done"],  # 0, recorded
            [*SHORT, "--no-record", "--fault", "kill role=world t=0.05"],  # 1
            [*SHORT, "--no-record", "--manual", "5", "--join-timeout", "2"]  # 3
            + ["--listen", f"tcp/127.0.0.1:{star_port()}"],
            [*SHORT, "--no-record", "--fault", "kill follower=3 t=0.05"],  # 4
        ):
            procs.append(runs.run(*args))
        # 5: the recorder killed once the run runs (paced, so that it is still running then)
        procs.append(runs.run("--set", "run.T=20", "--json", "--realtime", "--out", "cut"))
        recorder = wait_for(
            lambda: next((p for p in children_of(procs[-1].pid) if p.role == "recorder"), None),
            60,
            "the run's recorder",
        )
        assert procs[-1].stderr is not None
        for line in procs[-1].stderr:  # until the run says it runs (its tick 0)
            if ": running (startup" in line:
                break
        os.kill(recorder.pid, signal.SIGKILL)
        for proc, code in zip(procs, codes, strict=True):
            runs.finish(proc, code)
        yield runs
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()


@pytest.mark.parametrize("code", [0, 1, 3, 4, 5])
def test_every_documented_field_has_its_type_on_every_exit(rows: Runs, code: int) -> None:
    assert code in rows.rows, f"no run exited {code}: {sorted(rows.rows)}"
    row, err = rows.rows[code]
    types = documented_types()
    assert set(ROW_KEYS) <= set(types) | {"engine"}, set(ROW_KEYS) - set(types)
    assert list(row)[: len(ROW_KEYS)] == list(ROW_KEYS), "every key, in order"
    wrong = [w for key in ROW_KEYS if (w := check_type(key, row[key], types.get(key, "")))]
    assert not wrong, f"exit {code}: {wrong}"
    assert row["exit_code"] == code and (row["error"] is None) == (code == 0), row["error"]
    # filled on every exit (docs/results.md)
    assert type(row["ticks_done"]) is int and isinstance(row["followers_lost"], list), row
    assert row["processes"] and all(
        type(p["pid"]) is int and (p["exit"] is None or type(p["exit"]) is int)
        for p in row["processes"].values()
    ), row["processes"]
    # why it ended early: every failure here stopped the run before its last tick
    assert (row["aborted"] is None) == (code == 0), row["aborted"]
    if code in (0, 4):  # the world wrote its result: every metric, as in a simulate row
        missing = [k for k in ROW_KEYS if row[k] is None and not nullable(types.get(k, ""))]
        assert not missing, f"exit {code}: null {missing}"


def test_an_abort_s_row_has_the_loss_and_the_world_s_ticks(rows: Runs) -> None:
    row, err = rows.rows[4]
    assert [lost["follower"] for lost in row["followers_lost"]] == [3], row["followers_lost"]
    assert 0 < row["ticks_done"] < row["ticks"] and "follower 3" in row["aborted"], row
    assert row["processes"]["agent 3"]["exit"] == -signal.SIGKILL, row["processes"]


def test_a_run_that_never_started_did_no_tick(rows: Runs) -> None:
    row, err = rows.rows[3]
    assert row["ticks_done"] == 0 and row["followers_lost"] == [], row
    assert "not joined" in row["aborted"] and "world" in row["processes"], row
