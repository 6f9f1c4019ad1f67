"""Every Zenoh key of a run, spelled here only. All of them sit under ``formation/<run-id>/``, so
runs never mix.

=================================  ==============================  =================================
key (after ``formation/<run>/``)   publisher                       subscribers
=================================  ==============================  =================================
``world/to/<i>``                   world (one per follower)        follower i
``agent/<i>/out``                  follower i                      world
``agent/<i>/nbr``                  follower i                      i's graph neighbours
``leader/state``                   leader                          world
``world/clock``                    world                           leader
``world/progress``                 world                           orchestrator, recorder
``world/state``                    world (recorded or live runs)   recorder
``world/relay``                    world (recorded runs)           recorder
``events``                         world                           followers, recorder
``faults/request``                 world                           orchestrator, recorder
``faults/done``                    orchestrator                    world, recorder
``bye/<role>[/<i>]``               world, leader, followers,       world, recorder
                                   orchestrator (recorded runs)
``builds``                         orchestrator (recorded runs)    recorder
``heartbeat/<role>``               world, recorder                 orchestrator (the world's: the
                                                                   recorder too)
``alive/<role>[/<i>]``             liveliness tokens: world,       world, followers, leader,
                                   leader, followers,              orchestrator, recorder (each
                                   orchestrator, recorder          the peers it needs)
``scenario``                       orchestrator (a queryable)      world, leader, followers query it
``failed/agent/<i>``               follower i started by hand,     orchestrator
                                   giving up before it joined
=================================  ==============================  =================================

The recorder of a recorded run gets the lockstep keys (``world/to/<i>``, ``agent/<i>/out``,
``leader/state``, ``world/clock``, ``world/state``) as copies in ``world/relay``; with
``--direct`` it subscribes to the run's whole key space instead (``agent/<i>/nbr`` included).
``docs/architecture.md`` explains who sends what when; :data:`PUBLISHES` is what each role
publishes (the access control of a TLS run lets only that role's host publish it).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from formation.contract.errors import UserError

ROOT = "formation"
_RUN_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def check_run_id(run_id: str, flag: str = "--run") -> str:
    """A run id is 1-64 of [A-Za-z0-9_.-]: no '/', '*', '$', '?', '#' (Zenoh key syntax), and
    not '.' or '..' (it names directories and files too). ``flag``: as the user typed it
    (``--run``, ``--run-id``, ``--prefix``), for the error."""
    if not _RUN_ID.match(run_id) or run_id in (".", ".."):
        raise UserError(
            f"{flag} {run_id!r}: a run id is 1-64 characters of letters, digits, '_', '.', '-', "
            "and not '.' or '..'"
        )
    return run_id


# Each key after the run's prefix ``formation/<run>/``: its one spelling (the recorder, the log
# readers, the access control and the byes' per-key counts speak in these).
LEADER_STATE = "leader/state"
WORLD_CLOCK = "world/clock"
WORLD_PROGRESS = "world/progress"
WORLD_STATE = "world/state"  # recorded or live runs only
WORLD_RELAY = "world/relay"  # recorded runs only: transport, not recorded itself (docs/logs.md)
EVENTS = "events"
FAULT_REQUEST = "faults/request"
FAULT_DONE = "faults/done"
FAULTS = "faults/**"  # both
BUILDS = "builds"
SCENARIO = "scenario"


AGENT_HEAD = "agent/"  # what every follower's keys start with (agent/<i>/out, agent/<i>/nbr)


def rel_world_to(i: int | str) -> str:
    """``world/to/<i>`` (``*``: every follower's)."""
    return f"world/to/{i}"


def rel_agent_out(i: int | str) -> str:
    return f"agent/{i}/out"


def rel_agent_nbr(i: int | str) -> str:
    return f"agent/{i}/nbr"


def parse_rel_agent(rel: str, leaf: str = "out") -> int | None:
    """The follower id of ``agent/<i>/out`` (or ``/<leaf>``), or None if ``rel`` is not of that
    form."""
    tail = f"/{leaf}"
    if not rel.startswith(AGENT_HEAD) or not rel.endswith(tail):
        return None
    middle = rel[len(AGENT_HEAD) : -len(tail)]
    return int(middle) if middle.isdigit() else None


def rel_bye(role: str, i: int | None = None) -> str:
    """``bye/<role>`` or ``bye/agent/<i>`` (``bye/**``: everyone's)."""
    return f"bye/{role}" + (f"/{i}" if i is not None else "")


def rel_heartbeat(role: str) -> str:
    return f"heartbeat/{role}"


def rel_alive(role: str, i: int | None = None) -> str:
    """A liveliness token: ``alive/<role>`` or ``alive/agent/<i>``."""
    return f"alive/{role}" + (f"/{i}" if i is not None else "")


# The keys each role publishes (puts, and the liveliness token it declares), after the run's
# prefix: what the access control of a TLS run lets only the hosts of that role publish.
# ``world/**`` is world/to/<i>, world/clock, world/progress, world/state and world/relay. The
# scenario is the orchestrator's queryable: its replies are not puts.
PUBLISHES: dict[str, tuple[str, ...]] = {
    "world": (
        "world/**",
        EVENTS,
        FAULT_REQUEST,
        rel_heartbeat("world"),
        rel_bye("world"),
        rel_alive("world"),
    ),
    "orchestrator": (FAULT_DONE, BUILDS, rel_bye("orchestrator"), rel_alive("orchestrator")),
    "recorder": (rel_heartbeat("recorder"), rel_alive("recorder")),
    "leader": ("leader/**", rel_bye("leader"), rel_alive("leader")),
}


def rel_failed(role: str, i: int | None = None) -> str:
    """``failed/agent/<i>``: the line a follower started by hand says as it gives up before it
    joined (UTF-8 text), so that the run ends at once with its words (``failed/**``: all)."""
    return f"failed/{role}" + (f"/{i}" if i is not None else "")


def follower_publishes(fid: int) -> tuple[str, ...]:
    """What follower fid publishes: ``agent/<fid>/out`` and ``/nbr``, its bye, its token, its
    failure."""
    return (
        f"agent/{fid}/**",
        rel_bye("agent", fid),
        rel_alive("agent", fid),
        rel_failed("agent", fid),
    )


def any_run(rel: str) -> str:
    """``rel``'s key in every run (``formation/*/<rel>``): what a process that finds no
    orchestrator of its own run looks at, to name the runs it sees instead."""
    return f"{ROOT}/*/{rel}"


def run_of(key: str) -> str:
    """The run id of a key of some run (``formation/<run>/...``)."""
    return key.removeprefix(f"{ROOT}/").partition("/")[0]


@dataclass(frozen=True)
class Keys:
    """The keys of one run: each one of the spellings above under the run's prefix."""

    run_id: str

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.run_id}"

    def at(self, rel: str) -> str:
        """The run's key of ``rel`` (a key after the prefix, as spelled above)."""
        return f"{self.prefix}/{rel}"

    @property
    def everything(self) -> str:
        """The run's whole key space (what the recorder subscribes to with ``--direct``)."""
        return f"{self.prefix}/**"

    def world_to(self, i: int) -> str:
        return self.at(rel_world_to(i))

    @property
    def world_to_all(self) -> str:
        return self.at(rel_world_to("*"))

    def agent_out(self, i: int) -> str:
        return self.at(rel_agent_out(i))

    @property
    def agent_out_all(self) -> str:
        return self.at(rel_agent_out("*"))

    def agent_nbr(self, i: int) -> str:
        """Follower i's data for its graph neighbours (only they subscribe)."""
        return self.at(rel_agent_nbr(i))

    @property
    def leader_state(self) -> str:
        return self.at(LEADER_STATE)

    @property
    def world_clock(self) -> str:
        return self.at(WORLD_CLOCK)

    @property
    def world_progress(self) -> str:
        return self.at(WORLD_PROGRESS)

    @property
    def world_state(self) -> str:
        """The world's whole state of each tick (recorded or live runs only)."""
        return self.at(WORLD_STATE)

    @property
    def world_relay(self) -> str:
        """The world's copies of each tick's lockstep messages, to the recorder (recorded runs)."""
        return self.at(WORLD_RELAY)

    @property
    def events(self) -> str:
        return self.at(EVENTS)

    @property
    def fault_request(self) -> str:
        return self.at(FAULT_REQUEST)

    @property
    def fault_done(self) -> str:
        return self.at(FAULT_DONE)

    @property
    def scenario(self) -> str:
        """The orchestrator's scenario queryable (a process's join: docs/architecture.md)."""
        return self.at(SCENARIO)

    def heartbeat(self, role: str) -> str:
        """The heartbeat of the world's or the recorder's loop (docs/faults.md: frozen ones)."""
        return self.at(rel_heartbeat(role))

    @property
    def heartbeat_all(self) -> str:
        return self.at(rel_heartbeat("*"))

    @property
    def builds(self) -> str:
        """Every process's build, as the orchestrator checked it at join (to the recorder)."""
        return self.at(BUILDS)

    def bye(self, role: str, i: int | None = None) -> str:
        return self.at(rel_bye(role, i))

    def failed(self, role: str, i: int | None = None) -> str:
        return self.at(rel_failed(role, i))

    @property
    def failed_all(self) -> str:
        return self.at(rel_failed("**"))

    @property
    def bye_all(self) -> str:
        return self.at(rel_bye("**"))

    def alive(self, role: str, i: int | None = None) -> str:
        return self.at(rel_alive(role, i))

    @property
    def alive_all(self) -> str:
        return self.at(rel_alive("**"))

    def parse_alive(self, key: str) -> tuple[str, int | None] | None:
        """('agent', 3) for ``.../alive/agent/3``, ('world', None) for ``.../alive/world``."""
        head = self.at(rel_alive(""))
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
        head = f"{self.prefix}/"
        return parse_rel_agent(key[len(head) :], leaf) if key.startswith(head) else None


def relative_key(keys: Keys, key: str) -> str | None:
    """``world/to/3`` for ``formation/<run>/world/to/3``; None for a key of another run."""
    head = f"{keys.prefix}/"
    return key[len(head) :] if key.startswith(head) else None
