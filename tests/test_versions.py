"""Every process reports its build when it joins, and a run does not mix builds (issue 15, item 7;
docs/architecture.md, "Join").

A process of another build is a real one: a copy of the project's sources with one line changed
(another law) or the project as it was before the check existed (its scenario query carries no
version), started by hand into a live run with the command the run prints. Real processes, real
Zenoh on 127.0.0.1.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tarfile
from collections.abc import Iterator
from io import BytesIO
from pathlib import Path

import pytest

from formation.contract.messages.wire import SCHEMA_VERSION
from formation.contract.version import (
    PACKAGES,
    ROOT,
    BuildInfo,
    build_info,
    decode_join_request,
    encode_join_request,
    sources_hash,
)
from tests.helpers import FORMATION, hand_command, no_orphans, star_port  # noqa: F401 (fixture)

RUN = [
    "run",
    "--set",
    "run.T=0.5",
    "--manual",
    "5",
    "--join-timeout",
    "60",
]  # and --listen (a free port)


@pytest.mark.fast
def test_a_join_request_round_trips_and_an_older_query_has_none() -> None:
    req = decode_join_request(encode_join_request("agent", 3, wire=SCHEMA_VERSION))
    assert req is not None and req.name == "agent 3" and req.build == build_info()
    assert decode_join_request(encode_join_request("world", wire=SCHEMA_VERSION)).name == "world"  # type: ignore[union-attr]
    for older in (
        None,
        b"",
        b"\xc1 not msgpack",
        b"\x90",
        b"\x81\xa4join\x01",
    ):  # nothing, garbage, no build
        assert decode_join_request(older) is None


@pytest.mark.fast
def test_the_sources_hash_sees_one_changed_character(tmp_path: Path) -> None:
    copy = copy_sources(tmp_path / "copy")
    assert sources_hash(copy) == build_info().sources
    law = copy / "agent" / "law.py"
    law.write_text(law.read_text().replace("def ", "def  ", 1))
    assert sources_hash(copy) != build_info().sources
    assert not BuildInfo("0.1.0", "unknown", sources_hash(copy)).same_law(
        BuildInfo("0.1.0", "unknown", "x")
    )


def copy_sources(dest: Path) -> Path:
    """The project's packages as they are now, without git (the commit reads "unknown")."""
    dest.mkdir(parents=True)
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            if "__pycache__" not in path.parts:
                target = dest / path.relative_to(ROOT)
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_bytes(path.read_bytes())
    # the one import name: formation/ links to the layers, as in the repository
    (dest / "formation").mkdir()
    for name in ("__init__.py", "__main__.py"):
        (dest / "formation" / name).write_bytes((ROOT / "formation" / name).read_bytes())
    for package in PACKAGES:
        (dest / "formation" / package).symlink_to(Path("..") / package)
    return dest


def older_checkout(dest: Path, added: str = "encode_join_request") -> Path:
    """The project as it was just before every process reported its build: git's tree of the
    parent of the commit that added the join request (or, ``added``, another string: the first
    commit that added it)."""
    git = ["git", "-C", str(ROOT)]
    found = subprocess.run(
        [*git, "log", "--reverse", "--format=%H", "-S", added],
        capture_output=True,
        text=True,
        check=False,
    )
    commit = next(iter(found.stdout.split()), "")
    if found.returncode != 0 or not commit:
        pytest.skip("needs the project's git history (the older build is an older commit)")
    tree = subprocess.run([*git, "archive", f"{commit}^"], capture_output=True, check=True).stdout
    dest.mkdir(parents=True)
    with tarfile.open(fileobj=BytesIO(tree)) as tar:
        tar.extractall(dest, filter="data")
    return dest


@pytest.fixture
def orchestrator(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[subprocess.Popen[str]]:
    extra = request.param
    proc = subprocess.Popen(
        [*FORMATION, *RUN, "--listen", f"tcp/127.0.0.1:{star_port()}", *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    yield proc
    if proc.poll() is None:
        proc.kill()
    proc.communicate(timeout=30)


def start_by_hand(tree: Path, args: list[str]) -> subprocess.CompletedProcess[str]:
    """``python -m formation.agent ARGS`` from another tree (its own sources come first on
    sys.path); ``python -m agent`` in a tree from before the one import name."""
    module = "formation.agent" if (tree / "formation").is_dir() else "agent"
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=tree,
        capture_output=True,
        text=True,
        timeout=90,
        check=False,
        env=_env_without_pythonpath(),
    )


def _env_without_pythonpath() -> dict[str, str]:
    import os

    return {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}


@pytest.mark.processes
@pytest.mark.parametrize("orchestrator", [["--no-record"]], indirect=True)
def test_a_follower_of_other_sources_is_refused_and_the_run_exits_3_naming_both(
    orchestrator: subprocess.Popen[str], tmp_path: Path
) -> None:
    copy = copy_sources(tmp_path / "other")
    (copy / "agent" / "law.py").write_text(
        (copy / "agent" / "law.py").read_text() + "\n# another law\n"
    )
    theirs, ours = sources_hash(copy), build_info().sources
    agent = start_by_hand(copy, hand_command(orchestrator))
    _, err = orchestrator.communicate(timeout=60)
    assert orchestrator.returncode == 3, err
    # the error line, then (issue 16) the line that says where the processes' logs are
    last = next(
        line for line in reversed(err.strip().splitlines()) if "the processes' logs" not in line
    )
    assert last.startswith("formation run: agent 5 started by hand"), err
    assert f"sources {theirs}" in last and f"sources {ours}" in last and "commit unknown" in last, (
        last
    )
    assert "--allow-version-mismatch" in last and "Traceback" not in err, err
    assert agent.returncode == 3, agent.stderr
    lines = agent.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        "formation agent: refused by the orchestrator"
    ), agent.stderr
    assert f"sources {theirs}" in lines[0] and f"sources {ours}" in lines[0], lines[0]


@pytest.mark.processes
@pytest.mark.parametrize("orchestrator", [["--no-record"]], indirect=True)
def test_a_follower_of_an_older_build_is_refused_as_older(
    orchestrator: subprocess.Popen[str], tmp_path: Path
) -> None:
    old = older_checkout(tmp_path / "old")
    agent = start_by_hand(old, hand_command(orchestrator))
    _, err = orchestrator.communicate(timeout=60)
    assert orchestrator.returncode == 3, err
    # the error line, then (issue 16) the line that says where the processes' logs are
    last = next(
        line for line in reversed(err.strip().splitlines()) if "the processes' logs" not in line
    )
    assert "a process of an older build asked to join" in last and "not joined: agent 5" in last, (
        err
    )
    assert f"sources {build_info().sources}" in last, last
    assert agent.returncode != 0, agent.stderr  # it cannot read the refusal it was sent


@pytest.mark.processes
@pytest.mark.parametrize(
    "orchestrator", [["--allow-version-mismatch", "--out", "rec"]], indirect=True
)
def test_allowed_mismatch_runs_warned_and_the_log_lists_every_build(
    orchestrator: subprocess.Popen[str], tmp_path: Path
) -> None:
    from mcap.reader import make_reader

    from formation.contract.logformat import META_BUILDS

    copy = copy_sources(tmp_path / "other")
    (copy / "agent" / "law.py").write_text(
        (copy / "agent" / "law.py").read_text() + "\n# another law\n"
    )
    agent = start_by_hand(copy, hand_command(orchestrator))
    _, err = orchestrator.communicate(timeout=90)
    assert orchestrator.returncode == 0, err
    assert agent.returncode == 0, agent.stderr
    assert "warning (--allow-version-mismatch): agent 5 started by hand" in err, err
    with open(tmp_path / "rec" / "run.mcap", "rb") as fh:
        meta = [m.metadata for m in make_reader(fh).iter_metadata() if m.name == META_BUILDS]
    assert meta, "no formation.builds metadata in the log"
    builds = json.loads(meta[-1]["json"])
    names = {"orchestrator", "world", "leader", "recorder", *(f"agent {i}" for i in range(1, 6))}
    assert set(builds) == names, builds
    for name, build in builds.items():
        want = sources_hash(copy) if name == "agent 5" else build_info().sources
        assert build["sources"] == want and build["version"] == build_info().version, (name, build)
        assert meta[-1][name].startswith(build["version"]), meta[-1]


@pytest.mark.processes
@pytest.mark.parametrize(
    "orchestrator", [["--no-record", "--allow-version-mismatch"]], indirect=True
)
def test_allowed_mismatch_refuses_another_wire_version_up_front(
    orchestrator: subprocess.Popen[str], tmp_path: Path
) -> None:
    """Issue 25, item 4: a build of another wire version (the project just before its messages'
    schema version 2, whose join request carries no wire version) is refused at its scenario
    query even with --allow-version-mismatch, with one line that says so, on both sides: no
    'bad scenario reply' after the join."""
    old = older_checkout(tmp_path / "old", "SCHEMA_VERSION = 2")
    agent = start_by_hand(old, hand_command(orchestrator))
    _, err = orchestrator.communicate(timeout=60)
    assert orchestrator.returncode == 3, err
    last = next(
        line for line in reversed(err.strip().splitlines()) if "the processes' logs" not in line
    )
    assert last.startswith("formation run: agent 5 started by hand"), err
    assert "does not say its wire version" in last and "refused up front" in last, last
    assert "bad scenario reply" not in err + agent.stderr, agent.stderr
    assert agent.returncode == 3 and "does not say its wire version" in agent.stderr, agent.stderr
