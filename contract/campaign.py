"""Campaign files: a set of runs (scenarios x grid x seeds) in one TOML file, for
``formation sweep``.

The format, key by key, is in ``docs/experiments.md``. Like scenarios, every problem raises
:class:`contract.errors.CampaignError`, one line naming the file, the key and what is wrong
(exit code 2 from the CLI). This module only reads and checks the file and expands it into
jobs; running them is ``orchestrator.campaign``, their statistics ``analysis.sweep``.

>>> c = campaign_from_dict({"campaign": {"scenario": "faults-loss", "seeds": "0:2"},
...                         "grid": {"faults.1.p": [0.0, 0.2]}})
>>> for j in c.jobs()[:2]:
...     print(j.values, j.seed, j.overrides)
(('faults.1.p', 0.0),) 0 ('faults.1.p=0.0', 'run.seed=0')
(('faults.1.p', 0.0),) 1 ('faults.1.p=0.0', 'run.seed=1')
"""

from __future__ import annotations

import difflib
import itertools
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from formation.contract.errors import CampaignError, ScenarioError
from formation.contract.scenario import parse_override_value, resolve_scenario_path
from formation.contract.scenario.dump import fmt_value
from formation.contract.shipped import resolve_shipped, shipped_names

CAMPAIGN_DIR = Path(__file__).resolve().parent.parent / "campaigns"
MODES = ("simulate", "run")
ENGINES = ("auto", "scalar", "batch")
OPS = ("==", "!=", "<=", ">=", "<", ">")
# The grid keys that are not scenario keys: the fault axis (each value: a --fault spec, a list of
# them, or "" for none).
FAULT_AXIS = "fault"
# The fault axis's level without a fault, in every table (results.csv, parquet, sweep()): the
# campaign may write it "" or [] or "none"; the tables all say "none" (an empty CSV field would
# read back as NaN, and pandas' groupby drops NaN keys).
NO_FAULT = "none"
CAMPAIGN_KEYS = (
    "name",
    "description",
    "scenario",
    "mode",
    "seeds",
    "engine",
    "set",
    "faults",
    "metrics",
    "expect",
    "record",
    "hosts",
)
PLACEHOLDER = re.compile(r"\{([A-Za-z_][A-Za-z0-9_]*)\}")
_EXPECT = re.compile(
    r"^\s*(?P<metric>[^\s=!<>]+)\s*(?P<op>==|!=|<=|>=|<|>)\s*(?P<number>\S+)"
    r"(?:\s+where\s+(?P<where>.+?))?\s*$"
)
_CONDITION = re.compile(r"^\s*(?P<key>[^\s=!<>]+)\s*(?P<op>==|!=|<=|>=|<|>)\s*(?P<value>.+?)\s*$")


@dataclass(frozen=True)
class Axis:
    """One axis of the grid. ``kind``: "scenario" (campaign.scenario as a list), "set" (a
    scenario key, applied as ``--set KEY=VALUE``), "placeholder" (fills ``{KEY}`` in
    campaign.faults) or "fault" (the ``fault`` key: extra ``--fault`` specs)."""

    key: str
    kind: str
    values: tuple[Any, ...]

    @property
    def numeric(self) -> bool:
        """Every value a number (not a boolean): the axis can be an x axis."""
        return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in self.values)


@dataclass(frozen=True)
class Expectation:
    """``METRIC OP NUMBER [where KEY OP VALUE [and KEY OP VALUE ...]]``: checked on every row
    whose job ran (exit code 0) and whose values match every condition (== and != take any grid
    value, the other operators numbers)."""

    text: str
    metric: str
    op: str
    number: float
    where: tuple[tuple[str, str, Any], ...] = ()  # (key, op, value)

    def applies(self, values: Mapping[str, Any]) -> bool:
        for key, op, want in self.where:
            if key not in values:
                return False
            have = values[key]
            if op in ("==", "!="):
                if same_value(have, want) != (op == "=="):
                    return False
            elif not compare(have, op, want):
                return False
        return True

    def holds(self, value: Any) -> bool:
        """The metric's value satisfies the comparison (a missing or null value never does)."""
        return compare(value, self.op, self.number)


def compare(value: Any, op: str, number: float) -> bool:
    """``value OP number`` for a number value, a boolean as 0 / 1 (a string, null or NaN:
    False)."""
    if isinstance(value, bool):
        value = int(value)
    if not isinstance(value, (int, float)) or math.isnan(value):
        return False
    return {
        "==": value == number,
        "!=": value != number,
        "<": value < number,
        "<=": value <= number,
        ">": value > number,
        ">=": value >= number,
    }[op]


@dataclass(frozen=True)
class Job:
    """One run of a campaign. ``values`` are the grid point's (axis key, value) pairs in axis
    order; ``overrides`` the ``--set`` strings it applies (the campaign's ``set``, the set axes,
    then ``run.seed``), ``faults`` its ``--fault`` strings (placeholders filled)."""

    index: int
    scenario: str
    values: tuple[tuple[str, Any], ...]
    seed: int | None
    overrides: tuple[str, ...]
    faults: tuple[str, ...]

    def label(self) -> str:
        """``faults.1.p=0.2, seed=3``: how messages name the job."""
        parts = [f"{k}={fmt_label(v)}" for k, v in self.values]
        if self.seed is not None:
            parts.append(f"seed={self.seed}")
        return ", ".join(parts) or "the only job"


@dataclass(frozen=True)
class Campaign:
    """A validated campaign. ``scenarios`` maps each scenario as written to its file."""

    name: str
    description: str
    source: str
    scenarios: tuple[tuple[str, Path], ...]
    mode: str = "simulate"
    engine: str = "auto"
    seeds: tuple[int, ...] | None = None
    axes: tuple[Axis, ...] = ()
    overrides: tuple[str, ...] = ()
    faults: tuple[str, ...] = ()
    metrics: tuple[str, ...] = ()
    expect: tuple[Expectation, ...] = ()
    record: bool = False
    hosts: Path | None = None
    raw: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def grid_axes(self) -> tuple[Axis, ...]:
        """The axes the summary groups by (every axis; seeds are averaged over)."""
        return self.axes

    def scenario_path(self, scenario: str) -> Path:
        return dict(self.scenarios)[scenario]

    def points(self) -> list[tuple[tuple[str, Any], ...]]:
        """Every grid point, as (key, value) pairs in axis order; the last axis varies fastest."""
        keys = [a.key for a in self.axes]
        return [
            tuple(zip(keys, combo, strict=False))
            for combo in itertools.product(*(a.values for a in self.axes))
        ]

    def jobs(self) -> list[Job]:
        """Every job: each grid point times each seed (seeds vary fastest)."""
        kinds = {a.key: a.kind for a in self.axes}
        seeds: tuple[int | None, ...] = self.seeds if self.seeds is not None else (None,)
        out: list[Job] = []
        for point in self.points():
            values = dict(point)
            scenario = values.get("scenario", self.scenarios[0][0])
            sets = [f"{k}={fmt_value(v)}" for k, v in point if kinds[k] == "set"]
            faults = [fill_placeholders(f, values) for f in self.faults]
            for k, v in point:
                if kinds[k] == "fault":
                    faults += fault_specs(v)
            for seed in seeds:
                seed_set = [] if seed is None else [f"run.seed={seed}"]
                out.append(
                    Job(
                        index=len(out),
                        scenario=scenario,
                        values=point,
                        seed=seed,
                        overrides=(*self.overrides, *sets, *seed_set),
                        faults=tuple(faults),
                    )
                )
        return out


def same_value(a: Any, b: Any) -> bool:
    """Equal and of the same kind: true is not 1, 0 equals 0.0."""
    if isinstance(a, bool) or isinstance(b, bool):
        return isinstance(a, bool) and isinstance(b, bool) and a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return a == b
    return type(a) is type(b) and a == b


def fmt_label(value: Any) -> str:
    """A grid value as text: TOML literals for booleans, repr for numbers, strings bare."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + "; ".join(fmt_label(v) for v in value) + "]"
    return repr(value) if isinstance(value, float) else str(value)


def fill_placeholders(spec: str, values: Mapping[str, Any]) -> str:
    """``"loss link=all p={p}"`` with p = 0.2 -> ``"loss link=all p=0.2"``."""
    return PLACEHOLDER.sub(lambda m: fmt_label(values[m.group(1)]), spec)


def fault_specs(value: Any) -> list[str]:
    """The ``fault`` axis's value as a list of ``--fault`` specs ("none", "" or [] for none)."""
    items = value if isinstance(value, list) else [value]
    return [s for s in items if s.strip() and s.strip() != NO_FAULT]


def fault_level(value: Any) -> Any:
    """A fault axis's value as the tables hold it: "none" for no fault ("", [], "none")."""
    return NO_FAULT if not fault_specs(value) else value


def shipped_campaigns() -> list[str]:
    return shipped_names(CAMPAIGN_DIR)


def resolve_campaign_path(name_or_path: str | Path) -> Path:
    """A path as given, or the shipped campaign of that name."""
    return resolve_shipped(name_or_path, CAMPAIGN_DIR, "campaign", CampaignError)


def load_campaign(name_or_path: str | Path | Campaign) -> Campaign:
    """Read and validate a campaign: a path, a shipped name, or a Campaign (returned as is)."""
    if isinstance(name_or_path, Campaign):
        return name_or_path
    path = resolve_campaign_path(name_or_path)
    source = str(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise CampaignError(source, "(file)", f"cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(source, "(toml)", f"not valid TOML: {exc}") from None
    return campaign_from_dict(raw, source=source, base_dir=path.parent, default_name=path.stem)


def campaign_from_dict(
    raw: Mapping[str, Any],
    source: str = "<campaign>",
    base_dir: Path | None = None,
    default_name: str = "campaign",
) -> Campaign:
    """Validate a campaign given as the dict its TOML parses to. Relative scenario and hosts paths
    are looked up next to the campaign file (``base_dir``) first."""
    base_dir = Path(".") if base_dir is None else base_dir

    def err(key: str, message: str) -> CampaignError:
        return CampaignError(source, key, message)

    _known(raw, ("campaign", "grid"), "", err)
    table = raw.get("campaign")
    if not isinstance(table, Mapping):
        raise err("campaign", 'missing [campaign] table (it needs at least scenario = "NAME")')
    _known(table, CAMPAIGN_KEYS, "campaign.", err)
    grid = raw.get("grid", {})
    if not isinstance(grid, Mapping):
        raise err("grid", "expected a table of KEY = [values]")

    name = _string(table.get("name", default_name), "campaign.name", err)
    description = _string(table.get("description", ""), "campaign.description", err)
    scenarios = _scenarios(table.get("scenario"), base_dir, err)
    mode = table.get("mode", "simulate")
    if mode not in MODES:
        raise err("campaign.mode", f'expected "simulate" or "run", got {mode!r}')
    engine = table.get("engine", "auto")
    if engine not in ENGINES:
        raise err("campaign.engine", f"expected one of {', '.join(ENGINES)}, got {engine!r}")
    if "engine" in table and mode != "simulate":
        raise err("campaign.engine", 'only for mode = "simulate" (a run is distributed)')
    record = table.get("record", False)
    if not isinstance(record, bool):
        raise err("campaign.record", f"expected true or false, got {record!r}")
    if record and mode != "run":
        raise err("campaign.record", 'only for mode = "run" (simulate mode records nothing)')
    hosts = None
    if "hosts" in table:
        if mode != "run":
            raise err("campaign.hosts", 'only for mode = "run"')
        text = _string(table["hosts"], "campaign.hosts", err)
        hosts = base_dir / text if (base_dir / text).is_file() else Path(text)
        if not hosts.is_file():
            raise err("campaign.hosts", f"no such file: {text}")
    seeds = _seeds(table.get("seeds"), err)
    overrides = tuple(_strings(table.get("set", []), "campaign.set", err))
    for i, item in enumerate(overrides, start=1):
        if "=" not in item:
            raise err(f"campaign.set[{i}]", f'expected "KEY=VALUE", got {item!r}')
    faults = tuple(_strings(table.get("faults", []), "campaign.faults", err))
    placeholders = {m.group(1) for f in faults for m in PLACEHOLDER.finditer(f)}

    axes = []
    if len(scenarios) > 1:
        axes.append(Axis("scenario", "scenario", tuple(s for s, _ in scenarios)))
    for key, values in grid.items():
        where = f"grid.{key}" if "." not in key else f'grid."{key}"'
        if key in ("scenario", "seed", "seeds"):
            hint = "campaign.scenario (a list)" if key == "scenario" else "campaign.seeds"
            raise err(where, f"not a grid key: give it as {hint}")
        if not isinstance(values, list) or not values:
            raise err(where, f"expected a non-empty array of values, got {values!r}")
        kind = "fault" if key == FAULT_AXIS else "placeholder" if key in placeholders else "set"
        for i, v in enumerate(values, start=1):
            _check_grid_value(v, kind, f"{where}[{i}]", err)
        if kind == "fault":
            values = [fault_level(v) for v in values]
        for i, v in enumerate(values, start=1):
            if any(same_value(v, w) for w in values[: i - 1]):
                raise err(f"{where}[{i}]", f"{fmt_label(v)} is listed twice")
        axes.append(Axis(key, kind, tuple(values)))
    missing = sorted(placeholders - {a.key for a in axes if a.kind == "placeholder"})
    if missing:
        raise err(
            "campaign.faults",
            f"placeholder {{{missing[0]}}} has no values: add [grid] {missing[0]} = [...]",
        )

    metrics = tuple(_strings(table.get("metrics", []), "campaign.metrics", err))
    axis_values = {a.key: a.values for a in axes}
    if seeds is not None:
        axis_values["seed"] = seeds
    expect = tuple(
        parse_expectation(text, f"campaign.expect[{i}]", axis_values, err)
        for i, text in enumerate(_strings(table.get("expect", []), "campaign.expect", err), start=1)
    )
    return Campaign(
        name=name,
        description=description,
        source=source,
        scenarios=tuple(scenarios),
        mode=mode,
        engine=engine,
        seeds=seeds,
        axes=tuple(axes),
        overrides=overrides,
        faults=faults,
        metrics=metrics,
        expect=expect,
        record=record,
        hosts=hosts,
        raw=dict(raw),
    )


def parse_expectation(
    text: str, where_key: str, axis_values: Mapping[str, tuple[Any, ...]], err: Any
) -> Expectation:
    """``collision_ticks == 0 where control.ca == true and run.dt <= 0.01`` (the metric is checked
    against the result row later, when the columns are known)."""
    m = _EXPECT.match(text)
    if not m:
        raise err(
            where_key,
            f'{text!r}: expected "METRIC OP NUMBER [where KEY == VALUE]", OP one of '
            f'{" ".join(OPS)}, e.g. "collision_ticks == 0 where control.ca == true"',
        )
    number = parse_override_value(m.group("number"))
    if (
        isinstance(number, bool)
        or not isinstance(number, (int, float))
        or not math.isfinite(number)
    ):
        raise err(where_key, f"{text!r}: {m.group('number')!r} is not a finite number")
    where: list[tuple[str, str, Any]] = []
    if m.group("where"):
        for part in re.split(r"\s+and\s+", m.group("where")):
            c = _CONDITION.match(part)
            if not c:
                raise err(
                    where_key,
                    f'{text!r}: expected "where KEY OP VALUE [and KEY OP VALUE]", got {part!r}',
                )
            key, op, value = c.group("key"), c.group("op"), parse_override_value(c.group("value"))
            if key == FAULT_AXIS and value in ("", '""', "''", []):
                value = NO_FAULT
            if key not in axis_values:
                keys = ", ".join(axis_values) or "none"
                raise err(
                    where_key, f"{text!r}: {key} is not a key of the grid (grid keys: {keys})"
                )
            levels = axis_values[key]
            if op in ("==", "!=") and not any(same_value(value, v) for v in levels):
                listed = ", ".join(fmt_label(v) for v in levels)
                raise err(
                    where_key, f"{text!r}: {fmt_label(value)} is not a value of {key} ({listed})"
                )
            if op not in ("==", "!=") and not (
                isinstance(value, (int, float))
                and not isinstance(value, bool)
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in levels)
            ):
                raise err(
                    where_key,
                    f"{text!r}: {op} compares numbers; {key} or {fmt_label(value)} is not one",
                )
            where.append((key, op, value))
    return Expectation(
        text=text.strip(),
        metric=m.group("metric"),
        op=m.group("op"),
        number=number,
        where=tuple(where),
    )


def _known(table: Mapping[str, Any], known: tuple[str, ...], prefix: str, err: Any) -> None:
    for key in table:
        if key not in known:
            close = difflib.get_close_matches(key, known, n=1)
            hint = (
                f" (did you mean {prefix}{close[0]}?)" if close else f" (known: {', '.join(known)})"
            )
            raise err(f"{prefix}{key}", f"unknown key{hint}")


def _string(value: Any, key: str, err: Any) -> str:
    if not isinstance(value, str):
        raise err(key, f"expected a string, got {value!r}")
    return value


def _strings(value: Any, key: str, err: Any) -> list[str]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise err(key, f"expected a string or an array of strings, got {value!r}")
    return value


def _scenarios(value: Any, base_dir: Path, err: Any) -> list[tuple[str, Path]]:
    if value is None:
        raise err(
            "campaign.scenario",
            "missing key: a shipped scenario's name or a path (or an array of them)",
        )
    items = [value] if isinstance(value, str) else value
    if not isinstance(items, list) or not items or not all(isinstance(v, str) for v in items):
        raise err(
            "campaign.scenario",
            f"expected a scenario name or path, or an array of them, got {value!r}",
        )
    out: list[tuple[str, Path]] = []
    for i, item in enumerate(items, start=1):
        key = "campaign.scenario" if isinstance(value, str) else f"campaign.scenario[{i}]"
        if item in (s for s, _ in out):
            raise err(key, f"{item!r} is listed twice")
        near = base_dir / item
        try:
            path = (
                near if near.suffix == ".toml" and near.is_file() else resolve_scenario_path(item)
            )
        except ScenarioError as exc:
            raise err(key, exc.message) from None
        out.append((item, path))
    return out


def _seeds(value: Any, err: Any) -> tuple[int, ...] | None:
    """``[0, 1, 2]``, ``"0:20"`` (Python's range: 0 to 19), ``"0:20:2"``, or one integer."""
    if value is None:
        return None
    key = "campaign.seeds"
    if isinstance(value, int) and not isinstance(value, bool):
        value = [value]
    if isinstance(value, str):
        parts = value.split(":")
        if not 2 <= len(parts) <= 3 or not all(p.strip().isdigit() for p in parts):
            raise err(
                key,
                f'expected "START:STOP" (Python\'s range, e.g. "0:20" is 0 to 19) or a list, '
                f"got {value!r}",
            )
        numbers = [int(p) for p in parts]
        if len(numbers) == 3 and numbers[2] == 0:
            raise err(key, f"{value!r}: the step must be > 0")
        seeds = list(range(*numbers))
        if not seeds:
            raise err(key, f"{value!r} is empty (STOP must exceed START)")
        return tuple(seeds)
    if (
        not isinstance(value, list)
        or not value
        or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in value)
    ):
        raise err(key, f'expected a non-empty list of integers >= 0 or "START:STOP", got {value!r}')
    if len(set(value)) != len(value):
        raise err(key, f"a seed is listed twice in {value!r}")
    return tuple(value)


def _check_grid_value(value: Any, kind: str, key: str, err: Any) -> None:
    if kind == "fault":
        if isinstance(value, str) or (
            isinstance(value, list) and all(isinstance(v, str) for v in value)
        ):
            return
        raise err(key, f'expected a --fault spec, a list of them or "" (none), got {value!r}')
    if isinstance(value, float) and not math.isfinite(value):
        raise err(key, f"must be a finite number, got {value!r}")
    if kind == "placeholder" and not isinstance(value, (bool, int, float, str)):
        raise err(key, f"a placeholder takes numbers, booleans or strings, got {value!r}")
    if isinstance(value, (dict, list)) and kind == "set":
        try:
            fmt_value(value)
        except (TypeError, ValueError) as exc:
            raise err(key, f"cannot be written as a value: {exc}") from None
