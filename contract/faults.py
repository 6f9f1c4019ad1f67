"""Fault specifications: the scenario's ``[[faults]]`` tables and the CLI's ``--fault`` strings.

Both become the same validated, frozen dataclasses. Times are simulated seconds; a fault at time
t acts from the first tick k with k dt >= t, and a window [t0, t1) covers the ticks with
t0 <= k dt < t1. The grammar and the meaning of each kind are in ``docs/faults.md``.

--fault grammar: ``KIND key=value ...``, values: a number, ``all``, a link ``1-2``, a leader
link ``leader-3`` (or ``leader``: every leader link), a list ``4,5`` or ``1-2,leader-1``; e.g.
``--fault "cut link=1-2 t0=5 t1=10"``, ``--fault "loss link=all p=0.1"``, ``--fault "delay
link=all,leader ticks=2"``, ``--fault "kill follower=3 t=20"``.

Every link fault (cut, loss, burst, delay) takes the same targets: one link, a list, ``all``
(every graph link), ``leader-i`` (follower i's leader link), ``leader`` (every leader link), and
lists mixing them. ``ticks = 0`` (delay) and ``p = 0`` (loss) are accepted and change nothing.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from formation.contract.errors import ScenarioError

INF = math.inf

LINK_KINDS = ("cut", "leader_cut", "loss", "burst", "partition", "delay")
TARGETED_KINDS = ("cut", "loss", "burst", "delay")  # the kinds with a ``link`` key
PROCESS_KINDS = ("kill", "freeze", "restart")
KINDS = LINK_KINDS + PROCESS_KINDS + ("noise",)
ROLES = ("agent", "world", "leader")


@dataclass(frozen=True)
class Fault:
    """One fault. ``links`` are 1-based edges (None = every graph link); ``leader`` the followers
    whose leader link it takes (cut, loss, burst, delay); ``followers`` ids."""

    index: int
    kind: str
    t0: float = 0.0
    t1: float = INF
    links: tuple[tuple[int, int], ...] | None = None
    followers: tuple[int, ...] = ()
    leader: tuple[int, ...] = ()
    p: float = 0.0
    p_good_to_bad: float = 0.0
    p_bad_to_good: float = 1.0
    loss_good: float = 0.0
    loss_bad: float = 1.0
    ticks: int = 0
    role: str = "agent"
    duration: float = 0.0
    sigma_p: float = 0.0
    sigma_v: float = 0.0

    def tick_window(self, dt: float) -> tuple[int, float]:
        """(first tick, end tick exclusive) of [t0, t1) on the tick grid."""
        return first_tick(self.t0, dt), (INF if self.t1 == INF else first_tick(self.t1, dt))

    def as_dict(self) -> dict[str, Any]:
        """Every parsed field in JSON's types (a run's result echoes its faults so):
        ``links`` a list of [i, j] (None: every graph link), ``followers`` a list, ``t1``
        None for "until the end" (JSON has no Infinity)."""
        out: dict[str, Any] = {}
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            if name == "links":
                value = None if value is None else [list(e) for e in value]
            elif name in ("followers", "leader"):
                value = list(value)
            elif isinstance(value, float) and not math.isfinite(value):
                value = None
            out[name] = value
        return out

    def describe(self) -> str:
        where = ""
        if self.kind in TARGETED_KINDS:
            leader = [f"leader-{i}" for i in self.leader]
            if self.links is None:
                where = " all links" + "".join(f", {x}" for x in leader)
            else:
                where = " link " + ",".join([f"{a}-{b}" for a, b in self.links] + leader)
        if self.followers:
            where += " follower " + ",".join(map(str, self.followers))
        if self.kind in PROCESS_KINDS and self.role != "agent":
            where = f" {self.role}"
        when = (
            f" t={self.t0:g}"
            if self.kind in PROCESS_KINDS
            else (f" [{self.t0:g}, {'end' if self.t1 == INF else f'{self.t1:g}'})")
        )
        what = {
            "loss": f" p={self.p:g}",
            "burst": f" p_good_to_bad={self.p_good_to_bad:g} p_bad_to_good={self.p_bad_to_good:g}"
            f" loss_good={self.loss_good:g} loss_bad={self.loss_bad:g}",
            "delay": f" ticks={self.ticks}",
            "freeze": f" duration={self.duration:g}",
            "noise": f" sigma_p={self.sigma_p:g} sigma_v={self.sigma_v:g}",
        }.get(self.kind, "")
        return f"{self.kind}{where}{when}{what}"

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Fault:
        """The inverse of :meth:`as_dict` (a row's or a log's faults)."""
        out = dict(data)
        out["t1"] = INF if out.get("t1") is None else out["t1"]
        if out.get("links") is not None:
            out["links"] = tuple(tuple(e) for e in out["links"])
        out["followers"] = tuple(out.get("followers", ()))
        out["leader"] = tuple(out.get("leader", ()))
        return cls(**out)


def first_tick(t: float, dt: float) -> int:
    """The first tick k with k dt >= t (to 1e-9 of a tick)."""
    return max(0, math.ceil(t / dt - 1e-9))


# --------------------------------------------------------------------------------------------
# The --fault grammar
# --------------------------------------------------------------------------------------------


def parse_fault_flag(text: str) -> dict[str, Any]:
    """``"cut link=1-2 t0=5 t1=10"`` -> ``{"kind": "cut", "link": [1, 2], "t0": 5, "t1": 10}``."""
    words = text.split()
    if not words:
        raise ScenarioError(
            "--fault", "(empty)", 'expected KIND key=value ..., e.g. "cut link=1-2 t0=5 t1=10"'
        )
    out: dict[str, Any] = {"kind": words[0]}
    for word in words[1:]:
        key, sep, value = word.partition("=")
        if not sep or not key or not value:
            raise ScenarioError(f"--fault {text!r}", word, "expected key=value")
        out[key] = _flag_value(value)
    return out


def _flag_value(value: str) -> Any:
    if value == "all":
        return "all"
    if "-" in value[1:] and all(part.isdigit() for part in value.split("-")):
        return [int(part) for part in value.split("-")]
    if "," in value:
        return [_flag_value(part) for part in value.split(",") if part]
    for cast in (int, float):
        try:
            return cast(value)
        except ValueError:
            pass
    return value


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------

_KEYS: dict[str, set[str]] = {
    "cut": {"link", "t0", "t1"},
    "leader_cut": {"follower", "t0", "t1"},
    "loss": {"link", "p", "t0", "t1"},
    "burst": {"link", "p_good_to_bad", "p_bad_to_good", "loss_good", "loss_bad", "t0", "t1"},
    "partition": {"group", "t0", "t1"},
    "delay": {"link", "ticks", "t0", "t1"},
    "kill": {"follower", "role", "t"},
    "freeze": {"follower", "role", "t", "duration"},
    "restart": {"follower", "t"},
    "noise": {"sigma_p", "sigma_v", "t0", "t1"},
}


def validate_faults(
    items: Any,
    n: int,
    edges: Sequence[tuple[int, int]],
    source: str,
    path: str = "faults",
    leader_links: Sequence[int] | None = None,
) -> tuple[Fault, ...]:
    """Validate a list of fault tables (from TOML or --fault) against the run's followers, edges
    and leader links (the followers that hear the leader; None: every follower)."""
    if items is None:
        return ()
    if not isinstance(items, list):
        raise ScenarioError(source, path, "expected an array of [[faults]] tables")
    edge_set = set(edges)
    out = []
    for index, item in enumerate(items, start=1):
        key = f"{path}.{index}" if path else ""
        if not isinstance(item, Mapping):
            raise ScenarioError(source, key or "fault", "expected a table")
        hearing = tuple(range(1, n + 1)) if leader_links is None else tuple(sorted(leader_links))
        out.append(_validate_one(dict(item), index, n, edge_set, hearing, source, key))
    return tuple(out)


def _validate_one(
    item: dict[str, Any],
    index: int,
    n: int,
    edges: set[tuple[int, int]],
    hearing: tuple[int, ...],
    source: str,
    key: str,
) -> Fault:
    def err(name: str, message: str) -> ScenarioError:
        return ScenarioError(source, f"{key}.{name}" if key else name, message)

    kind = item.pop("kind", None)
    if kind not in KINDS:
        raise err("kind", f"{kind!r} is not one of {', '.join(KINDS)}")
    allowed = _KEYS[kind]
    for name in item:
        if name not in allowed:
            raise err(
                name, f"unknown key for a {kind} fault (allowed: {', '.join(sorted(allowed))})"
            )

    def number(
        name: str, default: Any = None, low: float | None = None, high: float | None = None
    ) -> float:
        if name not in item:
            if default is None:
                raise err(name, f"missing key (a {kind} fault needs it)")
            return float(default)
        value = item[name]
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or not math.isfinite(value)
        ):
            raise err(name, f"expected a finite number, got {value!r}")
        if low is not None and value < low or high is not None and value > high:
            raise err(name, f"must be in [{low}, {high}], got {value!r}")
        return float(value)

    def follower_id(name: str) -> int:
        value = item.get(name)
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= n:
            raise err(name, f"expected a follower id in 1..{n}, got {value!r}")
        return value

    def targets(name: str) -> tuple[tuple[tuple[int, int], ...] | None, tuple[int, ...]]:
        """(graph links, None for every one; leader links by follower) of a ``link`` value: a
        link [i, j], "all", "leader", "leader-i", or a list of them."""
        form = 'a link [i, j], "all", "leader", "leader-i" or a list of them'
        if name not in item:
            raise err(name, f"missing key ({form})")
        value = item[name]
        if (
            isinstance(value, list)
            and value
            and all(isinstance(x, int) and not isinstance(x, bool) for x in value)
        ):
            value = [value]  # one link [i, j]
        items = value if isinstance(value, list) else [value]
        if not items:
            raise err(name, f"expected {form}, got {item[name]!r}")
        graph: list[tuple[int, int]] | None = []
        leader: list[int] = []
        for x in items:
            if x == "all":
                graph = None
            elif x == "leader":
                leader.extend(hearing)
            elif isinstance(x, str) and x.startswith("leader-") and x[7:].isdigit():
                fid = int(x[7:])
                if fid not in hearing:
                    heard = ", ".join(map(str, hearing)) or "none"
                    raise err(
                        name,
                        f"follower {fid} has no leader link (the followers that hear the leader: "
                        f"{heard})",
                    )
                leader.append(fid)
            elif (
                isinstance(x, list)
                and len(x) == 2
                and all(isinstance(y, int) and not isinstance(y, bool) for y in x)
            ):
                edge = (min(x), max(x))
                if edge not in edges:
                    raise err(name, f"{edge[0]}-{edge[1]} is not a link of the topology")
                if graph is not None and edge not in graph:
                    graph.append(edge)
            else:
                raise err(name, f"expected {form}, got {item[name]!r}")
        return (None if graph is None else tuple(graph)), tuple(sorted(set(leader)))

    def follower_ids(name: str) -> tuple[int, ...]:
        """A follower id, a list of them, or "all" (every follower that hears the leader)."""
        value = item.get(name)
        if value == "all":
            return hearing
        values = value if isinstance(value, list) and value else [value]
        ids: set[int] = set()
        for x in values:
            if isinstance(x, bool) or not isinstance(x, int) or not 1 <= x <= n:
                raise err(name, f'expected follower ids in 1..{n} or "all", got {value!r}')
            ids.add(x)
        return tuple(sorted(ids))

    t0 = number("t0", 0.0, low=0.0)
    t1 = number("t1", INF) if "t1" in item else INF
    if t1 <= t0:
        raise err("t1", f"must be greater than t0 = {t0:g}, got {t1:g}")
    fault = {"index": index, "kind": kind, "t0": t0, "t1": t1}
    if kind in TARGETED_KINDS:
        fault["links"], fault["leader"] = targets("link")
    if kind == "leader_cut":
        fault["followers"] = follower_ids("follower")
    elif kind == "loss":
        fault["p"] = number("p", low=0.0, high=1.0)
    elif kind == "burst":
        fault["p_good_to_bad"] = number("p_good_to_bad", low=0.0, high=1.0)
        fault["p_bad_to_good"] = number("p_bad_to_good", low=0.0, high=1.0)
        fault["loss_good"] = number("loss_good", 0.0, low=0.0, high=1.0)
        fault["loss_bad"] = number("loss_bad", 1.0, low=0.0, high=1.0)
    elif kind == "partition":
        group = item.get("group")
        group = [group] if isinstance(group, int) and not isinstance(group, bool) else group
        if (
            not isinstance(group, list)
            or not group
            or any(isinstance(x, bool) or not isinstance(x, int) or not 1 <= x <= n for x in group)
        ):
            raise err(
                "group", f"expected a list of follower ids in 1..{n}, got {item.get('group')!r}"
            )
        if len(set(group)) == n:
            raise err("group", "a partition must leave some followers on the other side")
        fault["followers"] = tuple(sorted(set(group)))
    elif kind == "delay":
        ticks = item.get("ticks")
        if isinstance(ticks, bool) or not isinstance(ticks, int) or ticks < 0:
            raise err("ticks", f"expected a whole number of ticks >= 0, got {ticks!r}")
        fault["ticks"] = ticks
    elif kind in PROCESS_KINDS:
        fault["t0"] = number("t", low=0.0)
        fault["t1"] = INF
        role = item.get("role", "agent")
        if role not in ROLES or (kind == "restart" and role != "agent"):
            raise err(
                "role",
                f"expected one of {', '.join(ROLES if kind != 'restart' else ('agent',))}, "
                f"got {role!r}",
            )
        fault["role"] = role
        if role == "agent":
            fault["followers"] = (follower_id("follower"),)
        elif "follower" in item:
            raise err("follower", f"a {kind} of the {role} names no follower")
        if kind == "freeze":
            fault["duration"] = number("duration", low=0.0)
            if fault["duration"] <= 0:
                raise err("duration", "must be > 0")
    elif kind == "noise":
        fault["sigma_p"] = number("sigma_p", 0.0, low=0.0)
        fault["sigma_v"] = number("sigma_v", 0.0, low=0.0)
    return Fault(**fault)


def restarts_need_kills(faults: Sequence[Fault], dt: float, source: str) -> None:
    """A restart must follow a kill (or a freeze) of the same follower."""
    for f in faults:
        if f.kind != "restart":
            continue
        fid = f.followers[0]
        before = [
            g
            for g in faults
            if g.kind in ("kill", "freeze")
            and g.role == "agent"
            and g.followers == (fid,)
            and g.t0 < f.t0
        ]
        if not before:
            raise ScenarioError(
                source,
                f"faults.{f.index}",
                f"restart of follower {fid} at t={f.t0:g} follows no kill or freeze of it",
            )
