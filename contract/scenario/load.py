"""Reading a scenario: a shipped name or a file, ``extends``, ``--set`` overrides and ``--fault``
flags, then validation (``contract.scenario.validate``).

The file format, key by key, is documented in ``docs/scenarios.md``. Every problem raises
:class:`contract.errors.ScenarioError` naming the file, the dotted key and what is wrong;
nothing else escapes :func:`load_scenario` for a bad file.
"""

from __future__ import annotations

import copy
import dataclasses
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from formation.contract.errors import ScenarioError
from formation.contract.faults import parse_fault_flag, validate_faults
from formation.contract.scenario.types import Scenario
from formation.contract.scenario.validate import kind_of, validate
from formation.contract.shipped import resolve_shipped, shipped_names

SCENARIO_DIR = Path(__file__).resolve().parent.parent.parent / "scenarios"
DEFAULT_SCENARIO = "paper-example-1"


def shipped_scenarios() -> list[str]:
    """Names of the scenarios shipped with the package."""
    return shipped_names(SCENARIO_DIR)


def resolve_scenario_path(name_or_path: str | Path | None) -> Path:
    """A path as given, or the shipped scenario of that name; None means the default."""
    return resolve_shipped(
        DEFAULT_SCENARIO if name_or_path is None else name_or_path,
        SCENARIO_DIR,
        "scenario",
        ScenarioError,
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
            name_or_path.raw,
            source=name_or_path.source,
            overrides=overrides,
            faults=faults,
            applied=name_or_path.overrides,
        )
    raw, source = read_scenario(name_or_path)
    return scenario_from_dict(raw, source=source, overrides=overrides, faults=faults)


def read_scenario(name_or_path: str | Path | None = None) -> tuple[dict[str, Any], str]:
    """The dict a scenario file parses to, ``extends`` resolved and ``name`` set, before any
    override or validation; and its source (the file's path). ``load_scenario`` is this, then
    ``scenario_from_dict``; a campaign reads each scenario once and applies each job's
    overrides to it."""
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
    return raw, source


def _resolve_extends(
    raw: dict[str, Any], path: Path, source: str, seen: tuple[Path, ...]
) -> dict[str, Any]:
    """``extends = "paper-example-1"`` (a shipped name, or a path relative to this file): start
    from that scenario's tables and apply this file's on top (tables merge key by key; arrays,
    such as ``[[followers]]`` or ``[[faults]]``, replace the base's)."""
    base_name = raw.pop("extends", None)
    if base_name is None:
        return raw
    if not isinstance(base_name, str):
        raise ScenarioError(
            source, "extends", f"expected a scenario name or path, got {kind_of(base_name)}"
        )
    candidate = path.parent / base_name
    base_path = (
        candidate
        if candidate.suffix == ".toml" and candidate.exists()
        else resolve_scenario_path(base_name)
    )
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
    applied: Sequence[str] = (),
) -> Scenario:
    """Validate a scenario given as the dict a TOML file parses to. ``applied``: the overrides
    ``raw`` already holds (a Scenario's own, or a log's); the result's ``overrides`` are those
    and then ``overrides``."""
    data = copy.deepcopy(dict(raw))
    for item in overrides:
        apply_override(data, item, source)
    if faults:
        base = validate(copy.deepcopy(data), source)
        listed = data.setdefault("faults", [])
        if not isinstance(listed, list):
            raise ScenarioError(source, "faults", "expected an array of [[faults]] tables")
        for text in faults:
            table = parse_fault_flag(text)
            # Validate the flag on its own first, so its error names the flag.
            validate_faults(
                [dict(table)],
                base.n,
                base.topology.edges,
                f"--fault {text!r}",
                "",
                leader_links=base.topology.leader_links,
            )
            listed.append(table)
    scenario = validate(data, source)
    return dataclasses.replace(scenario, overrides=(*applied, *overrides))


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
