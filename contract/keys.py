"""Every Zenoh key of a run. All of them sit under ``formation/<run-id>/``, so runs never mix.

==========================================  =========================  ===========================
key                                         publisher                  subscribers
==========================================  =========================  ===========================
formation/<run>/world/to/<i>                world (one per follower)   follower i
formation/<run>/agent/<i>/out               follower i                 world
formation/<run>/agent/<i>/nbr               follower i                 i's graph neighbours
formation/<run>/leader/state                leader                     world
formation/<run>/world/clock                 world                      leader, orchestrator
formation/<run>/events                      world, orchestrator        orchestrator, recorder
formation/<run>/faults/request              world                      orchestrator
formation/<run>/faults/done                 orchestrator               world
formation/<run>/bye/<role>[/<i>]            every process at its end   world
formation/<run>/builds                      orchestrator (recorded)    recorder
formation/<run>/heartbeat/<role>            world, recorder            orchestrator (recorder)
formation/<run>/alive/<role>[/<i>]          liveliness tokens          world, orchestrator, all
==========================================  =========================  ===========================

``docs/architecture.md`` explains who sends what when.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from formation.contract.errors import UserError

ROOT = "formation"
_RUN_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def check_run_id(run_id: str) -> str:
    """A run id is 1-64 of [A-Za-z0-9_.-]: no '/', '*', '$', '?', '#' (Zenoh key syntax)."""
    if not _RUN_ID.match(run_id):
        raise UserError(
            f"--run {run_id!r}: a run id is 1-64 characters of letters, digits, '_', '.', '-'"
        )
    return run_id


@dataclass(frozen=True)
class Keys:
    """The keys of one run."""

    run_id: str

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.run_id}"

    @property
    def everything(self) -> str:
        """The run's whole key space (what the recorder subscribes to)."""
        return f"{self.prefix}/**"

    def world_to(self, i: int) -> str:
        return f"{self.prefix}/world/to/{i}"

    @property
    def world_to_all(self) -> str:
        return f"{self.prefix}/world/to/*"

    def agent_out(self, i: int) -> str:
        return f"{self.prefix}/agent/{i}/out"

    @property
    def agent_out_all(self) -> str:
        return f"{self.prefix}/agent/*/out"

    def agent_nbr(self, i: int) -> str:
        """Follower i's data for its graph neighbours (only they subscribe)."""
        return f"{self.prefix}/agent/{i}/nbr"

    @property
    def leader_state(self) -> str:
        return f"{self.prefix}/leader/state"

    @property
    def world_clock(self) -> str:
        return f"{self.prefix}/world/clock"

    @property
    def events(self) -> str:
        return f"{self.prefix}/events"

    @property
    def fault_request(self) -> str:
        return f"{self.prefix}/faults/request"

    @property
    def fault_done(self) -> str:
        return f"{self.prefix}/faults/done"

    @property
    def world_progress(self) -> str:
        return f"{self.prefix}/world/progress"

    def heartbeat(self, role: str) -> str:
        """The heartbeat of the world's or the recorder's loop (docs/faults.md, frozen processes)."""
        return f"{self.prefix}/heartbeat/{role}"

    @property
    def heartbeat_all(self) -> str:
        return f"{self.prefix}/heartbeat/*"

    @property
    def builds(self) -> str:
        """Every process's build, as the orchestrator checked it at join (to the recorder)."""
        return f"{self.prefix}/builds"

    def bye(self, role: str, i: int | None = None) -> str:
        return f"{self.prefix}/bye/{role}" + (f"/{i}" if i is not None else "")

    @property
    def bye_all(self) -> str:
        return f"{self.prefix}/bye/**"

    def alive(self, role: str, i: int | None = None) -> str:
        return f"{self.prefix}/alive/{role}" + (f"/{i}" if i is not None else "")

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/alive/**"

    def parse_alive(self, key: str) -> tuple[str, int | None] | None:
        """('agent', 3) for ``.../alive/agent/3``, ('world', None) for ``.../alive/world``."""
        head = f"{self.prefix}/alive/"
        if not key.startswith(head):
            return None
        parts = key[len(head) :].split("/")
        if len(parts) == 1 and parts[0]:
            return parts[0], None
        if len(parts) == 2 and parts[1].isdigit():
            return parts[0], int(parts[1])
        return None

    def parse_agent_out(self, key: str, leaf: str = "out") -> int | None:
        """The follower id of ``.../agent/<i>/out`` (or ``/<leaf>``), or None if the key is not of
        that form."""
        head, tail = f"{self.prefix}/agent/", f"/{leaf}"
        if not key.startswith(head) or not key.endswith(tail):
            return None
        middle = key[len(head) : -len(tail)]
        return int(middle) if middle.isdigit() else None


# Keys added for recording (docs/logs.md). ``formation/<run>/world/state``: the world's whole
# state of each tick, published only when the run is recorded or shown live; the recorder's
# liveliness token is ``alive/recorder``; ``bye/world`` and ``bye/orchestrator`` carry the
# per-key sent counts the recorder checks its log against.


def world_state_key(keys: Keys) -> str:
    return f"{keys.prefix}/world/state"


def relative_key(keys: Keys, key: str) -> str | None:
    """``world/to/3`` for ``formation/<run>/world/to/3``; None for a key of another run."""
    head = f"{keys.prefix}/"
    return key[len(head) :] if key.startswith(head) else None
