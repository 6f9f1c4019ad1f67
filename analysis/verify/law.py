"""``formation replay --verify``, the law: each follower's law re-run on its recorded inputs.

A follower's inputs of tick k are its inbox (world/to/<i>) and the data of each neighbour that
inbox lets through (its link codes, ``contract/radio.py``), less those its out says it did not
hear (``nw``, network links): neighbour j's data of tick t is what j's out of tick t - 1 carries
(``p``, ``v``, ``p0hat``, ``v0hat``), or, at j's first tick (0, or a rejoin), its inbox's sensed
state and its hello's estimates. The ``reports`` check holds every such datum to the state the
world sensed for j at that tick; the ``law`` check re-runs ``AgentCore.step`` on those inputs
and the estimator state of the follower's last out, and compares u and the next estimates
(within the tolerance, default 0). :func:`law_inputs` gives those inputs, for the tests.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from formation.analysis.logfile import LogError, open_log
from formation.analysis.verify.checks import Tally, bits_differ, largest_diff
from formation.analysis.verify.pairing import RunRecord
from formation.contract.messages.lockstep import (
    CONFLICT,
    HELLO,
    OUT,
    STALL,
    Inbox,
    Out,
    decode_inbox,
)

# Follower j's data of tick t, as its neighbours got it: data[j][t] = (p, v, p0hat, v0hat).
NeighbourData = dict[int, dict[int, tuple[Any, Any, Any, Any]]]


@dataclass(frozen=True)
class Worst:
    """The largest difference the law check found: how large, whose, at which tick, in what
    (``u``, ``p0hat`` or ``v0hat``); 0.0 and None when every step was the same to the bit."""

    diff: float = 0.0
    follower: int | None = None
    tick: int | None = None
    what: str | None = None


@dataclass(frozen=True)
class FollowerDiffs:
    """One follower's largest difference in u, p0hat and v0hat, over the ticks its law re-ran."""

    u: float
    p0hat: float
    v0hat: float
    ticks: int


@dataclass(frozen=True)
class LawOutcome:
    """What the law check counted: the run's steps re-computed (``checked``), the answers the
    world did not use (``late``), the largest difference, and each follower's."""

    checked: int
    late: int
    worst: Worst
    per_follower: dict[str, FollowerDiffs]


def neighbour_data(rec: RunRecord) -> NeighbourData:
    """Follower j's data of tick t as its neighbours got it: from its out of tick t - 1 (p, v,
    p0hat, v0hat), or at its first tick (0, a rejoin) its inbox's p, v and its hello's
    estimates."""
    data: NeighbourData = {i: {} for i in rec.ids}
    for j in rec.ids:
        hello: Out | None = None
        first_of: set[int] = set()
        for inst, _seq, out in rec.outs[j]:
            if out.type == HELLO:
                hello = out
            elif out.type == OUT:
                data[j][out.k + 1] = (out.p, out.v, out.p0hat, out.v0hat)
                if inst not in first_of and hello is not None and out.k in rec.inboxes[j]:
                    first_of.add(inst)  # the first tick of this process: its data went at once
                    box = decode_inbox(rec.inboxes[j][out.k][0], rec.dim)
                    data[j][out.k] = (box.p, box.v, hello.p0hat, hello.v0hat)
    return data


def heard_inbox(
    rec: RunRecord,
    i: int,
    out: Out,
    box: Inbox,
    data: NeighbourData,
) -> Inbox | str:
    """The inbox as follower i's law took it, or why it cannot be rebuilt from the log."""
    rows: list[list[float]] = []
    delayed: list[tuple[int, int]] = []
    lag = dict(box.delayed)
    neighbours = rec.sc.topology.neighbours(i)
    if len(box.links) != len(neighbours):
        return (
            f"its inbox has {len(box.links)} link states, the follower {len(neighbours)} neighbours"
        )
    if out.unheard and rec.sc.run.links != "network":
        return f"its out says it did not hear {list(out.unheard)}, in a run with emulated links"
    for j, code in zip(neighbours, box.links, strict=False):
        if code != 0 or j in out.unheard or j in out.gone:
            continue
        t = box.k - lag.get(j, 0)
        got = data[j].get(t)
        if got is None:
            return (
                f"its inbox lets follower {j}'s data of tick {t} through, and no message in "
                f"the log carries it (agent/{j}/out of tick {t - 1})"
            )
        rows.append([float(j), *got[0], *got[1], *got[2], *got[3]])
        if lag.get(j, 0):
            delayed.append((j, lag[j]))
    return dataclasses.replace(box, nbrs=rows, delayed=tuple(delayed))


def check_law(rec: RunRecord, tolerance: float) -> LawOutcome:
    """Each follower's law (AgentCore.step) on its recorded inputs: its inbox and the
    neighbours' data the inbox's link states let through, and its estimator state (first the
    ``reports`` check of that data)."""
    from formation.agent.core import AgentCore

    t = rec.tally
    K = rec.K
    checked = late = 0
    diffs: dict[int, dict[str, float]] = {}
    worst = Worst()
    data = neighbour_data(rec)
    check_reports(rec, data)
    for i in rec.ids:
        core = AgentCore(rec.sc, i)
        per = diffs[i] = {"u": 0.0, "p0hat": 0.0, "v0hat": 0.0, "ticks": 0}
        state: tuple[Any, Any] | None = None
        # in the follower's own order: hello, out 0, out 1, ...
        for _inst, seq, out in rec.outs[i]:
            if out.type == HELLO:
                state = (out.p0hat, out.v0hat)
                continue
            if out.type in (STALL, CONFLICT):
                continue  # no step: the run stopped at that tick (a path failed, a conflict)
            box = rec.inboxes[i].get(out.k)
            if box is None or state is None:
                if state is None:
                    t.fail(
                        "law",
                        out.k,
                        f"follower {i}, tick {out.k} (agent/{i}/out seq {seq}): no hello "
                        "before it: no estimator state to re-run the law from",
                    )
                state = (out.p0hat, out.v0hat)
                continue  # (no inbox: the pairing check names it)
            heard = heard_inbox(rec, i, out, decode_inbox(box[0], rec.dim), data)
            if isinstance(heard, str):
                t.fail(
                    "law",
                    out.k,
                    f"follower {i}, tick {out.k} (agent/{i}/out seq {seq}): {heard}",
                )
                state = (out.p0hat, out.v0hat)
                continue
            core.tick = out.k
            core.p0hat, core.v0hat = state
            res = core.step(heard)
            assert out.u is not None
            bad = None
            for what, a, b in (
                ("u", res.u, out.u),
                ("p0hat", res.p0hat_next, out.p0hat),
                ("v0hat", res.v0hat_next, out.v0hat),
            ):
                d = largest_diff(a, b)
                per[what] = max(per[what], d)
                if d > worst.diff:
                    worst = Worst(diff=d, follower=i, tick=out.k, what=what)
                if d > tolerance and bad is None:
                    bad = (what, d)
            if bad:
                t.fail(
                    "law",
                    out.k,
                    f"follower {i}, tick {out.k} (agent/{i}/out seq {seq}): {bad[0]} differs "
                    f"from the law's by {bad[1]:.3g} > tolerance {tolerance:g}",
                )
            else:
                t.ok("law")
            per["ticks"] += 1
            if out.k < K and rec.used[out.k, i - 1]:
                checked += 1
            else:
                late += 1  # answered, but not used: the world had given up on it
            state = (out.p0hat, out.v0hat)
    return LawOutcome(
        checked=checked,
        late=late,
        worst=worst,
        per_follower={
            str(i): FollowerDiffs(
                u=p["u"], p0hat=p["p0hat"], v0hat=p["v0hat"], ticks=int(p["ticks"])
            )
            for i, p in diffs.items()
        },
    )


def check_reports(rec: RunRecord, data: NeighbourData) -> None:
    """Every follower's data of tick t + 1 (sent with its out of tick t) is its own state as
    the world sensed it at tick t + 1 (its inbox then), where it has one."""
    t = rec.tally
    for j in rec.ids:
        for _inst, seq, out in rec.outs[j]:
            if out.type != OUT:
                continue
            nxt = rec.inboxes[j].get(out.k + 1)
            if nxt is None:
                continue  # lost, or the end of the run
            box = decode_inbox(nxt[0], rec.dim)
            if bits_differ(out.p, box.p) or bits_differ(out.v, box.v):
                t.fail(
                    "reports",
                    out.k + 1,
                    f"follower {j}, tick {out.k} (agent/{j}/out seq {seq}): the p, v "
                    f"it sent its neighbours for tick {out.k + 1} are not its state as "
                    f"the world sensed it then (world/to/{j} seq {nxt[1]})",
                )
            else:
                t.ok("reports")


def law_inputs(path: str) -> dict[int, list[Inbox | None]]:
    """Per tick, per follower (index id-1), the inbox as its law took it in a recorded run: the
    world's inbox with the rows of the neighbours' data it let through (and that was heard), as
    ``formation replay --verify`` rebuilds them; None where the log holds no step."""
    log = open_log(path)
    v = RunRecord(log, Tally())
    v.read()
    data = neighbour_data(v)
    out: dict[int, list[Inbox | None]] = {}
    for i in v.ids:
        for _inst, _seq, step in v.outs[i]:
            box = v.inboxes[i].get(step.k)
            if step.type != OUT or box is None:
                continue
            heard = heard_inbox(v, i, step, decode_inbox(box[0], v.dim), data)
            if isinstance(heard, str):
                raise LogError(f"{log.path}: follower {i}, tick {step.k}: {heard}")
            out.setdefault(step.k, [None] * v.n)[i - 1] = heard
    return out
