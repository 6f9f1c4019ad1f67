"""Scenario files: TOML read with tomllib into validated, frozen dataclasses.

The file format, key by key, is documented in ``docs/scenarios.md``. The package, by job:

* ``types``: the frozen dataclasses (``Scenario``, ``LawParams``, ``Offset``, ...);
* ``load``: a shipped name or a file, ``extends``, ``--set`` overrides, ``--fault`` flags;
* ``validate``: the checks, each raising :class:`contract.errors.ScenarioError` naming the
  file, the dotted key and what is wrong.

Everything public is re-exported here: ``from contract.scenario import Scenario, load_scenario``.
"""

from formation.contract.scenario.load import (
    DEFAULT_SCENARIO,
    SCENARIO_DIR,
    apply_override,
    load_scenario,
    parse_override_value,
    read_scenario,
    resolve_scenario_path,
    scenario_from_dict,
    shipped_scenarios,
)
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
from formation.contract.scenario.validate import DEFAULT_JOIN_TIMEOUT_S, validate

__all__ = [
    "DEFAULT_JOIN_TIMEOUT_S",
    "DEFAULT_SCENARIO",
    "SCENARIO_DIR",
    "FollowerSpec",
    "LawParams",
    "LeaderInput",
    "LeaderSpec",
    "Offset",
    "PiecewiseInput",
    "MetricsSpec",
    "RecordSpec",
    "RunSpec",
    "Scenario",
    "SineTerm",
    "SinusoidInput",
    "Topology",
    "Vector",
    "WaypointInput",
    "ZeroInput",
    "apply_override",
    "load_scenario",
    "parse_override_value",
    "read_scenario",
    "resolve_scenario_path",
    "scenario_from_dict",
    "shipped_scenarios",
    "validate",
]
