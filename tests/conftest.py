"""Shared test helpers, kept minimal.

* ``formation``: a function running the ``formation`` CLI in a subprocess (the console script
  installed next to this interpreter, else ``python -m formation``), returning the
  CompletedProcess with text stdout/stderr; never raises on a non-zero exit code.
* ``formation_cmd``: that command as a list, for tests that start it themselves (Popen).
* ``example1_raw``: a fresh deep copy of the shipped ``paper-example-1.toml`` as a dict, for
  tests that build a scenario by editing it (``contract.scenario.scenario_from_dict``).

And the tiers (docs/testing.md, "Tiers"): every test carries exactly one of ``TIERS`` (a test
with none, or two, is a collection error naming it), and a ``fast`` test that starts a process
or opens a Zenoh session fails with :class:`TierViolation`.
"""

from __future__ import annotations

import _posixsubprocess
import contextlib
import copy
import os
import signal
import subprocess
import sys
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from formation.contract.scenario import SCENARIO_DIR
from tests.shared_runs import recorded_ex1  # noqa: F401 (a fixture: docs/testing.md)

# A test process that ignores SIGINT (a pytest-xdist worker does) hands SIG_IGN to every child it
# starts, and Python keeps an inherited SIG_IGN: the tests that Ctrl-C a run or a sweep would see
# it run on. The children get the default, as from a terminal.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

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


# --------------------------------------------------------------------------------------------
# Test tiers (docs/testing.md, "Tiers")
# --------------------------------------------------------------------------------------------

TIERS = ("fast", "processes", "slow", "multihost", "docs", "lint")


def tiers_of(item: pytest.Item) -> list[str]:
    return sorted({m.name for m in item.iter_markers()} & set(TIERS))


@pytest.hookimpl(wrapper=True)
def pytest_pycollect_makeitem(
    collector: pytest.Module | pytest.Class, name: str, obj: object
) -> Iterator[Any]:
    """Every test carries exactly one tier marker: a test function with none, or with two, is a
    collection error of its module naming it (whatever ``-m`` selects)."""
    made = yield
    items = made if isinstance(made, list) else [] if made is None else [made]
    wrong = [
        f"{item.nodeid}: {' and '.join(tiers_of(item)) or 'no tier marker'}"
        for item in items
        if isinstance(item, pytest.Function) and len(tiers_of(item)) != 1
    ]
    if wrong:
        raise collector.CollectError(
            f"every test carries exactly one tier marker of {', '.join(TIERS)} "
            '(docs/testing.md, "Tiers"):\n  ' + "\n  ".join(wrong)
        )
    return made


class TierViolation(Exception):
    """A test of the fast tier started a process or opened a Zenoh session."""


@contextlib.contextmanager
def in_process_only(nodeid: str) -> Iterator[None]:
    """While a ``fast`` test sets up, runs and tears down: starting a process (subprocess,
    multiprocessing, fork, posix_spawn, os.system) or opening a Zenoh session raises
    :class:`TierViolation`. A child would also import the code unmutated (mutation testing runs
    the fast tier)."""

    def refuse(what: str) -> Callable[..., Any]:
        def refused(*args: Any, **kwargs: Any) -> Any:
            raise TierViolation(
                f"{nodeid} is marked fast but {what}: mark it processes (docs/testing.md)"
            )

        return refused

    targets: list[tuple[Any, str, str]] = [
        (subprocess.Popen, "_execute_child", "starts a process"),
        (_posixsubprocess, "fork_exec", "starts a process"),
        (os, "fork", "forks"),
        (os, "forkpty", "forks"),
        (os, "posix_spawn", "starts a process"),
        (os, "posix_spawnp", "starts a process"),
        (os, "system", "starts a process"),
    ]
    import zenoh

    targets.append((zenoh, "open", "opens a Zenoh session"))
    saved = [(obj, name, getattr(obj, name)) for obj, name, _ in targets if hasattr(obj, name)]
    for obj, name, what in targets:
        if hasattr(obj, name):
            setattr(obj, name, refuse(what))
    try:
        yield
    finally:
        for obj, name, value in saved:
            setattr(obj, name, value)


def pytest_sessionstart(session: pytest.Session) -> None:
    """Matplotlib (the ``study`` extra) builds its font cache the first time it is imported on a
    machine, and runs ``fc-list`` to do it: a process, which the fast tier refuses. Built here,
    once, before any test (a machine's one-time set-up, not a test's work)."""
    with contextlib.suppress(ImportError):
        import matplotlib.font_manager  # noqa: F401


@pytest.hookimpl(wrapper=True)
def pytest_runtest_setup(item: pytest.Item) -> Iterator[None]:
    return (yield from _guarded(item))


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item) -> Iterator[None]:
    return (yield from _guarded(item))


@pytest.hookimpl(wrapper=True)
def pytest_runtest_teardown(item: pytest.Item) -> Iterator[None]:
    return (yield from _guarded(item))


def _guarded(item: pytest.Item) -> Iterator[None]:
    if item.get_closest_marker("fast") is None:
        return (yield)
    with in_process_only(item.nodeid):
        return (yield)


@pytest.fixture(autouse=True)
def _signals_as_they_were() -> Iterator[None]:
    """A test that installs a node's stop handlers in this process (``install_stop_signals``)
    leaves neither them nor a stop it recorded to the next test: a recorded stop makes every
    later ``open_session`` of this process raise ``StopRequested`` (seen in CI)."""
    from formation.transport import lifetime

    before = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    yield
    for sig, handler in before.items():
        if handler is not None and signal.getsignal(sig) is not handler:
            signal.signal(sig, handler)
    lifetime._requested.clear()
