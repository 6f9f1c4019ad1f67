"""Scenario files: TOML read with tomllib into validated, frozen dataclasses.

The file format, key by key, is documented in ``docs/scenarios.md``. Every check here raises
:class:`ScenarioError` naming the file, the dotted key and what is wrong; nothing else escapes
:func:`load_scenario` for a bad file.

Follower ids are 1-based, in the order of the ``[[followers]]`` tables.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from contract.errors import ScenarioError
from contract.faults import Fault, parse_fault_flag, restarts_need_kills, validate_faults
from contract.hosts import Placement, load_placement

Vector = tuple[float, ...]

_MISSING = object()


# --------------------------------------------------------------------------------------------
# The dataclasses
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SineTerm:
    """One term ``amp * sin(omega * t + phase)`` of a sum of sinusoids (amp is a vector)."""

    amp: Vector
    omega: float
    phase: float = 0.0


@dataclass(frozen=True)
class Offset:
    """A formation offset tau_p(t) = const + sum_k amp_k sin(omega_k t + phase_k).

    tau_v(t) is its exact time derivative and d(tau_v)/dt(t) its second derivative, so the
    offsets are consistent by construction (PAPER-NOTES: tau_v = d(tau_p)/dt).
    """

    const: Vector
    terms: tuple[SineTerm, ...] = ()

    def at(self, t: float) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """Return (tau_p, tau_v, dtau_v) at time t, each a tuple of m floats.

        Plain float operations, in the order the fast reference repeats on arrays:
        tau_p = const + amp s, tau_v = 0 + (amp omega) c, dtau_v = 0 - (amp omega^2) s, term by term.
        """
        tau_p = [float(x) for x in self.const]
        tau_v = [0.0] * len(tau_p)
        dtau_v = [0.0] * len(tau_p)
        for term in self.terms:
            arg = term.omega * t + term.phase
            s = math.sin(arg)
            c = math.cos(arg)
            w = term.omega
            w2 = w * w
            tau_p = [a + x * s for a, x in zip(tau_p, term.amp)]
            tau_v = [a + (x * w) * c for a, x in zip(tau_v, term.amp)]
            dtau_v = [a - (x * w2) * s for a, x in zip(dtau_v, term.amp)]
        return tuple(tau_p), tuple(tau_v), tuple(dtau_v)

    @property
    def is_constant(self) -> bool:
        return not self.terms


@dataclass(frozen=True)
class FollowerSpec:
    """One follower: 1-based id, initial state and formation offset."""

    id: int
    p: Vector
    v: Vector
    tau: Offset


@dataclass(frozen=True)
class ZeroInput:
    """u0(t) = 0: the autonomous leader."""

    kind: str = "zero"


@dataclass(frozen=True)
class SinusoidInput:
    """u0(t) = const + sum_k amp_k sin(omega_k t + phase_k) (Example 2 of the paper)."""

    const: Vector
    terms: tuple[SineTerm, ...] = ()
    kind: str = "sinusoid"


@dataclass(frozen=True)
class PiecewiseInput:
    """u0(t) = u_k for t_k <= t < t_{k+1}; zero before the first segment."""

    times: tuple[float, ...]
    values: tuple[Vector, ...]
    kind: str = "piecewise"


@dataclass(frozen=True)
class WaypointInput:
    """The leader tracks a piecewise-linear path through timed waypoints.

    With (p_ref, v_ref) the path's position and velocity at t (held at the last point after the
    last time), u0 = sat(kp (p_ref - p0) + kd (v_ref - v0), u_max): bounded by u_max, as
    Assumption 2 asks.
    """

    times: tuple[float, ...]
    points: tuple[Vector, ...]
    kp: float = 1.0
    kd: float = 2.0
    u_max: float = 1.0
    kind: str = "waypoints"


LeaderInput = ZeroInput | SinusoidInput | PiecewiseInput | WaypointInput


@dataclass(frozen=True)
class LeaderSpec:
    p: Vector
    v: Vector
    input: LeaderInput


@dataclass(frozen=True)
class Topology:
    """Undirected follower graph (1-based ids, each edge once as (low, high)) and b_i."""

    edges: tuple[tuple[int, int], ...]
    leader_links: tuple[int, ...]

    def neighbours(self, i: int) -> tuple[int, ...]:
        """Graph neighbours of follower i, sorted by id (the order every sum uses)."""
        out = [b for a, b in self.edges if a == i] + [a for a, b in self.edges if b == i]
        return tuple(sorted(out))


@dataclass(frozen=True)
class LawParams:
    """Everything one follower's law needs besides its inputs (gains, radii, switches, dt)."""

    dim: int
    dt: float
    k1: float
    k2: float
    k3: float
    eps1: float
    eps2: float
    ca: bool
    cp: bool
    chattering_free: bool
    k3_deadband: float
    r: float
    r_out: float
    r_bar: float
    R_t: float
    R_in: float
    R_out: float
    delta_ca: float
    delta_conn: float
    mu: float


@dataclass(frozen=True)
class RunSpec:
    dt: float
    T: float
    seed: int
    integrator: str
    on_agent_loss: str
    loss_deadline_s: float
    join_timeout_s: float

    @property
    def ticks(self) -> int:
        """K, the number of ticks: states exist at ticks 0..K."""
        return int(round(self.T / self.dt))


@dataclass(frozen=True)
class Scenario:
    """A whole, validated scenario. ``raw`` is the TOML table it came from (overrides applied)."""

    name: str
    description: str
    dim: int
    run: RunSpec
    law: LawParams
    topology: Topology
    leader: LeaderSpec
    followers: tuple[FollowerSpec, ...]
    faults: tuple[Fault, ...] = ()
    placement: Placement = field(default_factory=Placement, compare=False)
    source: str = "<scenario>"
    raw: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def n(self) -> int:
        return len(self.followers)

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(f.id for f in self.followers)


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"
DEFAULT_SCENARIO = "paper-example-1"


def shipped_scenarios() -> list[str]:
    """Names of the scenarios shipped with the package."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def resolve_scenario_path(name_or_path: str | Path | None) -> Path:
    """A path as given, or the shipped scenario of that name; None means the default."""
    if name_or_path is None:
        name_or_path = DEFAULT_SCENARIO
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists() or "/" in str(name_or_path):
        if not path.exists():
            raise ScenarioError(str(path), "(file)", "no such file")
        return path
    shipped = SCENARIO_DIR / f"{name_or_path}.toml"
    if shipped.exists():
        return shipped
    close = difflib.get_close_matches(str(name_or_path), shipped_scenarios(), n=1)
    hint = f" (did you mean {close[0]}?)" if close else ""
    raise ScenarioError(
        str(name_or_path),
        "(scenario)",
        f"neither a file nor a shipped scenario{hint}; shipped: {', '.join(shipped_scenarios())}",
    )


def load_scenario(
    name_or_path: str | Path | Scenario | None = None,
    overrides: Sequence[str] = (),
    faults: Sequence[str] = (),
) -> Scenario:
    """Read, override and validate a scenario: a path, a shipped name, or a Scenario object.

    ``overrides`` are ``dotted.key=value`` strings (the CLI's ``--set``); values are TOML
    literals (``false``, ``0.005``, ``[1, 2]``) or, failing that, bare strings. ``faults`` are
    ``--fault`` strings, appended to the scenario's ``[[faults]]``.
    """
    if isinstance(name_or_path, Scenario):
        if not overrides and not faults:
            return name_or_path
        return scenario_from_dict(
            name_or_path.raw, source=name_or_path.source, overrides=overrides, faults=faults
        )
    path = resolve_scenario_path(name_or_path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(source, "(file)", f"cannot read: {exc}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(source, "(toml)", f"not valid TOML: {exc}") from None
    raw = _resolve_extends(raw, path, source, seen=(path.resolve(),))
    raw.setdefault("name", path.stem)
    return scenario_from_dict(raw, source=source, overrides=overrides, faults=faults)


def _resolve_extends(raw: dict[str, Any], path: Path, source: str, seen: tuple[Path, ...]) -> dict[str, Any]:
    """``extends = "paper-example-1"`` (a shipped name, or a path relative to this file): start
    from that scenario's tables and apply this file's on top (tables merge key by key; arrays,
    such as ``[[followers]]`` or ``[[faults]]``, replace the base's)."""
    base_name = raw.pop("extends", None)
    if base_name is None:
        return raw
    if not isinstance(base_name, str):
        raise ScenarioError(source, "extends", f"expected a scenario name or path, got {_kind(base_name)}")
    candidate = path.parent / base_name
    base_path = candidate if candidate.suffix == ".toml" and candidate.exists() else resolve_scenario_path(base_name)
    if base_path.resolve() in seen:
        raise ScenarioError(source, "extends", f"{base_name!r} extends itself (a cycle)")
    try:
        base_raw = tomllib.loads(base_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ScenarioError(source, "extends", f"cannot read {base_path}: {exc}") from None
    base_raw = _resolve_extends(base_raw, base_path, str(base_path), seen + (base_path.resolve(),))
    base_raw.pop("name", None)
    base_raw.pop("description", None)
    return _merge(base_raw, raw)


def _merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def scenario_from_dict(
    raw: Mapping[str, Any],
    source: str = "<scenario>",
    overrides: Sequence[str] = (),
    faults: Sequence[str] = (),
) -> Scenario:
    """Validate a scenario given as the dict a TOML file parses to."""
    data = copy.deepcopy(dict(raw))
    for item in overrides:
        apply_override(data, item, source)
    if faults:
        base = _Validator(source).scenario(copy.deepcopy(data))
        listed = data.setdefault("faults", [])
        if not isinstance(listed, list):
            raise ScenarioError(source, "faults", "expected an array of [[faults]] tables")
        for text in faults:
            table = parse_fault_flag(text)
            # Validate the flag on its own first, so its error names the flag.
            validate_faults([dict(table)], base.n, base.topology.edges, f"--fault {text!r}", "")
            listed.append(table)
    return _Validator(source).scenario(data)


def parse_override_value(text: str) -> Any:
    """A TOML literal if it parses as one, else the bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_override(data: dict[str, Any], item: str, source: str) -> None:
    """Apply one ``dotted.key=value`` to the raw scenario dict, in place.

    A numeric path part indexes a list 1-based (``followers.2.p=[0, 1]``).
    """
    key, sep, value_text = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ScenarioError(source, f"--set {item}", "expected KEY=VALUE, e.g. control.ca=false")
    parts = key.split(".")
    node: Any = data
    for depth, part in enumerate(parts[:-1]):
        here = ".".join(parts[: depth + 1])
        if isinstance(node, list):
            node = _list_item(node, part, source, here)
        elif isinstance(node, dict):
            if part not in node:
                node[part] = {}
            node = node[part]
        else:
            owner = ".".join(parts[:depth])
            raise ScenarioError(source, f"--set {key}", f"{owner} is a value, not a table")
    last = parts[-1]
    value = parse_override_value(value_text.strip())
    if isinstance(node, list):
        index = _list_index(node, last, source, key)
        node[index] = value
    elif isinstance(node, dict):
        node[last] = value
    else:
        owner = ".".join(parts[:-1])
        raise ScenarioError(source, f"--set {key}", f"{owner} is a value, not a table")


def _list_index(node: list[Any], part: str, source: str, where: str) -> int:
    if not part.isdigit() or not 1 <= int(part) <= len(node):
        raise ScenarioError(
            source, f"--set {where}", f"index {part!r} out of range 1..{len(node)} (1-based)"
        )
    return int(part) - 1


def _list_item(node: list[Any], part: str, source: str, where: str) -> Any:
    return node[_list_index(node, part, source, where)]


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------

_INTEGRATORS = ("euler", "exact")
DEFAULT_JOIN_TIMEOUT_S = 10.0
_LOSS_POLICIES = ("abort", "continue")


class _Table:
    """A TOML table being read: remembers which keys were used, so unknown ones are reported."""

    def __init__(self, data: Any, path: str, source: str) -> None:
        if not isinstance(data, dict):
            raise ScenarioError(source, path or "(top)", f"expected a table, got {_kind(data)}")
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
            raise self.error(name, f"expected a table, got {_kind(value)}")
        return _Table(value, self.key(name), self.source)

    def number(self, name: str, default: Any = _MISSING) -> float:
        value = self.raw(name, default)
        return _number(value, self.source, self.key(name))

    def integer(self, name: str, default: Any = _MISSING) -> int:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, f"expected an integer, got {_kind(value)}")
        return value

    def boolean(self, name: str, default: Any = _MISSING) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.error(name, f"expected true or false, got {_kind(value)}")
        return value

    def string(self, name: str, default: Any = _MISSING, choices: Iterable[str] = ()) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str):
            raise self.error(name, f"expected a string, got {_kind(value)}")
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


def _kind(value: Any) -> str:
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
        raise ScenarioError(source, key, f"expected a number, got {_kind(value)}")
    out = float(value)
    if not math.isfinite(out):
        raise ScenarioError(source, key, f"must be a finite number, got {value!r}")
    return out


def _vector(value: Any, dim: int, source: str, key: str) -> Vector:
    if not isinstance(value, list):
        raise ScenarioError(source, key, f"expected a vector of {dim} numbers, got {_kind(value)}")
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
            run = dataclasses.replace(run, join_timeout_s=max(DEFAULT_JOIN_TIMEOUT_S, 0.3 * len(followers)))
        topology = self.topology(top.table("topology"), len(followers))
        leader = self.leader(top.table("leader"), dim)
        faults = validate_faults(top.raw("faults", []), len(followers), topology.edges, self.source)
        restarts_need_kills(faults, run.dt, self.source)
        placement = load_placement(top.raw("hosts", None), len(followers), self.source)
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
            placement=placement,
            source=self.source,
            raw=data,
        )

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
        t.finish()
        return RunSpec(dt, T, seed, integrator, on_loss, deadline, join)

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
            raise t.error("terms", f"expected an array of tables, got {_kind(items)}")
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
            raise t.error("edges", f"expected an array of [i, j] pairs, got {_kind(raw_edges)}")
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
        unreached = _unreached(n, edges)
        if unreached:
            raise t.error(
                "edges",
                "the follower graph is not connected (Assumption 1): followers "
                f"{', '.join(map(str, unreached))} cannot be reached from follower 1",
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
            gains = {name: t.number(name, default) for name, default in
                     (("kp", 1.0), ("kd", 2.0), ("u_max", 1.0))}
            for name, value in gains.items():
                if value <= 0:
                    raise t.error(name, f"must be > 0, got {value!r}")
            spec = WaypointInput(times=times, points=points, **gains)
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


def _unreached(n: int, edges: Sequence[tuple[int, int]]) -> list[int]:
    adjacency: dict[int, set[int]] = {i: set() for i in range(1, n + 1)}
    for a, b in edges:
        adjacency[a].add(b)
        adjacency[b].add(a)
    seen = {1}
    stack = [1]
    while stack:
        for j in adjacency[stack.pop()]:
            if j not in seen:
                seen.add(j)
                stack.append(j)
    return [i for i in range(1, n + 1) if i not in seen]
