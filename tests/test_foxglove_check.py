"""A real client reads the logs (docs/testing.md, "A real client"): Foxglove's own TypeScript MCAP
readers (@mcap/core 2.2.2, @mcap/nodejs, @mcap/support, pinned in tools/foxglove-check/) read
four logs made by ``formation run`` through node: a plain run, a run with a kill, a 3-D run, and
a SIGKILLed recording after ``formation log recover``; and the log of format 1 in tests/data.
``tools/foxglove-check/check.mjs`` checks the CRCs (summary, every chunk, the data section where
one is stored), reads every message with the stream reader and the indexed reader, compares the
per-channel counts with the statistics and with ``formation info --json``, decodes the
``foxglove.*`` channels from the descriptors in the file, and holds ``/metrics`` and the one
clock to Foxglove's rules (format 2).

Skipped, saying why, where node or the npm packages are missing (``.ci/run`` installs both).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
from pathlib import Path
from typing import Any

import pytest

from tests.helpers import FORMATION, children_of, formation, no_orphans, wait_for  # noqa: F401

pytestmark = pytest.mark.slow

CHECK = Path(__file__).resolve().parents[1] / "tools" / "foxglove-check"
FORMAT1 = Path(__file__).resolve().parent / "data" / "format1-kill.mcap"
PACKAGES = ("@mcap/core", "@mcap/nodejs", "@mcap/support")


def _node() -> str:
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed (apt-get install nodejs npm; .ci/run does it)")
    missing = [p for p in PACKAGES if not (CHECK / "node_modules" / p / "package.json").is_file()]
    if missing:
        pytest.skip(
            f"the npm packages {', '.join(missing)} are not installed: "
            f"npm ci --prefix {CHECK} (.ci/run does it)"
        )
    return node


def _info(log: Path) -> Path:
    """``formation info LOG --json``, in a file beside the log."""
    proc = formation("info", log, "--json")
    assert proc.returncode == 0, proc.stderr
    out = log.with_name(log.name + ".info.json")
    out.write_text(proc.stdout)
    return out


def _run(out: Path, *args: str) -> Path:
    proc = formation("run", *args, "--out", out)
    assert proc.returncode == 0, proc.stderr
    return out / "run.mcap"


def _killed_recording(tmp: Path) -> tuple[Path, Path]:
    """A run whose recorder is SIGKILLed once its file holds a few chunks: (damaged, recovered)."""
    out = tmp / "killed"
    proc = subprocess.Popen(
        [*FORMATION, "run", "paper-example-1", "--set", "run.T=8", "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    damaged = out / "run.mcap"
    try:

        def recorder() -> int | None:
            for p in children_of(proc.pid):  # through the run's fork server
                if "formation.recorder" in p.argv:
                    return p.pid
            return None

        pid = wait_for(recorder, 60.0, "the run's recorder process")
        wait_for(
            lambda: damaged.is_file() and damaged.stat().st_size > 150_000,
            60.0,
            f"{damaged} to pass 150 kB (a few flushed chunks)",
        )
        os.kill(pid, signal.SIGKILL)
        _out, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 5, err  # the recording is incomplete (record.on_stall = abort)
    fixed = tmp / "recovered.mcap"
    rec = formation("log", "recover", damaged, fixed)
    assert rec.returncode == 0, rec.stderr
    return damaged, fixed


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    _node()
    tmp = tmp_path_factory.mktemp("foxcheck")
    short = ("--set", "run.T=1")
    made = {
        "plain": _run(tmp / "plain", "paper-example-1", *short),
        "kill": _run(
            tmp / "kill",
            "paper-example-1",
            *short,
            "--set",
            "run.on_agent_loss=continue",
            "--fault",
            "kill follower=3 t=0.5",
        ),
        "3d": _run(tmp / "3d", "paper-example-2", *short),
    }
    damaged, made["recovered"] = _killed_recording(tmp)
    made["format-1"] = FORMAT1
    return {"logs": made, "damaged": damaged, "tmp": tmp}


def _check(*pairs: Path) -> tuple[int, list[dict[str, Any]], str]:
    proc = subprocess.run(
        [_node(), str(CHECK / "check.mjs"), *map(str, pairs)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    return proc.returncode, [json.loads(line) for line in proc.stdout.splitlines()], proc.stderr


def test_foxgloves_readers_read_every_kind_of_log(logs: dict[str, Any], tmp_path: Path) -> None:
    names = list(logs["logs"])
    pairs = []
    for name in names:
        log = logs["logs"][name]
        if name == "format-1":  # a copy: the info file goes beside it, not into tests/data
            log = Path(shutil.copy(log, tmp_path / "format1.mcap"))
        pairs += [log, _info(log)]
    code, results, err = _check(*pairs)
    by_name = dict(zip(names, results, strict=True))
    assert code == 0, "\n".join(f"{n}: {r['problems']}" for n, r in by_name.items()) + err
    for name, res in by_name.items():
        assert res["ok"] and res["stream"]["done"], (name, res["problems"])
        assert res["messages"] == res["stream"]["messages"] > 0, name
        assert res["data_section_crc"] in ("match", "absent"), name
        if name == "format-1":
            assert res["format"] == "1" and res["metrics"]["schema_problems"], res
            continue
        assert res["format"] == "2" and res["clock_problems"] == 0, (name, res)
        assert res["metrics"]["schema_problems"] == [] and res["metrics"]["messages"] > 0
        assert res["metrics"]["message_problems"] == 0, (name, res["metrics"])
        if name != "recovered":  # the recovered log holds what the stream had: maybe no scene end
            assert set(res["decoded"]) == {"/events", "/scene/swarm", "/scene/shells"}, name


def test_a_sigkilled_recording_fails_foxgloves_readers_until_recovered(
    logs: dict[str, Any],
) -> None:
    damaged = logs["damaged"]
    info = logs["tmp"] / "damaged.info.json"  # formation info refuses it: an empty listing
    info.write_text(json.dumps({"channels": [], "messages": 0}))
    code, results, _err = _check(damaged, info)
    assert code == 1 and not results[0]["ok"]
    problems = " ".join(results[0]["problems"])
    assert "stream reader" in problems and "indexed reader" in problems, problems
