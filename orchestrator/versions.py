"""The orchestrator's side of the version and platform checks (docs/architecture.md, "Join").

Every process of a run asks the orchestrator for the scenario when it joins, and its query
carries its join request (``contract/version.py``: role, host, build, wire version, platform).
:class:`BuildCheck` answers each query: the scenario when the process's sources hash and its
platform (``contract/fingerprint.py``) are the orchestrator's, else an error reply that says why
(the process exits 3 with it), and it tells the run (``push``) so that the run stops with exit
code 3 before tick 0 and one line naming the process, its host and what differs. A query
without a join request comes from an older build: it is refused too.

``--allow-version-mismatch`` lets in other sources that speak the run's wire version (the
messages' schema version): a build of another wire version, or one too old to say its own, is
refused up front even then, since none of its messages would decode. ``--allow-platform-mismatch``
lets in another platform. Either way the run warns, goes on, and its row says it is not
bit-comparable (``mismatched``).

It runs in Zenoh's callback thread: it only replies and pushes onto the orchestrator's queue.
"""

from __future__ import annotations

import platform
import threading
from collections.abc import Callable
from typing import Any

from formation.contract.fingerprint import PlatformInfo, platform_info
from formation.contract.messages.control import ProcessBuild
from formation.contract.messages.wire import SCHEMA_VERSION
from formation.contract.version import BuildInfo, JoinRequest, build_info, decode_join_request

# The tags it pushes onto the orchestrator's queue (key: the process's name, payload: the line).
REFUSED = "version-refused"  # refused (key "" when the query named nobody: an older build)
ALLOWED = "version-allowed"  # a build that differs, let in by --allow-version-mismatch
PLATFORM_ALLOWED = "platform-allowed"  # another platform, let in by --allow-platform-mismatch
REPORTED = "build"  # a build reported (any, equal or not)

ADVICE = "install the same sources on every host, or pass --allow-version-mismatch to formation run"
WIRE_ADVICE = (
    "--allow-version-mismatch admits other sources only when they speak the run's wire version: "
    "install the same sources on every host"
)
PLATFORM_ADVICE = (
    "its numbers may differ from the orchestrator's in the last bit (docs/model.md); run every "
    "process on one platform, or pass --allow-platform-mismatch to formation run (the run is "
    "then flagged not bit-comparable)"
)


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
        allow_platform_mismatch: bool = False,
    ) -> None:
        self.run_id = run_id
        self.reply_key = reply_key
        self.scenario_payload = scenario_payload
        self.where = where
        self.push = push
        self.allow_mismatch = allow_mismatch
        self.allow_platform_mismatch = allow_platform_mismatch
        self.own = build_info()
        self.own_platform = platform_info()
        self._lock = threading.Lock()
        self.builds: dict[str, ProcessBuild] = {
            "orchestrator": ProcessBuild(self.own, platform.node(), "on this host")
        }
        self.platforms: dict[str, PlatformInfo] = {"orchestrator": self.own_platform}
        # the processes let in with other sources or another platform: the run is not
        # bit-comparable (its row's bit_comparable)
        self.mismatched: set[str] = set()

    def on_query(self, query: Any) -> None:
        """A scenario query (Zenoh's callback thread): reply, and tell the run."""
        payload = query.payload.to_bytes() if query.payload is not None else None
        request = decode_join_request(payload)
        if request is None:
            advice = f"it cannot say its wire version; {WIRE_ADVICE}"
            line = (
                f"a process of an older build asked to join run {self.run_id} (its scenario query "
                f"carried no version); the orchestrator runs formation {self.own.describe()}: "
                + advice
            )
            query.reply_err(line)
            self.push(REFUSED, "", line.encode())
            return
        name = self._record(request)
        refusal = self._refusal(name, request)
        if refusal is not None:
            query.reply_err(f"refused by the orchestrator of run {self.run_id}: {refusal}")
            self.push(REFUSED, name, refusal.encode())
        else:
            query.reply(self.reply_key, self.scenario_payload)
        self.push(REPORTED, name, b"")

    def _refusal(self, name: str, request: JoinRequest) -> str | None:
        """Why the process may not join (one line), or None; a difference let in by a flag is
        pushed as a warning and marks the run not bit-comparable."""
        where = self.where(request)
        if not request.build.same_law(self.own):
            if request.wire != SCHEMA_VERSION:  # no flag would let it in: say so, flag or not
                return wire_line(name, where, request.build, request.wire, self.own)
            line = mismatch_line(name, where, request.build, self.own)
            if not self.allow_mismatch:
                return line
            self._mismatched(name)
            self.push(ALLOWED, name, line.encode())
        theirs = request.platform
        if theirs is None or not theirs.bit_comparable(self.own_platform):
            line = platform_line(name, where, theirs, self.own_platform)
            if not self.allow_platform_mismatch:
                return line
            self._mismatched(name)
            self.push(PLATFORM_ALLOWED, name, line.encode())
        return None

    def _mismatched(self, name: str) -> None:
        with self._lock:
            self.mismatched.add(name)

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
            if request.platform is not None:
                self.platforms[name] = request.platform
            return name

    def snapshot(self) -> dict[str, ProcessBuild]:
        with self._lock:
            return dict(self.builds)

    def platforms_snapshot(self) -> dict[str, PlatformInfo]:
        """Every process's platform by its name, the orchestrator's included (for the log)."""
        with self._lock:
            return dict(self.platforms)

    @property
    def bit_comparable(self) -> bool:
        """No process was let in with other sources or another platform."""
        with self._lock:
            return not self.mismatched


def mismatch_line(name: str, where: str, theirs: BuildInfo, own: BuildInfo) -> str:
    """One line: who, where, both builds, what to do."""
    return (
        f"{name} {where} runs formation {theirs.describe()}, the orchestrator formation "
        f"{own.describe()}: the sources differ; {ADVICE}"
    )


def wire_line(name: str, where: str, theirs: BuildInfo, wire: int | None, own: BuildInfo) -> str:
    """One line: a build of other sources that does not speak the run's wire version."""
    speaks = (
        "does not say its wire version (a build older than that check)"
        if wire is None
        else f"speaks wire version {wire}"
    )
    return (
        f"{name} {where} runs formation {theirs.describe()} and {speaks}; the orchestrator "
        f"formation {own.describe()} speaks wire version {SCHEMA_VERSION}: refused up front, "
        f"as none of its messages would decode; {WIRE_ADVICE}"
    )


def platform_line(name: str, where: str, theirs: PlatformInfo | None, own: PlatformInfo) -> str:
    """One line: who, where, what differs between the platforms, what to do."""
    differs = (
        "; ".join(theirs.differences(own)) if theirs is not None else "it does not say its own"
    )
    return (
        f"{name} {where} computes on another platform than the orchestrator ({differs}; "
        f"theirs vs the orchestrator's): {PLATFORM_ADVICE}"
    )
