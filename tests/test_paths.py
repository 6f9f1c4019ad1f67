"""Paths and names a run is given (issue 23, item 7): an ``--out`` that is a file or cannot be
made, a run id ``.`` or ``..``, give one line naming the flag as typed and exit code 2, and with
``--json`` a failure row; nothing is started (this is the fast tier: starting a process here
would fail the test)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from formation.cli.main import main

pytestmark = pytest.mark.fast


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, list[str], dict]:
    code = main(["run", "--set", "run.T=0.1", "--json", *argv])
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    row = json.loads(out.strip().splitlines()[-1])
    return code, lines, row


@pytest.mark.parametrize(
    ("where", "says"),
    [
        ("file", "is a file, not a directory"),
        ("under-file", "is a file, not a directory"),
        ("/proc/1/x", "cannot make the directory /proc/1/x"),
    ],
)
def test_an_out_that_cannot_be_a_directory_is_one_line_and_exit_2(
    where: str, says: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "f").write_text("a file\n")
    out = {"file": tmp_path / "f", "under-file": tmp_path / "f" / "sub"}.get(where, Path(where))
    code, lines, row = _run(capsys, "--out", str(out))
    assert code == 2, lines
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"formation: error: --out {out}: "), lines
    assert says in lines[0], lines
    assert "Traceback" not in lines[0]
    assert row["exit_code"] == 2 and says in row["error"], row
    assert row["command"] == "run", row


@pytest.mark.parametrize("run_id", [".", "..", "a/b", "x" * 65])
@pytest.mark.parametrize("flag", ["--run-id", "--run-id="])
def test_a_bad_run_id_is_one_line_naming_the_flag_as_typed(
    run_id: str, flag: str, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [flag + run_id] if flag.endswith("=") else [flag, run_id]
    code, lines, row = _run(capsys, *argv)
    assert code == 2, lines
    assert len(lines) == 1, lines
    assert f"--run-id {run_id!r}: a run id is" in lines[0], lines
    assert "--run " not in lines[0], lines
    assert row["exit_code"] == 2 and "--run-id" in row["error"], row


def test_a_node_names_its_own_flag(capsys: pytest.CaptureFixture[str]) -> None:
    """``formation agent --run ..``: the node's flag is ``--run``."""
    from formation.agent.process import main as agent_main

    code = agent_main(["--run", "..", "--id", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and "--run '..': a run id is" in err[0], err


def test_a_good_run_id_still_passes() -> None:
    from formation.contract.keys import check_run_id

    for run_id in ("a", "...", "paper-example-1-0a1b2c3d", "x.y_z-1", "x" * 64):
        assert check_run_id(run_id, "--run-id") == run_id
