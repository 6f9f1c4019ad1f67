"""``formation replay --verify``'s entry point, :func:`verify`, and its result,
:class:`VerifyResult`: the checks run in their one order (reading and pairing, the law, the
world), and the first failure named."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from formation.analysis.logfile import LogError, open_log
from formation.analysis.verify.checks import Tally
from formation.analysis.verify.law import FollowerDiffs, Worst, check_law
from formation.analysis.verify.pairing import RunRecord
from formation.analysis.verify.world import check_leader, check_states, check_world
from formation.contract.errors import UserError
from formation.contract.messages.wire import SCHEMA_VERSION


@dataclass(frozen=True)
class VerifyResult:
    """What ``formation replay --verify`` found (its ``--json`` line is :meth:`as_dict`).

    ``checked`` of ``expected`` follower steps re-computed by the law (``late``: answers the
    world did not use; ``unpaired``: outs without their inbox and inboxes without their out);
    ``max_diff``, ``worst`` and ``per_follower``: the law's largest differences; ``checks`` and
    ``failures``: per check (in ``CHECKS`` order), the items looked at and those that failed;
    ``ok`` is False on any failure, and ``first_failure`` names the first one (which follower,
    which tick, which key), of the check ``failed_check``. ``platform``: "same" when every
    process of the log ran on this machine's platform (``contract/fingerprint.py``), "other"
    when one did not (``platform_note`` then says which, in one line: a difference in the last
    bit may be the platform's), "unknown" when the log does not say (an older build's)."""

    log: str
    checked: int
    expected: int
    followers: int
    ticks: int
    late: int
    unpaired: int
    max_diff: float
    worst: Worst
    tolerance: float
    ok: bool
    first_failure: str | None
    failed_check: str | None
    checks: dict[str, int]
    failures: dict[str, int]
    per_follower: dict[str, FollowerDiffs]
    platform: str = "unknown"
    platform_note: str | None = None

    def as_dict(self) -> dict[str, Any]:
        """The result as plain JSON types (``worst`` and each follower's diffs as maps)."""
        return dataclasses.asdict(self)


def verify(path: str, tolerance: float = 0.0) -> VerifyResult:
    """Check a run log from end to end (docs/logs.md, "Verifying a log"): every message numbered
    without a gap and paired (an out with the inbox it answers), exactly the steps the run was
    made of (every active follower at every tick), each follower's law re-run on its inputs,
    and the world re-run on the recorded states with its own code: inboxes, link states, the
    integration to the next state, the leader. ``ok`` is False on any failure; ``first_failure``
    names the first one (which follower, which tick, which key)."""
    if not tolerance >= 0:
        raise UserError(f"--tolerance {tolerance:g}: must be >= 0")
    log = open_log(path)
    from formation.analysis.filter import verify_blocker

    blocked = verify_blocker(log)  # a filtered log without every message of the run
    if blocked is not None:
        raise LogError(f"{log.path}: {blocked}")
    ver = log.schema_version
    if ver != SCHEMA_VERSION:
        raise LogError(
            f"{log.path}: its messages are of schema version {ver}; formation replay --verify "
            f"checks version {SCHEMA_VERSION} logs only (version 1: the world relayed "
            "the neighbours' data), formation report and formation info read it"
        )
    platform, note = platform_note(log.platforms)
    t = Tally()
    rec = RunRecord(log, t)
    rec.read()
    if not rec.states and not any(rec.outs.values()):
        raise LogError(
            f"{log.path}: no world states and no follower outputs in the log: nothing to verify"
        )
    K = rec.K = rec.extent()
    check_states(rec, K)
    rec.activity(K)
    rec.check_streams()
    rec.check_pairs(K)
    outcome = check_law(rec, tolerance)
    check_world(rec, K)
    check_leader(rec, K)
    expected = int(rec.used.sum())
    if outcome.checked != expected and not any(t.failed.values()):  # (cannot happen: a guard)
        t.fail(
            "coverage", K, f"{outcome.checked} of the run's {expected} follower steps re-computed"
        )
    check, first = t.first_failure()
    failures = sum(t.failed.values())
    if first is not None and failures > 1:
        counts = ", ".join(f"{c} {n}" for c, n in t.failed.items() if n)
        first += f" ({failures} failures in all: {counts})"
    return VerifyResult(
        log=str(log.path),
        checked=outcome.checked,
        expected=expected,
        followers=rec.n,
        ticks=K,
        late=outcome.late,
        unpaired=rec.unpaired,
        max_diff=outcome.worst.diff,
        worst=outcome.worst,
        tolerance=tolerance,
        ok=first is None,
        first_failure=first,
        failed_check=check,
        checks=dict(t.checked),
        failures=dict(t.failed),
        per_follower=outcome.per_follower,
        platform=platform,
        platform_note=note,
    )


def platform_note(platforms: dict[str, dict[str, str]]) -> tuple[str, str | None]:
    """("same" | "other" | "unknown", the one line for "other"): the log's processes' platforms
    against this machine's."""
    from formation.contract.fingerprint import PlatformInfo, platform_info

    if not platforms:
        return "unknown", None
    own = platform_info()
    others: dict[str, list[str]] = {}
    for name, data in platforms.items():
        info = PlatformInfo.from_dict(data)
        differs = "; ".join(info.differences(own)) if info is not None else "unreadable"
        if info is None or differs:
            where = f"{name} on {data.get('host', '?')}"
            others.setdefault(differs, []).append(where)
    if not others:
        return "same", None
    parts = [f"{', '.join(names)}: {differs}" for differs, names in others.items()]
    return "other", (
        "the log was recorded on another platform than this machine's ("
        + "; ".join(parts)
        + "; the log's vs this machine's): every check still runs, and a difference in the last "
        "bit may be the platform's, not the run's (docs/model.md)"
    )
