"""Validating a scenario table (the dict a TOML file parses to) into ``contract.scenario.types``.

Every check raises :class:`contract.errors.ScenarioError` naming the file, the dotted key and
what is wrong; an unknown key is an error too (with the closest known key as a hint).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Iterable
from typing import Any

from formation.contract.errors import ScenarioError
from formation.contract.faults import restarts_need_kills, validate_faults
from formation.contract.graph import unreached
from formation.contract.hosts import parse_hosts
from formation.contract.scenario.types import (
    FollowerSpec,
    LawParams,
    LeaderInput,
    LeaderSpec,
    MetricsSpec,
    Offset,
    PiecewiseInput,
    RecordSpec,
    RunSpec,
    Scenario,
    SineTerm,
    SinusoidInput,
    Topology,
    Vector,
    WaypointInput,
    ZeroInput,
)

_MISSING = object()


def validate(data: dict[str, Any], source: str = "<scenario>") -> Scenario:
    """The validated Scenario of a scenario table; ``source`` names it in every error."""
    return _Validator(source).scenario(data)


_INTEGRATORS = ("euler", "exact")
DEFAULT_JOIN_TIMEOUT_S = 10.0
_LOSS_POLICIES = ("abort", "continue")
_STALL_POLICIES = ("abort", "continue")  # record.on_stall: a recorder that stalls


class _Table:
    """A TOML table being read: remembers which keys were used, so unknown ones are reported."""

    def __init__(self, data: Any, path: str, source: str) -> None:
        if not isinstance(data, dict):
            raise ScenarioError(source, path or "(top)", f"expected a table, got {kind_of(data)}")
        self.data = data
        self.path = path
        self.source = source
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def error(self, name: str, message: str) -> ScenarioError:
        return ScenarioError(self.source, self.key(name), message)

    def raw(self, name: str, default: Any = _MISSING) -> Any:
        self.used.add(name)
        if name in self.data:
            return self.data[name]
        if default is _MISSING:
            raise self.error(name, "missing key")
        return default

    def has(self, name: str) -> bool:
        return name in self.data

    def table(self, name: str, required: bool = True) -> _Table:
        value = self.raw(name, _MISSING if required else {})
        if not isinstance(value, dict):
            raise self.error(name, f"expected a table, got {kind_of(value)}")
        return _Table(value, self.key(name), self.source)

    def number(self, name: str, default: Any = _MISSING) -> float:
        value = self.raw(name, default)
        return _number(value, self.source, self.key(name))

    def integer(self, name: str, default: Any = _MISSING) -> int:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, f"expected an integer, got {kind_of(value)}")
        return value

    def boolean(self, name: str, default: Any = _MISSING) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.error(name, f"expected true or false, got {kind_of(value)}")
        return value

    def string(self, name: str, default: Any = _MISSING, choices: Iterable[str] = ()) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str):
            raise self.error(name, f"expected a string, got {kind_of(value)}")
        choices = tuple(choices)
        if choices and value not in choices:
            raise self.error(name, f"{value!r} is not one of {', '.join(choices)}")
        return value

    def vector(self, name: str, dim: int, default: Any = _MISSING) -> Vector:
        value = self.raw(name, default)
        return _vector(value, dim, self.source, self.key(name))

    def finish(self) -> None:
        """Reject keys nobody read: typos must not pass silently."""
        for name in self.data:
            if name not in self.used:
                close = difflib.get_close_matches(name, sorted(self.used), n=1)
                hint = f" (did you mean {self.key(close[0])}?)" if close else ""
                raise self.error(name, f"unknown key{hint}")


def kind_of(value: Any) -> str:
    """How a TOML value is named in a message: 'number 3', 'a table', ..."""
    if isinstance(value, bool):
        return f"boolean {str(value).lower()}"
    if isinstance(value, (int, float)):
        return f"number {value!r}"
    if isinstance(value, str):
        return f"string {value!r}"
    if isinstance(value, list):
        return f"an array of length {len(value)}"
    if isinstance(value, dict):
        return "a table"
    return type(value).__name__


def _number(value: Any, source: str, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(source, key, f"expected a number, got {kind_of(value)}")
    out = float(value)
    if not math.isfinite(out):
        raise ScenarioError(source, key, f"must be a finite number, got {value!r}")
    return out


def _vector(value: Any, dim: int, source: str, key: str) -> Vector:
    if not isinstance(value, list):
        raise ScenarioError(
            source, key, f"expected a vector of {dim} numbers, got {kind_of(value)}"
        )
    if len(value) != dim:
        raise ScenarioError(
            source, key, f"expected a vector of {dim} numbers (dim = {dim}), got {len(value)}"
        )
    return tuple(_number(x, source, f"{key}[{n}]") for n, x in enumerate(value, start=1))


class _Validator:
    def __init__(self, source: str) -> None:
        self.source = source

    def error(self, key: str, message: str) -> ScenarioError:
        return ScenarioError(self.source, key, message)

    def scenario(self, data: dict[str, Any]) -> Scenario:
        top = _Table(data, "", self.source)
        name = top.string("name", "scenario")
        description = top.string("description", "")
        dim = top.integer("dim")
        if dim not in (2, 3):
            raise top.error("dim", f"must be 2 or 3, got {dim}")
        run = self.run(top.table("run", required=False))
        law = self.law(top.table("control"), top.table("field"), dim, run.dt)
        followers = self.followers(top, dim)
        run_table = data.get("run", {})
        if isinstance(run_table, dict) and "join_timeout_s" not in run_table:
            # Start-up grows with the number of processes: 10 s, or 0.3 s a follower above that.
            run = dataclasses.replace(
                run, join_timeout_s=max(DEFAULT_JOIN_TIMEOUT_S, 0.3 * len(followers))
            )
        topology = self.topology(top.table("topology"), len(followers))
        leader = self.leader(top.table("leader"), dim)
        faults = validate_faults(
            top.raw("faults", []),
            len(followers),
            topology.edges,
            self.source,
            leader_links=topology.leader_links,
        )
        restarts_need_kills(faults, run.dt, self.source)
        hosts = parse_hosts(top.raw("hosts", None), len(followers), self.source)
        record_table = top.table("record", required=False)
        record = RecordSpec(
            on_stall=record_table.string("on_stall", "abort", _STALL_POLICIES),
            split_s=record_table.number("split_s", 0.0),
            split_mb=record_table.number("split_mb", 0.0),
        )
        for split_key in ("split_s", "split_mb"):
            if not getattr(record, split_key) >= 0:
                raise record_table.error(
                    split_key, f"must be >= 0 (0: no split), got {getattr(record, split_key)!r}"
                )
        record_table.finish()
        metrics = self.metrics(top.table("metrics", required=False), run.T)
        top.finish()
        return Scenario(
            name=name,
            description=description,
            dim=dim,
            run=run,
            law=law,
            topology=topology,
            leader=leader,
            followers=followers,
            faults=faults,
            hosts=hosts,
            record=record,
            metrics=metrics,
            source=self.source,
            raw=data,
        )

    def metrics(self, t: _Table, T: float) -> MetricsSpec:
        """``[metrics]``: the window of the row's ``window`` figures, within [0, T]."""
        after = t.number("after_s", 0.0)
        if not 0.0 <= after <= T:
            raise t.error("after_s", f"must be in [0, T = {T:g}], got {after:g}")
        until = None
        if t.has("until_s"):
            until = t.number("until_s")
            if not after < until <= T:
                raise t.error(
                    "until_s", f"must be in (after_s = {after:g}, T = {T:g}], got {until:g}"
                )
        t.finish()
        return MetricsSpec(after_s=after, until_s=until)

    def run(self, t: _Table) -> RunSpec:
        dt = t.number("dt", 0.01)
        if dt <= 0:
            raise t.error("dt", f"must be > 0, got {dt!r}")
        T = t.number("T", 60.0)
        if T <= 0:
            raise t.error("T", f"must be > 0, got {T!r}")
        ticks = round(T / dt)
        if ticks < 1 or abs(ticks * dt - T) > 1e-9 * max(T, 1.0):
            raise t.error("T", f"must be a whole multiple of run.dt = {dt!r}, got {T!r}")
        seed = t.integer("seed", 0)
        if seed < 0:
            raise t.error("seed", f"must be >= 0, got {seed}")
        integrator = t.string("integrator", "euler", _INTEGRATORS)
        on_loss = t.string("on_agent_loss", "abort", _LOSS_POLICIES)
        deadline = t.number("loss_deadline_s", 2.0)
        if deadline <= 0:
            raise t.error("loss_deadline_s", f"must be > 0, got {deadline!r}")
        join = t.number("join_timeout_s", DEFAULT_JOIN_TIMEOUT_S)
        if join <= 0:
            raise t.error("join_timeout_s", f"must be > 0, got {join!r}")
        links = t.string("links", "emulated", ("emulated", "network"))
        link_timeout = t.number("link_timeout_ms", 100.0)
        if link_timeout <= 0:
            raise t.error("link_timeout_ms", f"must be > 0, got {link_timeout!r}")
        t.finish()
        return RunSpec(dt, T, seed, integrator, on_loss, deadline, join, links, link_timeout)

    def law(self, c: _Table, f: _Table, dim: int, dt: float) -> LawParams:
        k1 = c.number("k1")
        k2 = c.number("k2")
        k3 = c.number("k3")
        eps1 = c.number("eps1", 2.0)
        eps2 = c.number("eps2", 2.0)
        for name, value in (("k3", k3), ("eps1", eps1), ("eps2", eps2)):
            if value < 0:
                raise c.error(name, f"must be >= 0, got {value!r}")
        ca = c.boolean("ca", True)
        cp = c.boolean("cp", True)
        chattering_free = c.boolean("chattering_free", True)
        deadband = c.number("k3_deadband", 0.0)
        if deadband < 0:
            raise c.error("k3_deadband", f"must be >= 0, got {deadband!r}")
        c.finish()

        radii = {name: f.number(name) for name in ("r", "r_out", "r_bar", "R_t", "R_in", "R_out")}
        if radii["r"] <= 0:
            raise f.error("r", f"must be > 0, got {radii['r']!r}")
        order = [
            ("r_out", radii["r_out"] > 2 * radii["r"], "must be greater than 2 * field.r"),
            ("r_bar", radii["r_bar"] > radii["r_out"], "must be greater than field.r_out"),
            ("R_in", radii["R_in"] > radii["R_t"], "must be greater than field.R_t"),
            ("R_out", radii["R_out"] > radii["R_in"], "must be greater than field.R_in"),
        ]
        for name, ok, message in order:
            if not ok:
                raise f.error(
                    name,
                    f"{message} (radii must satisfy 2r < r_out < r_bar and R_t < R_in < R_out; "
                    f"got r={radii['r']:g}, r_out={radii['r_out']:g}, r_bar={radii['r_bar']:g}, "
                    f"R_t={radii['R_t']:g}, R_in={radii['R_in']:g}, R_out={radii['R_out']:g})",
                )
        delta_ca = f.number("delta_ca")
        delta_conn = f.number("delta_conn")
        mu = f.number("mu", 0.1)
        for name, value in (("delta_ca", delta_ca), ("delta_conn", delta_conn), ("mu", mu)):
            if value <= 0:
                raise f.error(name, f"must be > 0, got {value!r}")
        f.finish()
        return LawParams(
            dim=dim,
            dt=dt,
            k1=k1,
            k2=k2,
            k3=k3,
            eps1=eps1,
            eps2=eps2,
            ca=ca,
            cp=cp,
            chattering_free=chattering_free,
            k3_deadband=deadband,
            delta_ca=delta_ca,
            delta_conn=delta_conn,
            mu=mu,
            **radii,
        )

    def followers(self, top: _Table, dim: int) -> tuple[FollowerSpec, ...]:
        items = top.raw("followers")
        if not isinstance(items, list) or not items:
            raise top.error("followers", "expected one or more [[followers]] tables")
        out = []
        for n, item in enumerate(items, start=1):
            t = _Table(item, f"followers.{n}", self.source)
            p = t.vector("p", dim)
            v = t.vector("v", dim, [0.0] * dim)
            tau = self.offset(t, "tau", dim)
            t.finish()
            out.append(FollowerSpec(id=n, p=p, v=v, tau=tau))
        return tuple(out)

    def offset(self, t: _Table, name: str, dim: int) -> Offset:
        value = t.raw(name)
        if isinstance(value, list):
            return Offset(const=_vector(value, dim, self.source, t.key(name)))
        sub = t.table(name)
        const = sub.vector("const", dim, [0.0] * dim)
        terms = self.sine_terms(sub, dim)
        sub.finish()
        return Offset(const=const, terms=terms)

    def sine_terms(self, t: _Table, dim: int) -> tuple[SineTerm, ...]:
        items = t.raw("terms", [])
        if not isinstance(items, list):
            raise t.error("terms", f"expected an array of tables, got {kind_of(items)}")
        out = []
        for n, item in enumerate(items, start=1):
            term = _Table(item, f"{t.key('terms')}.{n}", self.source)
            amp = term.vector("amp", dim)
            omega = term.number("omega")
            phase = term.number("phase", 0.0)
            term.finish()
            out.append(SineTerm(amp=amp, omega=omega, phase=phase))
        return tuple(out)

    def topology(self, t: _Table, n: int) -> Topology:
        raw_edges = t.raw("edges")
        if not isinstance(raw_edges, list):
            raise t.error("edges", f"expected an array of [i, j] pairs, got {kind_of(raw_edges)}")
        edges: list[tuple[int, int]] = []
        for k, pair in enumerate(raw_edges, start=1):
            key = f"{t.key('edges')}[{k}]"
            if (
                not isinstance(pair, list)
                or len(pair) != 2
                or any(isinstance(x, bool) or not isinstance(x, int) for x in pair)
            ):
                raise self.error(key, f"expected a pair of follower ids [i, j], got {pair!r}")
            a, b = pair
            for x in (a, b):
                if not 1 <= x <= n:
                    raise self.error(key, f"names follower {x}, but followers are 1..{n}")
            if a == b:
                raise self.error(key, f"a follower cannot be its own neighbour ({a})")
            edge = (min(a, b), max(a, b))
            if edge in edges:
                raise self.error(key, f"edge {edge[0]}-{edge[1]} is listed twice")
            edges.append(edge)
        raw_links = t.raw("leader_links")
        if not isinstance(raw_links, list) or not raw_links:
            raise t.error(
                "leader_links",
                "at least one follower must hear the leader (Assumption 1), e.g. [1]",
            )
        links: list[int] = []
        for x in raw_links:
            if isinstance(x, bool) or not isinstance(x, int) or not 1 <= x <= n:
                raise t.error("leader_links", f"names follower {x!r}, but followers are 1..{n}")
            if x in links:
                raise t.error("leader_links", f"follower {x} is listed twice")
            links.append(x)
        t.finish()
        cut_off = unreached(n, edges)
        if cut_off:
            raise t.error(
                "edges",
                "the follower graph is not connected (Assumption 1): followers "
                f"{', '.join(map(str, cut_off))} cannot be reached from follower 1",
            )
        return Topology(edges=tuple(sorted(edges)), leader_links=tuple(sorted(links)))

    def leader(self, t: _Table, dim: int) -> LeaderSpec:
        p = t.vector("p", dim)
        v = t.vector("v", dim, [0.0] * dim)
        spec = self.leader_input(t.table("input", required=False), dim)
        t.finish()
        return LeaderSpec(p=p, v=v, input=spec)

    def leader_input(self, t: _Table, dim: int) -> LeaderInput:
        kind = t.string("kind", "zero", ("zero", "sinusoid", "piecewise", "waypoints"))
        spec: LeaderInput
        if kind == "zero":
            spec = ZeroInput()
        elif kind == "sinusoid":
            spec = SinusoidInput(
                const=t.vector("const", dim, [0.0] * dim), terms=self.sine_terms(t, dim)
            )
        elif kind == "piecewise":
            times, values = self.timed_vectors(t, "segments", "u", dim)
            spec = PiecewiseInput(times=times, values=values)
        else:
            times, points = self.timed_vectors(t, "points", "p", dim)
            gains = {
                name: t.number(name, default)
                for name, default in (("kp", 1.0), ("kd", 2.0), ("u_max", 1.0))
            }
            for name, value in gains.items():
                if value <= 0:
                    raise t.error(name, f"must be > 0, got {value!r}")
            spec = WaypointInput(
                times=times, points=points, kp=gains["kp"], kd=gains["kd"], u_max=gains["u_max"]
            )
        t.finish()
        return spec

    def timed_vectors(
        self, t: _Table, name: str, vec: str, dim: int
    ) -> tuple[tuple[float, ...], tuple[Vector, ...]]:
        items = t.raw(name)
        if not isinstance(items, list) or not items:
            raise t.error(name, f"expected one or more {{ t = ..., {vec} = [...] }} tables")
        times: list[float] = []
        values: list[Vector] = []
        for n, item in enumerate(items, start=1):
            sub = _Table(item, f"{t.key(name)}.{n}", self.source)
            time = sub.number("t")
            if times and time <= times[-1]:
                raise sub.error("t", f"times must increase, got {time!r} after {times[-1]!r}")
            times.append(time)
            values.append(sub.vector(vec, dim))
            sub.finish()
        return tuple(times), tuple(values)
