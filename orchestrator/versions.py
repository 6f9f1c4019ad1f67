"""The orchestrator's side of the version check (docs/architecture.md, "Join").

Every process of a run asks the orchestrator for the scenario when it joins, and its query
carries its join request (``contract/version.py``: role, host, build). :class:`BuildCheck` answers
each query: the scenario when the process's sources hash is the orchestrator's, else an error
reply that says why (the process exits 3 with it), and it tells the run (``push``) so that the
run stops with exit code 3 and one line naming the process, its host and both builds. A query
without a join request comes from an older build: it is refused too. ``--allow-version-mismatch``
answers every query with the scenario and only warns.

It runs in Zenoh's callback thread: it only replies and pushes onto the orchestrator's queue.
"""

from __future__ import annotations

import platform
import threading
from collections.abc import Callable
from typing import Any

from formation.contract.messages.control import ProcessBuild
from formation.contract.version import BuildInfo, JoinRequest, build_info, decode_join_request

# The tags it pushes onto the orchestrator's queue (key: the process's name, payload: the line).
REFUSED = "version-refused"  # a build refused (key "" when the query named nobody: an older build)
ALLOWED = "version-allowed"  # a build that differs, let in by --allow-version-mismatch
REPORTED = "build"  # a build reported (any, equal or not)

ADVICE = "install the same sources on every host, or pass --allow-version-mismatch to formation run"


class BuildCheck:
    """Answers the scenario queries of a run and keeps every process's build.

    ``where(request)`` says where a process runs ("on lab2 (10.0.0.2)"), ``push(tag, key,
    payload)`` hands what happened to the run's queue."""

    def __init__(
        self,
        run_id: str,
        reply_key: str,
        scenario_payload: bytes,
        where: Callable[[JoinRequest], str],
        push: Callable[[str, str, bytes], None],
        allow_mismatch: bool = False,
    ) -> None:
        self.run_id = run_id
        self.reply_key = reply_key
        self.scenario_payload = scenario_payload
        self.where = where
        self.push = push
        self.allow_mismatch = allow_mismatch
        self.own = build_info()
        self._lock = threading.Lock()
        self.builds: dict[str, ProcessBuild] = {
            "orchestrator": ProcessBuild(self.own, platform.node(), "on this host")
        }

    def on_query(self, query: Any) -> None:
        """A scenario query (Zenoh's callback thread): reply, and tell the run."""
        payload = query.payload.to_bytes() if query.payload is not None else None
        request = decode_join_request(payload)
        if request is None:
            line = (
                f"a process of an older build asked to join run {self.run_id} (its scenario query "
                "carried no version); the orchestrator runs formation "
                f"{self.own.describe()}: {ADVICE}"
            )
            if self.allow_mismatch:
                query.reply(self.reply_key, self.scenario_payload)
                self.push(ALLOWED, "", line.encode())
            else:
                query.reply_err(line)
                self.push(REFUSED, "", line.encode())
            return
        name = self._record(request)
        if request.build.same_law(self.own):
            query.reply(self.reply_key, self.scenario_payload)
            self.push(REPORTED, name, b"")
            return
        line = mismatch_line(name, self.where(request), request.build, self.own)
        if self.allow_mismatch:
            query.reply(self.reply_key, self.scenario_payload)
            self.push(ALLOWED, name, line.encode())
        else:
            query.reply_err(f"refused by the orchestrator of run {self.run_id}: {line}")
            self.push(REFUSED, name, line.encode())
        self.push(REPORTED, name, b"")

    def _record(self, request: JoinRequest) -> str:
        """Keep the build under the process's name ('agent 3'; a restart's: 'agent 3 #2')."""
        with self._lock:
            name, n = request.name, 1
            while name in self.builds:
                n += 1
                name = f"{request.name} #{n}"
            self.builds[name] = ProcessBuild(
                request.build, request.host, self.where(request), request.pid
            )
            return name

    def snapshot(self) -> dict[str, ProcessBuild]:
        with self._lock:
            return dict(self.builds)


def mismatch_line(name: str, where: str, theirs: BuildInfo, own: BuildInfo) -> str:
    """One line: who, where, both builds, what to do."""
    return (
        f"{name} {where} runs formation {theirs.describe()}, the orchestrator formation "
        f"{own.describe()}: the sources differ; {ADVICE}"
    )
