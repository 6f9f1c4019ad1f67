"""The same numbers on every machine, or a refusal (issue 23, item 6; docs/model.md): every
process's platform (``contract/fingerprint.py``) goes into its join request, the orchestrator
refuses another platform before tick 0 unless ``--allow-platform-mismatch`` (then the row says
``bit_comparable`` false), and, with ``--allow-version-mismatch``, other sources join only when
they speak the run's wire version (issue 25, item 4).

The fast tests drive the orchestrator's ``BuildCheck`` with fake queries; the process tests start
real runs: a process on another platform is a real Zenoh session that sends a join request with
another platform (this machine has one platform: no process of ours can differ but by its
request), and a build of another wire version is the project's own older commit.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import pytest

from formation.contract.fingerprint import (
    FIELDS,
    PlatformInfo,
    cpu_flags,
    maths_digest,
    platform_info,
)
from formation.contract.messages.wire import SCHEMA_VERSION
from formation.contract.version import (
    BuildInfo,
    build_info,
    decode_join_request,
    encode_join_request,
)
from formation.orchestrator.versions import ALLOWED, PLATFORM_ALLOWED, REFUSED, BuildCheck
from tests.helpers import (  # noqa: F401 (no_orphans: a fixture)
    FORMATION,
    formation,
    hand_command,
    no_orphans,
    star_port,
    wait_for,
    zenoh_session,
)

OTHER = dataclasses.replace(platform_info(), cpu="avx avx2 avx512f fma", numpy="1.26.4")


@pytest.mark.fast
def test_the_platform_is_this_machine_s_and_round_trips() -> None:
    own = platform_info()
    assert all(getattr(own, name) for name in FIELDS), own
    assert PlatformInfo.from_dict(own.as_dict()) == own and own.bit_comparable(own)
    assert maths_digest() == own.maths  # deterministic
    assert PlatformInfo.from_dict({**own.as_dict(), "cpu": 3}) is None
    assert PlatformInfo.from_dict(None) is None
    assert OTHER.differences(own) == [
        f"cpu avx avx2 avx512f fma vs {own.cpu}",
        f"numpy 1.26.4 vs {own.numpy}",
    ]
    assert not OTHER.bit_comparable(own)


@pytest.mark.fast
def test_the_cpu_flags_are_the_kernel_picking_ones_sorted() -> None:
    x86 = "processor\t: 0\nflags\t\t: fpu sse2 avx2 aes fma avx sse4_2 avx512f rdrand\n"
    assert cpu_flags(x86) == "avx avx2 avx512f fma sse4_2"
    assert cpu_flags("Features\t: fp asimd evtstrm aes sve\n") == "asimd sve"
    assert cpu_flags("model name : something\n") == "unknown"


@pytest.mark.fast
def test_the_maths_digest_sees_one_ulp_of_libm(monkeypatch: pytest.MonkeyPatch) -> None:
    """A libm whose exp is one ulp off on one argument of the walk has another digest."""
    real_exp, calls = math.exp, []

    def exp(x: float) -> float:
        calls.append(x)
        return math.nextafter(real_exp(x), math.inf) if len(calls) == 500 else real_exp(x)

    monkeypatch.setattr(math, "exp", exp)
    assert maths_digest() != platform_info().maths


@pytest.mark.fast
def test_a_join_request_says_its_wire_version_and_platform() -> None:
    req = decode_join_request(encode_join_request("agent", 2, wire=SCHEMA_VERSION))
    assert req is not None and req.wire == SCHEMA_VERSION and req.platform == platform_info()
    older = msgpack.packb({"join": 1, "role": "agent", "follower": 2, "build": BUILD_OTHER})
    req = decode_join_request(older)  # a build from before the wire version and the platform
    assert req is not None and req.wire is None and req.platform is None


# ---- the orchestrator's check, with fake queries ---------------------------------------------

BUILD_OTHER = {"version": "0.1.0", "commit": "unknown", "sources": "0123456789abcdef"}


@dataclass
class FakePayload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


@dataclass
class FakeQuery:
    """A scenario query as Zenoh hands it to the queryable: its payload, and what was replied."""

    payload: FakePayload | None
    replies: list[tuple[str, bytes]] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)

    def reply(self, key: str, payload: bytes) -> None:
        self.replies.append((key, payload))

    def reply_err(self, text: str) -> None:
        self.errors.append(text)


def request(
    build: dict[str, str] | None = None,
    platform: PlatformInfo | None = None,
    wire: int | None = SCHEMA_VERSION,
) -> FakeQuery:
    obj: dict[str, Any] = {
        "join": 1,
        "role": "agent",
        "follower": 3,
        "host": "lab3",
        "pid": 77,
        "build": build or build_info().as_dict(),
    }
    if wire is not None:
        obj["wire"] = wire
    if platform is not None:
        obj["platform"] = platform.as_dict()
    return FakeQuery(FakePayload(msgpack.packb(obj)))


def check(**flags: bool) -> tuple[BuildCheck, list[tuple[str, str, str]]]:
    pushed: list[tuple[str, str, str]] = []
    return (
        BuildCheck(
            "r1",
            "formation/r1/scenario",
            b"SCENARIO",
            lambda r: f"on {r.host}",
            lambda tag, key, data: pushed.append((tag, key, data.decode())),
            **flags,
        ),
        pushed,
    )


@pytest.mark.fast
def test_the_same_sources_and_platform_get_the_scenario() -> None:
    bc, pushed = check()
    q = request(platform=platform_info())
    bc.on_query(q)
    assert q.replies == [("formation/r1/scenario", b"SCENARIO")] and not q.errors
    assert [tag for tag, _, _ in pushed] == ["build"] and bc.bit_comparable
    assert bc.platforms_snapshot()["agent 3"] == platform_info()


@pytest.mark.fast
def test_another_platform_is_refused_naming_what_differs() -> None:
    bc, pushed = check()
    q = request(platform=OTHER)
    bc.on_query(q)
    assert not q.replies and len(q.errors) == 1, q
    line = q.errors[0]
    assert line.startswith("refused by the orchestrator of run r1: agent 3 on lab3 computes on")
    assert "cpu avx avx2 avx512f fma vs" in line and "numpy 1.26.4 vs" in line, line
    assert "--allow-platform-mismatch" in line, line
    assert pushed[0][:2] == (REFUSED, "agent 3") and pushed[0][2] in line


@pytest.mark.fast
def test_a_request_without_a_platform_is_another_platform() -> None:
    bc, _ = check()
    q = request(platform=None)
    bc.on_query(q)
    assert q.errors and "it does not say its own" in q.errors[0], q


@pytest.mark.fast
def test_allow_platform_mismatch_lets_it_in_flagged_not_bit_comparable() -> None:
    bc, pushed = check(allow_platform_mismatch=True)
    q = request(platform=OTHER)
    bc.on_query(q)
    assert q.replies and not q.errors
    assert [tag for tag, _, _ in pushed] == [PLATFORM_ALLOWED, "build"], pushed
    assert not bc.bit_comparable and bc.platforms_snapshot()["agent 3"] == OTHER


@pytest.mark.fast
def test_allow_version_mismatch_lets_in_other_sources_of_the_same_wire_version() -> None:
    bc, pushed = check(allow_mismatch=True)
    q = request(build=BUILD_OTHER, platform=platform_info())
    bc.on_query(q)
    assert q.replies and not q.errors
    assert [tag for tag, _, _ in pushed] == [ALLOWED, "build"] and not bc.bit_comparable


@pytest.mark.parametrize(
    ("wire", "says"),
    [
        (SCHEMA_VERSION - 1, f"speaks wire version {SCHEMA_VERSION - 1}"),
        (None, "does not say its wire version"),
    ],
)
@pytest.mark.parametrize("allowed", [True, False])
@pytest.mark.fast
def test_other_sources_of_another_wire_version_are_refused_up_front_even_when_allowed(
    wire: int | None, says: str, allowed: bool
) -> None:
    """Flag or not, the line says that no flag lets it in (the hint points the right way)."""
    bc, pushed = check(allow_mismatch=allowed, allow_platform_mismatch=True)
    q = request(build=BUILD_OTHER, platform=platform_info(), wire=wire)
    bc.on_query(q)
    assert not q.replies and len(q.errors) == 1, q
    assert says in q.errors[0] and f"speaks wire version {SCHEMA_VERSION}" in q.errors[0]
    assert "refused up front" in q.errors[0], q.errors[0]
    assert pushed[0][:2] == (REFUSED, "agent 3")


@pytest.mark.fast
def test_an_older_build_without_a_join_request_is_refused_even_when_allowed() -> None:
    bc, pushed = check(allow_mismatch=True)
    q = FakeQuery(None)
    bc.on_query(q)
    assert not q.replies and "it cannot say its wire version" in q.errors[0], q
    assert "or pass --allow-version-mismatch" not in q.errors[0], q
    assert pushed[0][:2] == (REFUSED, "")


@pytest.mark.fast
def test_other_sources_are_still_refused_without_the_flag() -> None:
    bc, _ = check(allow_platform_mismatch=True)
    q = request(build=BUILD_OTHER, platform=platform_info())
    bc.on_query(q)
    assert q.errors and "the sources differ" in q.errors[0], q
    assert BuildInfo.from_dict(BUILD_OTHER) is not None


# ---- real runs -----------------------------------------------------------------------------

RUN = ["run", "--set", "run.T=0.3", "--manual", "5", "--join-timeout", "60", "--json"]


@dataclass
class Started:
    """A ``formation run`` waiting for follower 5, started by hand: its process, port, run id and
    the hand-start command it printed."""

    proc: subprocess.Popen[str]
    port: int
    run_id: str
    command: list[str]


def start_run(cwd: Path, *extra: str) -> Started:
    port = star_port()
    proc = subprocess.Popen(
        [*FORMATION, *RUN, "--listen", f"tcp/127.0.0.1:{port}", *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=cwd,
    )
    command = hand_command(proc)
    return Started(proc, port, command[command.index("--run") + 1], command)


def join_as_another_platform(run: Started) -> list[Any]:
    """A scenario query of 'agent 5' on another platform, from a session of this test linked to
    the run's orchestrator: the replies (an error or the scenario)."""
    from formation.contract.keys import Keys
    from formation.transport.session import query

    payload = msgpack.packb(
        {
            "join": 1,
            "role": "agent",
            "follower": 5,
            "host": "elsewhere",
            "pid": 1,
            "build": build_info().as_dict(),
            "wire": SCHEMA_VERSION,
            "platform": OTHER.as_dict(),
        }
    )
    key = Keys(run.run_id).scenario
    with zenoh_session(f"tcp/127.0.0.1:{run.port}") as session:
        # (a query sent before the link is up reaches nobody: it is asked again)
        replies = wait_for(
            lambda: list(query(session, key, payload, 2.0)), 30, "a reply to the scenario query"
        )
    return [
        r.err.payload.to_bytes().decode() if r.err is not None else r.ok.payload.to_bytes()
        for r in replies
    ]


def finish(run: Started) -> tuple[dict[str, Any], str]:
    out, err = run.proc.communicate(timeout=90)
    return json.loads(out.strip().splitlines()[-1]), err


@pytest.mark.processes
def test_a_process_of_another_platform_is_refused_before_tick_0(
    tmp_path: Path,
) -> None:
    run = start_run(tmp_path, "--no-record")
    try:
        replies = join_as_another_platform(run)
        row, err = finish(run)
    finally:
        if run.proc.poll() is None:
            run.proc.kill()
            run.proc.communicate()
    assert len(replies) == 1 and isinstance(replies[0], str), replies
    assert "agent 5 started by hand (on elsewhere) computes on another platform" in replies[0]
    assert run.proc.returncode == 3 and row["exit_code"] == 3, err
    assert "computes on another platform" in row["error"] and "numpy 1.26.4 vs" in row["error"]
    assert "running (startup" not in err and "Traceback" not in err, err  # before tick 0
    assert row["ticks_done"] == 0, row


@pytest.mark.processes
def test_allow_platform_mismatch_runs_flagged_and_the_log_and_verify_say_so(
    tmp_path: Path,
) -> None:
    run = start_run(tmp_path, "--out", "rec", "--allow-platform-mismatch")
    try:
        replies = join_as_another_platform(run)
        agent = subprocess.run(
            [*FORMATION, "agent", *run.command],
            capture_output=True,
            text=True,
            timeout=90,
            check=False,
            cwd=tmp_path,
        )
        row, err = finish(run)
    finally:
        if run.proc.poll() is None:
            run.proc.kill()
            run.proc.communicate()
    assert len(replies) == 1 and isinstance(replies[0], bytes), replies  # the scenario
    assert agent.returncode == 0, agent.stderr
    assert run.proc.returncode == 0 and row["bit_comparable"] is False, err
    assert "warning (--allow-platform-mismatch): agent 5 started by hand (on elsewhere)" in err, err
    log = tmp_path / "rec" / "run.mcap"
    info = formation("info", log)
    assert info.returncode == 0, info.stderr
    lines = [line for line in info.stdout.splitlines() if "(orchestrator, world" in line]
    assert lines and platform_info().describe() in lines[0], info.stdout
    assert f"elsewhere (agent 5): {OTHER.describe()}" in info.stdout, info.stdout
    as_json = formation("info", log, "--json")
    platforms = json.loads(as_json.stdout.splitlines()[-1])["platforms"]  # formation.platforms
    names = {"orchestrator", "world", "leader", "recorder", "agent 5 #2"}
    assert set(platforms) == names | {f"agent {i}" for i in range(1, 6)}, platforms
    assert platforms["agent 5"] == {**OTHER.as_dict(), "host": "elsewhere"}, platforms
    assert all(
        platforms[n] == {**platform_info().as_dict(), "host": platforms[n]["host"]} for n in names
    ), platforms
    verified = formation("replay", log, "--verify")
    assert verified.returncode == 0, verified.stdout + verified.stderr  # the same numbers here
    note = verified.stderr.strip().splitlines()
    assert len(note) == 1 and "recorded on another platform than this machine's" in note[0]
    assert "agent 5 on elsewhere: cpu avx avx2 avx512f fma vs" in note[0], note
