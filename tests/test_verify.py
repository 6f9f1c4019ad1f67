"""`formation replay --verify` cannot be fooled: real logs of real runs, edited with the mcap
library (tests/log_helpers.py ``edit_log``: read the file, write a new one with one change, the
recorder's counts made to match), each edit refused with exit 1 and one line naming the follower,
the tick and the key; and logs of runs with faults still verify.

Two recorded runs serve the module: paper-example-1 for 1 s without faults, and the same with a
partition, a kill and a restart, a freeze past the deadline, noise, a delayed link and random
loss. Real processes, real Zenoh on 127.0.0.1, real files; nothing left behind.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation.analysis.logfile import open_log
from formation.cli.main import main
from formation.contract.scenario import load_scenario
from tests.helpers import FORMATION, no_orphans  # noqa: F401
from tests.log_helpers import edit_log, nothing_left, pack, unpack  # noqa: F401

pytestmark = pytest.mark.processes

T = 1.0
DT = 0.01
TICKS = round(T / DT)
N = 5
# The fault run: tick numbers of its process faults (t / dt).
KILL, RESTART, FREEZE = 30, 50, 70
FAULTS = [
    "partition group=4,5 t0=0.1 t1=0.4",
    f"kill follower=3 t={KILL * DT}",
    f"restart follower=3 t={RESTART * DT}",
    f"freeze follower=2 t={FREEZE * DT} duration=1.6",
    "noise sigma_p=0.01 sigma_v=0.01 t0=0.15 t1=0.35",
    "delay link=1-2 ticks=3 t0=0.2 t1=0.45",
    "loss link=all p=0.2 t0=0.55 t1=0.8",
]


def _record(d: Path, *extra: str) -> Path:
    proc = subprocess.run(
        [*FORMATION, "run", "paper-example-1", "--set", f"run.T={T}", *extra, "--out", d, "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    return d / "run.mcap"


@pytest.fixture(scope="module")
def plain(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _record(tmp_path_factory.mktemp("plain") / "run")


@pytest.fixture(scope="module")
def faulty(tmp_path_factory: pytest.TempPathFactory) -> Path:
    flags = [x for f in FAULTS for x in ("--fault", f)]
    return _record(
        tmp_path_factory.mktemp("faulty") / "run",
        "--set",
        "run.on_agent_loss=continue",
        "--set",
        "run.loss_deadline_s=1",
        *flags,
    )


def _verify(
    path: Path, capsys: pytest.CaptureFixture[str], *flags: str
) -> tuple[int, dict[str, Any], list[str]]:
    """`formation replay PATH --verify --json`: the exit code, the JSON, the lines on stderr."""
    capsys.readouterr()
    code = main(["replay", str(path), "--verify", "--json", *flags])
    out, err = capsys.readouterr()
    return code, json.loads(out.strip().splitlines()[-1]), err.strip().splitlines()


def _refused(
    path: Path, capsys: pytest.CaptureFixture[str], check: str, *needles: str
) -> dict[str, Any]:
    """The log is refused: exit 1, ok false, one line on stderr naming the first failure, which is
    of ``check`` and holds every needle."""
    code, res, err = _verify(path, capsys)
    assert code == 1 and res["ok"] is False, res
    assert len(err) == 1, err
    assert res["failed_check"] == check, (res["failed_check"], err)
    assert err[0] == f"formation replay --verify: {res['first_failure']}"
    for needle in needles:
        assert needle in err[0], (needle, err[0])
    return res


def _edited(src: Path, tmp: Path, change: Any, **kw: Any) -> Path:
    dst = tmp / "edited.mcap"
    done = edit_log(src, dst, change, **kw)
    assert done["changed"] + done["dropped"] > 0, "the edit changed nothing"
    return dst


def _at(rel: str, k: int, edit: Any) -> Any:
    """A change applying ``edit(obj)`` to the message of key ``rel`` of tick k (None: drop it)."""

    def change(r: str, nth: int, payload: bytes) -> bytes | None:
        if r != rel:
            return payload
        obj = unpack(payload)
        if obj["k"] != k:
            return payload
        if edit is None:
            return None
        edit(obj)
        return pack(obj)

    return change


def _ulp(x: float) -> float:
    return float(np.nextafter(x, np.inf))


# --------------------------------------------------------------------------------------------
# logs as recorded
# --------------------------------------------------------------------------------------------


def test_an_unedited_log_verifies_every_step_exactly_once(plain: Path) -> None:
    proc = subprocess.run(
        [*FORMATION, "replay", plain, "--verify", "--json"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["ok"] and res["first_failure"] is None and not any(res["failures"].values()), res[
        "failures"
    ]
    assert (
        res["checked"] == res["expected"] == N * TICKS
        and res["ticks"] == TICKS
        and res["followers"] == N
    )
    assert res["late"] == 0 and res["unpaired"] == 0 and res["max_diff"] == 0.0
    checks = res["checks"]
    assert (
        checks["law"] == checks["coverage"] == checks["inboxes"] == checks["pairing"] == N * TICKS
    )
    assert checks["integration"] == checks["controls"] == TICKS and checks["links"] == TICKS + 1
    log = open_log(plain)
    byes = sum(c.count for c in log.run_channels if log.relative(c.topic).startswith("bye/"))
    assert checks["sequence"] == log.run_message_count - byes  # every numbered message of the run


def test_a_log_with_faults_still_verifies(faulty: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = open_log(faulty)
    events = []
    for _t, _ns, payload in log.messages({f"{log.prefix}/events"}):
        obj = unpack(payload)
        if obj["event"] in ("lost", "rejoin"):
            events.append((obj["event"], obj["follower"], obj["k"]))
    # The faults did act (a freeze is a loss at its tick: the follower got its inbox, never
    # answered).
    assert events == [("lost", 3, KILL), ("rejoin", 3, RESTART), ("lost", 2, FREEZE)], events
    code, res, err = _verify(faulty, capsys)
    assert code == 0 and err == [], err
    assert res["ok"] and not any(res["failures"].values()), res["first_failure"]
    # Every active (follower, tick): follower 3 is gone over ticks KILL..RESTART-1; follower 2
    # answers nothing from FREEZE on.
    assert res["checked"] == res["expected"] == N * TICKS - (RESTART - KILL) - (TICKS - FREEZE)
    assert res["checks"]["links"] == TICKS + 1 and res["checks"]["integration"] == TICKS
    states = {}
    for _t, _ns, payload in log.messages({f"{log.prefix}/world/state"}):
        obj = unpack(payload)
        states[obj["k"]] = obj
    edges = list(load_scenario("paper-example-1").topology.edges)
    cross = [e for e, (a, b) in enumerate(edges) if (a in (4, 5)) != (b in (4, 5))]
    assert cross and all(states[20]["links"][e] == 2 for e in cross)  # the partition is in the log


# --------------------------------------------------------------------------------------------
# edited logs: each check refuses its edit
# --------------------------------------------------------------------------------------------


def test_one_changed_u_fails_the_law(
    plain: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def edit(obj: dict[str, Any]) -> None:
        obj["u"][0] += 1e-6

    res = _refused(
        _edited(plain, tmp_path, _at("agent/2/out", 40, edit)),
        capsys,
        "law",
        "follower 2, tick 40",
        "agent/2/out",
        "u differs",
    )
    # the world's u(40) and the step to tick 41 no longer match the out either
    assert res["failures"]["controls"] == 1 and res["failures"]["integration"] == 1


def test_the_tolerance_excuses_the_law_only(
    plain: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def edit(obj: dict[str, Any]) -> None:
        obj["u"][1] = _ulp(obj["u"][1])

    path = _edited(plain, tmp_path, _at("agent/4/out", 60, edit))
    code, res, err = _verify(path, capsys, "--tolerance", "1e-6")
    assert code == 1 and res["failures"]["law"] == 0 and res["failed_check"] == "controls", res[
        "failures"
    ]
    assert len(err) == 1 and "world/state of tick 61: u(k) of follower 4" in err[0], err


def test_one_dropped_inbox_is_named(
    plain: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    res = _refused(
        _edited(plain, tmp_path, _at("world/to/3", 41, None)),
        capsys,
        "pairing",
        "follower 3, tick 41",
        "world/to/3",
    )
    assert (
        res["unpaired"] == 1
        and res["failures"]["sequence"] == 1
        and res["failures"]["coverage"] == 1
    )


def test_the_gutted_log_of_issue_11_is_refused(
    plain: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """All inboxes but 5 removed: the old verify said ok (checked 5, unpaired 495). Of follower 1's
    5 steps, 4 can be re-run: at tick 0 its neighbours' data is their sensed state of tick 0,
    which only their (removed) inboxes of tick 0 hold."""
    kept = {"world/to/1": 5}

    def gut(rel: str, nth: int, payload: bytes) -> bytes | None:
        if rel.startswith("world/to/"):
            return payload if nth < kept.get(rel, 0) else None
        return payload

    res = _refused(
        _edited(plain, tmp_path, gut), capsys, "pairing", "follower 2, tick 0", "world/to/2"
    )
    assert res["unpaired"] == N * TICKS - 5 and res["checked"] == 4 and res["expected"] == N * TICKS
    assert res["failures"]["law"] == 1
    assert (
        res["failures"]["coverage"] == N * TICKS - 5 and res["failures"]["ends"] == N
    )  # each inbox stream's tail


def test_one_world_state_changed_by_one_ulp_fails_the_integration(
    plain: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def edit(obj: dict[str, Any]) -> None:
        p = np.frombuffer(obj["p"], dtype="<f8").copy()
        p[2 * (4 - 1) + 1] = _ulp(p[2 * (4 - 1) + 1])  # follower 4, y
        obj["p"] = p.tobytes()

    res = _refused(
        _edited(plain, tmp_path, _at("world/state", 50, edit)),
        capsys,
        "integration",
        "world/state of tick 50",
        "p of follower 4",
        "step from tick 49",
    )
    # into tick 50 and out of it; and tick 50's inboxes are no longer what the world sends for it
    assert res["failures"]["integration"] == 2 and res["failures"]["inboxes"] >= 1


def test_a_message_dropped_from_the_middle_of_a_stream_is_a_gap(
    plain: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    clocks = [
        unpack(p)["k"]
        for _t, _n, p in open_log(plain).messages({f"{open_log(plain).prefix}/world/clock"})
    ]
    assert len(clocks) > 5
    res = _refused(
        _edited(plain, tmp_path, _at("world/clock", clocks[3], None)),
        capsys,
        "sequence",
        "world/clock",
        "seq 3 missing",
        f"tick {clocks[2]} and tick {clocks[4]}",
    )
    assert sum(res["failures"].values()) == 1  # nothing but the numbering shows it


def test_the_recorders_counts_show_an_edit_that_does_not_fix_them(
    plain: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _edited(plain, tmp_path, _at("world/clock", 16, None), fix_counts=False)
    code, res, _err = _verify(path, capsys)
    assert code == 1 and res["failures"]["recording"] == 1 and res["failures"]["sequence"] == 1


def test_a_missing_tail_is_seen_from_the_publishers_final_count(
    plain: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    count = open_log(plain).recording["received_by_key"]["world/progress"]
    _refused(
        _edited(
            plain,
            tmp_path,
            lambda r, nth, p: None if r == "world/progress" and nth == count - 1 else p,
        ),
        capsys,
        "ends",
        "world/progress",
        f"sent {count}",
        f"holds {count - 1}",
    )


def _renumber(rel_drop: dict[str, int]) -> Any:
    """Drop the message of tick k on each key of ``rel_drop`` and renumber the rest of its
    stream, and the final counts in the byes, as a careful forger would."""

    def change(rel: str, nth: int, payload: bytes) -> bytes | None:
        obj = unpack(payload)
        if rel in rel_drop:
            if obj["k"] == rel_drop[rel] and obj["type"] != "hello":
                return None
            if obj["k"] > rel_drop[rel]:
                obj["seq"] -= 1
                return pack(obj)
        if rel.startswith("bye/"):
            sent = obj["counters"].get("sent_by_key", {})
            for key in rel_drop:
                if key in sent:
                    sent[key] -= 1
            return pack(obj)
        return payload

    return change


def test_a_step_removed_and_renumbered_is_missed_by_the_coverage(
    plain: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The inbox and the out of (follower 3, tick 41) removed, both streams renumbered, the byes
    and the recorder's counts fixed: nothing is unpaired and no number is missing, but the run
    had N x ticks steps and the log one fewer."""
    path = _edited(plain, tmp_path, _renumber({"world/to/3": 41, "agent/3/out": 41}))
    res = _refused(path, capsys, "coverage", "follower 3, tick 41", "world/to/3", "agent/3/out")
    assert res["failures"]["sequence"] == res["failures"]["pairing"] == res["failures"]["ends"] == 0
    # follower 3's out of tick 41 carried its data of tick 42: its neighbours 1, 2, 5 cannot be
    # re-run at tick 42 either (the law check names each), and its own tick 42 starts from the
    # estimates of tick 41, not of 42
    assert res["checked"] == N * TICKS - 1 - 3 and res["expected"] == N * TICKS
    assert res["failures"]["law"] == 3 + 1


def test_a_world_state_removed_and_renumbered_is_missing(
    plain: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _edited(plain, tmp_path, _renumber({"world/state": 60}))
    _refused(path, capsys, "states", "world/state of tick 60 is not in the log")


def test_an_inbox_the_world_did_not_send_fails_the_inboxes(
    plain: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def edit(obj: dict[str, Any]) -> None:
        obj["p"][0] = _ulp(obj["p"][0])

    code, res, err = _verify(_edited(plain, tmp_path, _at("world/to/1", 20, edit)), capsys)
    assert code == 1 and res["failures"]["inboxes"] == 1, res["failures"]
    assert len(err) == 1 and "follower 1, tick 20" in err[0]


def test_a_changed_leader_state_fails_the_leader(
    plain: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def change(rel: str, nth: int, payload: bytes) -> bytes | None:
        if rel != "leader/state" or nth != 1:
            return payload
        obj = unpack(payload)
        obj["v0"][2][0] = _ulp(obj["v0"][2][0])  # the third tick of the second batch
        return pack(obj)

    res = _refused(_edited(plain, tmp_path, change), capsys, "leader", "leader/state of tick")
    assert res["failures"]["leader"] >= 2  # not the step from the tick before, nor world/state's v0


def test_a_changed_link_state_fails_the_link_model(
    faulty: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    edges = list(load_scenario("paper-example-1").topology.edges)
    e = next(e for e, (a, b) in enumerate(edges) if (a in (4, 5)) != (b in (4, 5)))

    def edit(obj: dict[str, Any]) -> None:
        assert obj["links"][e] == 2  # cut by the partition
        obj["links"][e] = 0

    _refused(
        _edited(faulty, tmp_path, _at("world/state", 25, edit)),
        capsys,
        "links",
        "world/state of tick 25",
        f"link {edges[e][0]}-{edges[e][1]} is 0, the link model says 2",
    )


def test_a_log_of_schema_version_1_is_refused_by_verify_and_read_by_report_and_info(
    plain: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A log of the previous message schema (the world relayed the neighbours' data): replay
    --verify refuses it in one line naming the version; info says the version; report reads its
    world states and events (unchanged since version 1) and gives the same metrics."""
    from formation.analysis.logfile import log_info
    from formation.analysis.report import load_run

    def v1(rel: str, nth: int, payload: bytes) -> bytes:
        obj = unpack(payload)
        obj["ver"] = 1
        return pack(obj)

    def no_version(name: str, meta: dict[str, str]) -> dict[str, str]:
        return (
            {k: v for k, v in meta.items() if k != "schema_version"}
            if name == "formation.run"
            else meta
        )

    old = tmp_path / "v1.mcap"
    edit_log(plain, old, v1, metadata_change=no_version)
    capsys.readouterr()
    code = main(["replay", str(old), "--verify"])
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        code == 2 and len(err) == 1 and "schema version 1" in err[0] and "Traceback" not in err[0]
    ), err
    assert log_info(old)["schema_version"] == 1 and log_info(plain)["schema_version"] == 2
    assert load_run(old).metrics == load_run(plain).metrics
