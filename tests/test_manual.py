"""Followers started by hand (issue 15, items 4 and 8; docs/multi-host.md): the run's word on its
recording agrees with its JSON, ``--manual`` needs an address others can reach, hand joins get a
longer deadline, a hand-started follower says when it is in, and the docs' hand-start example
runs as written. Real processes, real Zenoh on 127.0.0.1.
"""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from formation.orchestrator.certs import make_certs
from formation.orchestrator.placement import MANUAL_JOIN_TIMEOUT_S, join_deadline
from tests.helpers import FORMATION, no_orphans, star_port  # noqa: F401 (fixture)
from tests.helpers import hand_command as printed_hand_command

pytestmark = pytest.mark.processes

DOCS = Path(__file__).resolve().parent.parent / "docs" / "multi-host.md"


class Run:
    """A ``formation run`` waiting for hand-started follower 5, listening on 127.0.0.1:port."""

    def __init__(self, tmp: Path, *flags: str, proto: str = "tcp") -> None:
        self.port = star_port()
        self.listen = f"{proto}/127.0.0.1:{self.port}"
        self.proc = subprocess.Popen(
            [
                *FORMATION,
                "run",
                "--set",
                "run.T=0.5",
                "--manual",
                "5",
                "--listen",
                self.listen,
                "--json",
                *flags,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=tmp,
        )
        self.said: list[str] = []

    def hand_command(self) -> list[str]:
        """The command the run prints for follower 5, as a list (without ``formation agent``)."""
        return printed_hand_command(self.proc, self.said)

    def finish(self, timeout: float = 90) -> tuple[str, str]:
        out, err = self.proc.communicate(timeout=timeout)
        return out, "\n".join(self.said) + "\n" + err

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.communicate(timeout=30)


@pytest.fixture
def runs() -> Iterator[list[Run]]:
    made: list[Run] = []
    yield made
    for r in made:
        r.stop()


def agent(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "formation.agent", *args],
        capture_output=True,
        text=True,
        timeout=90,
        check=False,
        cwd=cwd,
    )


def test_an_incomplete_recording_exits_5_and_never_says_none_lost(
    tmp_path: Path, runs: list[Run]
) -> None:
    """Item 4: a hand-started follower without the recorder's endpoint and --wait-recorder (as
    the docs' example once had it): its bye never reaches the recorder. The JSON says the
    recording is incomplete; so must the human line, and the exit code is 5."""
    run = Run(tmp_path, "--out", "rec")
    runs.append(run)
    args = run.hand_command()
    recorder = f"tcp/127.0.0.1:{run.port + 2}"
    assert f"--connect {recorder}" in " ".join(args) and "--wait-recorder" in args, args
    i = args.index(recorder)
    args = args[: i - 1] + args[i + 1 :]
    args.remove("--wait-recorder")
    joined = agent(args, tmp_path)
    assert joined.returncode == 0, joined.stderr
    out, err = run.finish()
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["recording_complete"] is False, summary
    assert "bye/agent/5: not received" in summary["unverified"], summary
    assert run.proc.returncode == 5, err
    assert "none lost" not in out + err, err
    assert "RECORDING INCOMPLETE" in err and "bye/agent/5: not received" in err, err


def test_manual_without_an_address_others_reach_is_one_clear_error(tmp_path: Path) -> None:
    proc = subprocess.run(
        [*FORMATION, "run", "--manual", "5", "--no-record"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        cwd=tmp_path,
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert (
        len(lines) == 1
        and "--manual 5" in lines[0]
        and "--listen" in lines[0]
        and "127.0.0.1" in lines[0]
    ), lines


def test_manual_joins_get_a_longer_default_deadline(tmp_path: Path, runs: list[Run]) -> None:
    assert join_deadline(None, 10.0, False, (5,)) == MANUAL_JOIN_TIMEOUT_S >= 60
    assert join_deadline(None, 10.0, True, (5,)) == 10.0  # the scenario's own run.join_timeout_s
    assert join_deadline(7.0, 10.0, False, (5,)) == 7.0  # --join-timeout
    assert join_deadline(None, 10.0, False, ()) == 10.0
    run = Run(tmp_path, "--no-record")
    runs.append(run)
    args = run.hand_command()
    assert f"waiting up to {MANUAL_JOIN_TIMEOUT_S:g} s for follower 5" in run.said[-2], run.said
    assert args[args.index("--join-timeout") + 1] == f"{MANUAL_JOIN_TIMEOUT_S:g}", args
    run.proc.send_signal(signal.SIGTERM)
    _, err = run.finish()
    assert run.proc.returncode == 143, err


def docs_hand_start_example() -> str:
    """The docs' hand-start command (docs/multi-host.md, section 4), joined into one line."""
    blocks = re.findall(r"```sh\n(.*?)```", DOCS.read_text(), flags=re.DOTALL)
    for block in blocks:
        text = block.replace("\\\n", " ")
        for line in text.splitlines():
            if line.strip().startswith("formation agent --id 5"):
                return line.split("#")[0].strip()
    pytest.fail("docs/multi-host.md has no hand-start example (formation agent --id 5 ...)")


def test_the_docs_hand_start_example_joins_a_recorded_tls_run_and_says_so(
    tmp_path: Path, runs: list[Run]
) -> None:
    """Item 8: the docs' example, with the docs' addresses replaced by this machine's, joins a
    recorded TLS run; the recording is complete; the follower prints one line when it joins.
    It runs where only lab3's bundle was copied (item 10: no other host's key, no CA key)."""
    make_certs(str(tmp_path / "certs"), ["local=127.0.0.1", "lab3=127.0.0.1"])
    lab3 = tmp_path / "lab3"  # "the other machine": lab3's bundle alone, under certs/
    shutil.copytree(tmp_path / "certs" / "lab3", lab3 / "certs" / "lab3")
    assert sorted(f.name for f in (lab3 / "certs").rglob("*.pem")) == [
        "ca.pem",
        "lab3-key.pem",
        "lab3.pem",
    ]
    run = Run(tmp_path, "--out", "rec", "--tls", "certs", proto="tls")
    runs.append(run)
    printed = run.hand_command()
    example = docs_hand_start_example()
    run_id = printed[printed.index("--run") + 1]
    for offset in range(3):  # the orchestrator's, the world's and the recorder's endpoints
        example = example.replace(f"10.0.0.1:{7447 + offset}", f"127.0.0.1:{run.port + offset}")
    example = example.replace("--run RUN", f"--run {run_id}")
    # its graph neighbours 3 and 4 (lab3 in the docs, followers of this host here), in order
    printed_connects = [printed[i + 1] for i, a in enumerate(printed) if a == "--connect"]
    for docs_ep, here in zip(("10.0.0.3:7452", "10.0.0.3:7453"), printed_connects[3:], strict=True):
        example = example.replace(docs_ep, here.split("/", 1)[1])
    args = example.split()[2:]
    flags = {a for a in args if a.startswith("--")}
    assert flags >= {a for a in printed if a.startswith("--")}, (example, printed)
    joined = agent(args, lab3)
    assert joined.returncode == 0, joined.stderr
    said = joined.stdout.strip().splitlines()
    assert len(said) == 1 and said[0].startswith(f"formation agent 5: joined run {run_id}"), (
        joined.stdout
    )
    out, err = run.finish()
    assert run.proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["recording_complete"] and summary["messages_lost"] == 0, summary


def test_a_hand_started_follower_that_never_comes_is_named_not_its_neighbours(
    tmp_path: Path, runs: list[Run]
) -> None:
    """Follower 5 is never started: its neighbours 3 and 4 give up on its token first (at three
    quarters of the deadline, exit 3), but the cause is that 5 never joined, so the run names 5
    (and says who gave up waiting for it), not a link between them, and exits 3. The deadline
    (16 s) leaves 3 and 4 a quarter of it, 4 s, to start on a loaded machine: they give up three
    quarters of it after their own start, which must come before the run's deadline."""
    run = Run(tmp_path, "--no-record", "--join-timeout", "16")
    runs.append(run)
    run.hand_command()  # printed, and never run
    _out, err = run.finish()
    assert run.proc.returncode == 3, err
    lines = [
        ln
        for ln in err.splitlines()
        if ln.startswith("formation run:")
        and "waiting up to" not in ln
        and "the processes' logs" not in ln
    ]
    assert len(lines) == 1, err
    assert "not joined after 16 s: agent 5 (started by hand) (endpoints tried" in lines[0], lines[0]
    assert "agent 3 gave up waiting for its neighbour 5" in lines[0], lines[0]
    assert "agent 4 gave up waiting for its neighbour 5" in lines[0], lines[0]
    assert "cannot hear each other" not in lines[0] and "Traceback" not in err, lines[0]
