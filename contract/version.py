"""What build of the project a process runs: the package version, the git commit and a hash of the
project's Python sources.

Every process of a run reports these when it joins (docs/architecture.md, "Join"), and the run
stops with exit code 3 when a process's sources differ from the orchestrator's. The commit is
"unknown" outside a git checkout (an installed wheel, a copied tree), and two unknowns would match
even with different laws, so the sources hash is what is compared: the same sources, the same law.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from formation.contract.fingerprint import PlatformInfo

# The package version: the single source (pyproject.toml reads it: [tool.setuptools.dynamic]).
VERSION = "0.1.0"
ROOT = Path(__file__).resolve().parent.parent
# The packages whose sources make the behaviour of a run (scenarios/ holds data, passed around).
PACKAGES = (
    "contract",
    "transport",
    "agent",
    "leader",
    "world",
    "recorder",
    "simulation",
    "analysis",
    "orchestrator",
    "cli",
)
UNKNOWN = "unknown"


@dataclass(frozen=True)
class BuildInfo:
    """A process's build: ``version`` (the package's), ``commit`` (git, "unknown" outside a
    checkout, "+dirty" when the checkout has changes) and ``sources`` (sha256 of the sources,
    hex, first 16 digits)."""

    version: str
    commit: str
    sources: str

    def as_dict(self) -> dict[str, str]:
        return {"version": self.version, "commit": self.commit, "sources": self.sources}

    @classmethod
    def from_dict(cls, data: object) -> BuildInfo | None:
        """The BuildInfo in a message, or None when it is missing or malformed (an older build)."""
        if not isinstance(data, dict):
            return None
        fields = [data.get(k) for k in ("version", "commit", "sources")]
        strings = [f for f in fields if isinstance(f, str) and 0 < len(f) <= 80]
        if len(strings) != len(fields):
            return None
        return cls(*strings)

    def describe(self) -> str:
        commit = self.commit if self.commit == UNKNOWN else self.commit[:12]
        return f"{self.version} (commit {commit}, sources {self.sources})"

    def same_law(self, other: BuildInfo) -> bool:
        """The same sources: what a run requires of all its processes."""
        return self.sources == other.sources


def git_commit(root: Path = ROOT) -> str:
    """The commit the checkout holding the sources is at, read from ``.git`` without running git
    (a process of a 100-follower run pays nothing for it); "unknown" outside a checkout. Local
    changes show in the sources hash, not here."""
    try:
        git = root / ".git"
        if git.is_file():  # a worktree or submodule: "gitdir: <path>"
            git = (root / git.read_text().split(":", 1)[1].strip()).resolve()
        if not git.is_dir():
            return UNKNOWN
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref:"):
            return head if _is_sha(head) else UNKNOWN
        ref = head[4:].strip()
        common = git / "commondir"
        bases = [git] + ([(git / common.read_text().strip()).resolve()] if common.is_file() else [])
        for base in bases:
            loose = base / ref
            if loose.is_file():
                sha = loose.read_text().strip()
                return sha if _is_sha(sha) else UNKNOWN
        for base in bases:
            packed = base / "packed-refs"
            if packed.is_file():
                for line in packed.read_text().splitlines():
                    parts = line.split()
                    if len(parts) == 2 and parts[1] == ref and _is_sha(parts[0]):
                        return parts[0]
    except (OSError, IndexError, UnicodeDecodeError):
        pass
    return UNKNOWN


def _is_sha(text: str) -> bool:
    return len(text) in (40, 64) and all(c in "0123456789abcdef" for c in text)


def sources_hash(root: Path = ROOT, packages: tuple[str, ...] = PACKAGES) -> str:
    """sha256 over every ``*.py`` of the packages, in path order, each file's relative path and
    bytes. Line endings and timestamps do not matter; a changed character does."""
    digest = hashlib.sha256()
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            if "__pycache__" in path.parts:
                continue
            digest.update(path.relative_to(root).as_posix().encode() + b"\0")
            digest.update(path.read_bytes().replace(b"\r\n", b"\n") + b"\0")
    return digest.hexdigest()[:16]


@cache
def build_info() -> BuildInfo:
    """This process's build (computed once)."""
    return BuildInfo(version=VERSION, commit=git_commit(), sources=sources_hash())


# --------------------------------------------------------------------------------------------
# The join request: what a process sends with its scenario query (docs/architecture.md, "Join")
# --------------------------------------------------------------------------------------------
# Deliberately its own small msgpack map, outside contract/messages/ and its schema version:
# the messages between the processes may change from one build to another, and the check that
# tells two builds apart must read every build's request the same way.


@dataclass(frozen=True)
class JoinRequest:
    """Who asks to join (``role``: world, leader, agent, recorder; ``follower`` for an agent),
    from which machine (``host``: its host name as it knows it) and pid, its build, the schema
    version of the messages it speaks (``wire``, ``contract/messages/wire.py``) and its platform
    (``contract/fingerprint.py``). ``wire`` and ``platform`` are None in the request of a build
    from before they were sent."""

    role: str
    follower: int | None
    host: str
    pid: int
    build: BuildInfo
    wire: int | None = None
    platform: PlatformInfo | None = None

    @property
    def name(self) -> str:
        """'agent 3', 'world': how the run names the process."""
        return self.role if self.follower is None else f"{self.role} {self.follower}"


def encode_join_request(role: str, follower: int | None = None, *, wire: int) -> bytes:
    """This process's join request: its build and platform, and ``wire``, the schema version of
    the messages it speaks (``contract/messages/wire.py``'s ``SCHEMA_VERSION``: the caller's, as
    the messages import this module)."""
    import os
    import platform

    import msgpack

    from formation.contract.fingerprint import platform_info

    return msgpack.packb(
        {
            "join": 1,
            "role": role,
            "follower": follower,
            "host": platform.node(),
            "pid": os.getpid(),
            "build": build_info().as_dict(),
            "wire": wire,
            "platform": platform_info().as_dict(),
        },
        use_bin_type=True,
    )


def decode_join_request(payload: bytes | None) -> JoinRequest | None:
    """The join request in a scenario query's payload; None when there is none or it is not one
    (a process of an older build, which asks without one)."""
    if not payload:
        return None
    import msgpack

    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:  # noqa: BLE001  msgpack raises several types for garbage
        return None
    if not isinstance(obj, dict):
        return None
    build = BuildInfo.from_dict(obj.get("build"))
    role, follower, host, pid = (obj.get(k) for k in ("role", "follower", "host", "pid"))
    if build is None or not isinstance(role, str) or not 0 < len(role) <= 40:
        return None
    if follower is not None and (isinstance(follower, bool) or not isinstance(follower, int)):
        return None
    host = host if isinstance(host, str) and len(host) <= 255 else "?"
    pid = pid if isinstance(pid, int) and not isinstance(pid, bool) else 0
    wire = obj.get("wire")
    wire = wire if type(wire) is int else None
    return JoinRequest(
        role=role,
        follower=follower,
        host=host,
        pid=pid,
        build=build,
        wire=wire,
        platform=PlatformInfo.from_dict(obj.get("platform")),
    )
