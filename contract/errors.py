"""Errors that are the user's to fix: each names where the problem is and what it is."""

from __future__ import annotations

from typing import Any


class UserError(Exception):
    """A mistake in the user's input (a file, a flag): printed as one line, exit code 2."""

    exit_code = 2


class ScenarioError(UserError):
    """A scenario file (or an override of it) that does not validate.

    ``str(err)`` is one line: ``<source>: <key>: <what is wrong>``.
    """

    def __init__(self, source: str, key: str, message: str) -> None:
        self.source = source
        self.key = key
        self.message = message
        super().__init__(f"{source}: {key}: {message}")


class RunFailed(Exception):
    """The run did not complete; ``exit_code`` is what ``formation run`` exits with. ``info``
    holds what is known of the run when it failed (the orchestrator fills it on the way out:
    ticks done, the processes and their exits, the world's result when it wrote one), for the
    failure's row (docs/results.md), and ``row_values`` the row's values made of it."""

    def __init__(self, message: str, exit_code: int) -> None:
        self.exit_code = exit_code
        self.info: dict[str, Any] = {}
        self.row_values: dict[str, Any] | None = None  # the row's values (orchestrator.api.run)
        super().__init__(message)


class CampaignError(UserError):
    """A campaign file that does not validate (``formation sweep``, docs/experiments.md).

    ``str(err)`` is one line: ``<source>: <key>: <what is wrong>``, as for scenarios.
    """

    def __init__(self, source: str, key: str, message: str) -> None:
        self.source = source
        self.key = key
        self.message = message
        super().__init__(f"{source}: {key}: {message}")
