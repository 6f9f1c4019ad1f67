"""What every process of a run shares: its flags, its session and node loop, getting the
scenario, stopping on signals (``transport/lifetime.py``), counting dropped messages, and its
main."""

from __future__ import annotations

import argparse
import collections
import gc
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING

from formation.contract.errors import UserError
from formation.contract.keys import Keys, any_run, check_run_id, rel_alive, run_of
from formation.contract.messages import control
from formation.contract.messages.wire import SCHEMA_VERSION, MessageError
from formation.contract.scenario import Scenario, load_scenario, scenario_from_dict
from formation.contract.version import encode_join_request
from formation.transport.events import JoinTimeout
from formation.transport.lifetime import StopRequested, die_with_parent, install_stop_signals
from formation.transport.node import NodeLoop
from formation.transport.options import (
    ZenohOptions,
    add_zenoh_args,
    options_from_args,
    use_role_runtime,
)
from formation.transport.session import ConnectFailed, declare_publisher, open_session, query

if TYPE_CHECKING:
    import zenoh


def add_node_args(p: argparse.ArgumentParser) -> None:
    """Flags of every run process (world, leader, agent)."""
    p.add_argument("--run", required=True, metavar="RUN_ID", help="the run id (the key prefix)")
    p.add_argument(
        "--scenario",
        metavar="SCENARIO",
        help="read the scenario from this file or shipped name instead of asking the orchestrator",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="with --scenario: override a scenario key",
    )
    p.add_argument(
        "--join-timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="how long to wait for the others to join (default 10 s)",
    )
    p.add_argument("--die-with-parent", action="store_true", help=argparse.SUPPRESS)
    add_zenoh_args(p)


def run_keys(args: argparse.Namespace) -> Keys:
    return Keys(check_run_id(args.run))


class VersionRefused(Exception):
    """The orchestrator refused this process's build (its sources differ): exit code 3."""

    exit_code = 3


def obtain_scenario(
    session: zenoh.Session,
    keys: Keys,
    args: argparse.Namespace,
    loop: NodeLoop,
    endpoints: str,
    role: str = "agent",
) -> Scenario:
    """The scenario: from --scenario, or asked of the orchestrator once its token is seen.

    The orchestrator declares its scenario queryable before its liveliness token, so once the
    token is visible one query is enough (the same ordering as the join handshake). The query
    carries this process's join request (``contract/version.py``: role, host, build); the
    orchestrator answers with the scenario, or refuses a build whose sources differ from its own
    with an error reply that says why (:class:`VersionRefused`).
    """
    if args.scenario:
        return load_scenario(args.scenario, args.overrides)
    end = time.monotonic() + args.join_timeout
    wait_for_orchestrator(loop, keys, args.join_timeout, endpoints)
    remaining = max(end - time.monotonic(), 1.0)
    request = encode_join_request(
        role, getattr(args, "fid", None) if role == "agent" else None, wire=SCHEMA_VERSION
    )
    for reply in query(session, keys.scenario, request, remaining):
        if reply.err is not None:
            raise VersionRefused(reply.err.payload.to_bytes().decode(errors="replace"))
        try:
            if reply.ok is None:  # (a reply holds a sample or an error)
                raise MessageError("malformed", "a reply with neither a sample nor an error")
            answer = control.ScenarioReply.decode(reply.ok.payload.to_bytes())
            return scenario_from_dict(answer.raw, source=answer.source)
        except (MessageError, AttributeError, KeyError) as exc:
            raise UserError(
                f"run {keys.run_id}: bad scenario reply from the orchestrator: {exc}"
            ) from None
    raise JoinTimeout(f"run {keys.run_id}: the orchestrator did not answer the scenario query")


OTHER_RUN_GRACE_S = (
    2.0  # another run's orchestrator in view, and not this run's, this long: a mistake
)


def wait_for_orchestrator(loop: NodeLoop, keys: Keys, deadline_s: float, endpoints: str) -> None:
    """Until the orchestrator of this run is in view. Every run's orchestrator token is watched
    too (``formation/*/alive/orchestrator``): one of another run only, for OTHER_RUN_GRACE_S,
    is a wrong ``--run`` (the endpoints are that run's), said at once with the run ids seen,
    instead of at the join deadline (120 s for a follower started by hand); at the deadline the
    line says which runs' orchestrators were in view, or that none was."""
    own = keys.alive("orchestrator")
    loop.subscribe_liveliness(any_run(rel_alive("orchestrator")))
    # a timer of its own, every 0.25 s, so that the grace below is looked at between inputs
    look = loop.timer(lambda: look.arm(0.25))
    look.arm(0.25)
    seen_other: list[float] = []

    def others() -> list[str]:
        return sorted(
            run_of(k) for k in loop.present if k.endswith(rel_alive("orchestrator")) and k != own
        )

    def ready() -> bool:
        if own in loop.present:
            return True
        if others() and not seen_other:
            seen_other.append(time.monotonic())
        return bool(seen_other) and time.monotonic() - seen_other[0] >= OTHER_RUN_GRACE_S

    def in_view() -> str:
        runs = others()
        return (
            f"the orchestrator of run {', '.join(map(repr, runs))} is in view: a wrong --run? "
            "(formation run prints the id in each command it prints)"
            if runs
            else "no orchestrator of any run is in view"
        )

    def unseen() -> None:
        raise JoinTimeout(
            f"no orchestrator of run {keys.run_id!r} seen after {deadline_s:g} s "
            f"(endpoints tried: {endpoints}); {in_view()}; start it with 'formation run', or "
            "pass --scenario"
        )

    try:
        loop.run_until(
            ready, deadline_s, f"the orchestrator of run {keys.run_id}", on_timeout=unseen
        )
    finally:
        loop.drop(look)
    if own not in loop.present:
        exc = JoinTimeout(
            f"no orchestrator of run {keys.run_id!r} in view after {OTHER_RUN_GRACE_S:g} s, but "
            f"{in_view()} (endpoints: {endpoints})"
        )
        exc.runs_seen = tuple(others())  # type: ignore[attr-defined]  # say_failed tells them
        raise exc


HEARTBEAT_S = 0.1  # how often the world's and the recorder's loops say they run
HEARTBEAT_GRACE_S = 0.4  # beyond run.loss_deadline_s: a loaded machine delays a beat, not a freeze


def heartbeat_deadline(loss_deadline_s: float) -> float:
    """How long the orchestrator waits for a heartbeat before it declares the process stalled:
    the loss deadline and a little (a freeze is then noticed within the deadline + 0.5 s)."""
    return loss_deadline_s + HEARTBEAT_GRACE_S


class Heartbeat:
    """The heartbeat of a process's node loop: a ``heartbeat`` message on ``heartbeat/<role>``
    every HEARTBEAT_S from a timer of the loop, so it beats while the loop runs (waiting on a
    deadline included) and stops when the process is frozen or its loop is stuck. The
    orchestrator declares the process stalled when none comes within ``run.loss_deadline_s``:
    tick progress cannot tell a frozen world from one that waits for a frozen follower
    (docs/faults.md)."""

    def __init__(
        self, session: zenoh.Session, loop: NodeLoop, keys: Keys, role: str, tick: Callable[[], int]
    ) -> None:
        # never to this process itself (the recorder subscribes to everything with --direct)
        self.pub = declare_publisher(session, keys.heartbeat(role), encoding=None, remote_only=True)
        self.role, self.tick, self.sent = role, tick, 0
        loop.every(HEARTBEAT_S, self.beat)
        self.beat()

    def beat(self) -> None:
        self.pub.put(control.Heartbeat(max(self.tick(), 0), self.sent, self.role).encode())
        self.sent += 1


class DropCounter:
    """Messages dropped, by cause (undecodable, version, malformed, tick, sender, duplicate...)."""

    def __init__(self) -> None:
        self.by_cause: collections.Counter[str] = collections.Counter()

    def drop(self, cause: str) -> None:
        self.by_cause[cause] += 1

    @property
    def total(self) -> int:
        return sum(self.by_cause.values())

    def as_dict(self) -> dict[str, int]:
        return dict(sorted(self.by_cause.items()))


def fail(prog: str, message: str, code: int) -> int:
    """Print one line on stderr and return the exit code. The line carries the prefix once: a
    message that already starts with it (raised as ``f"{PROG}: ..."``) is not prefixed again."""
    line = message if message.startswith(f"{prog}: ") else f"{prog}: {message}"
    print(line, file=sys.stderr, flush=True)
    return code


@dataclass
class NodeContext:
    """What every run process has once it is connected: its flags, session, keys and Zenoh
    options, its node loop (one queue, the liveliness keys present), and the scenario."""

    args: argparse.Namespace
    session: zenoh.Session
    keys: Keys
    opts: ZenohOptions
    loop: NodeLoop
    scenario: Scenario

    def wait_for_peers(self, roles: list[str], what: str) -> None:
        """Wait (join deadline) for these roles' tokens, and the recorder's when recording.
        Inputs that already have a handler go to it meanwhile; the others are dropped."""
        wanted = [self.keys.alive(r) for r in roles]
        if getattr(
            self.args, "wait_recorder", False
        ):  # recording: nothing is published before it listens
            wanted.append(self.keys.alive("recorder"))
        try:
            self.loop.wait_for_tokens(wanted, self.args.join_timeout, what, self.opts.endpoints())
        except JoinTimeout as exc:
            missing_world = (
                self.keys.alive("world") in wanted
                and self.keys.alive("world") not in self.loop.present
            )
            if missing_world and len(self.opts.connect) < 2:
                # A run is a star (docs/architecture.md): the world is reached on its own endpoint.
                raise JoinTimeout(
                    f"{exc}; a run of formation run is a star: connect to the world's "
                    "endpoint too (formation run prints the whole command)"
                ) from None
            raise


# The cyclic garbage collector of a run's process (docs/architecture.md, "The receive path"): a
# tick allocates a few hundred short-lived containers (decoded maps, lists, records), which free
# themselves by reference counting, yet every 700 allocations start a collection that walks the
# young objects, and every 100th walks everything the process imported. Once the scenario is in,
# the objects made so far (modules, the scenario, Zenoh's wrappers) are frozen out of every
# collection, and a collection starts every GC_THRESHOLD0 allocations. Nothing of the run makes
# cycles per tick, so the memory stays as it was (tests/test_memory.py).
GC_THRESHOLD0 = 10_000


def settle_heap() -> None:
    """Freeze what the process holds now out of the collector's walks, and collect less often."""
    gc.freeze()
    _, older, oldest = gc.get_threshold()
    gc.set_threshold(GC_THRESHOLD0, older, oldest)


@contextmanager
def node_session(args: argparse.Namespace, role: str) -> Iterator[NodeContext]:
    """The start of every run process (``role``: world, leader, agent): die with the parent
    (local children), stop on SIGTERM, open the session, watch liveliness, get the scenario."""
    if args.die_with_parent:
        die_with_parent()
    keys = run_keys(args)
    opts = options_from_args(args)
    loop = NodeLoop()
    install_stop_signals(loop.queue)
    use_role_runtime(role)  # Zenoh's threads for the role, before its first session
    with open_session(opts) as session:
        loop.session = session
        try:
            loop.subscribe_liveliness(keys.alive_all)
            scenario = obtain_scenario(session, keys, args, loop, opts.endpoints(), role)
            settle_heap()
            try:
                yield NodeContext(args, session, keys, opts, loop, scenario)
            finally:
                loop.close()
        except (JoinTimeout, VersionRefused, UserError) as exc:
            if role == "agent" and not args.die_with_parent:
                say_failed(session, keys, getattr(args, "fid", None), exc)
            raise


def say_failed(session: zenoh.Session, keys: Keys, fid: int | None, exc: Exception) -> None:
    """A follower started by hand gives up: its line to its run's orchestrator (``failed/agent/
    <i>``), and to the run of each orchestrator it saw instead (a wrong --run), so that the run
    ends at once with its words rather than at its join deadline (the run's own children need
    not: their exits are seen). Best effort: the process exits with its line either way."""
    if fid is None:
        return
    line = str(exc).encode()
    for run in dict.fromkeys([keys.run_id, *getattr(exc, "runs_seen", ())]):
        try:
            session.put(Keys(run).failed("agent", fid), line)
        except Exception:  # noqa: BLE001, S110  the process is failing anyway
            pass


def node_main(
    prog: str,
    argv: Sequence[str] | None,
    build: Callable[[], argparse.ArgumentParser],
    run: Callable[[argparse.Namespace], int],
) -> int:
    """Parse flags, ``run(args)``, and turn every expected failure into one line + exit code."""
    parser = build()
    args = parser.parse_args(argv)
    try:
        return int(run(args))
    except UserError as exc:
        return fail(prog, f"error: {exc}", exc.exit_code)
    except JoinTimeout as exc:
        return fail(prog, str(exc), JoinTimeout.exit_code)
    except ConnectFailed as exc:
        return fail(prog, str(exc), ConnectFailed.exit_code)
    except VersionRefused as exc:
        return fail(prog, str(exc), VersionRefused.exit_code)
    except StopRequested as exc:
        return exc.code
    except KeyboardInterrupt:
        return 130
