"""Shared test helpers, kept minimal.

* ``formation``: a function running the ``formation`` CLI in a subprocess (the console script
  installed next to this interpreter, else ``python -m formation``), returning the
  CompletedProcess with text stdout/stderr; never raises on a non-zero exit code.
* ``formation_cmd``: that command as a list, for tests that start it themselves (Popen).
* ``example1_raw``: a fresh deep copy of the shipped ``paper-example-1.toml`` as a dict, for
  tests that build a scenario by editing it (``contract.scenario.scenario_from_dict``).
"""

from __future__ import annotations

import copy
import subprocess
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from formation.contract.scenario import SCENARIO_DIR

_SCRIPT = Path(sys.executable).with_name("formation")
FORMATION_CMD = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "formation.cli"]

_EXAMPLE1 = tomllib.loads((SCENARIO_DIR / "paper-example-1.toml").read_text(encoding="utf-8"))


def run_formation(
    *args: str, cwd: str | Path | None = None, timeout: float = 120.0
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*FORMATION_CMD, *map(str, args)],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


@pytest.fixture(scope="session")
def formation_cmd() -> list[str]:
    return list(FORMATION_CMD)


@pytest.fixture(scope="session")
def formation() -> Callable[..., subprocess.CompletedProcess[str]]:
    return run_formation


@pytest.fixture
def example1_raw() -> dict[str, Any]:
    return copy.deepcopy(_EXAMPLE1)
