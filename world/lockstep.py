"""The world process's lockstep: the one tick sequence (``world/tick.py``) over the network.

Tick k: apply the process faults due (asking the orchestrator to execute them), let lost
followers that said hello back in, publish the clock (the leader answers with its states ahead)
and one inbox per active follower, wait on the node loop until every active follower's out for
tick k and the leader's tick k+1 state are in (the tick's deadline loses whoever is missing),
integrate, repeat. Two network hops per tick on the critical path: world -> followers -> world.
``docs/architecture.md``, ``docs/faults.md``.
"""

from __future__ import annotations

import argparse
import sys
import time
from functools import partial
from pathlib import Path

from formation.contract.keys import Keys
from formation.contract.messages.control import Event, Progress
from formation.contract.scenario import Scenario
from formation.contract.trajectory_stream import STREAM_FILE, TrajectoryStream
from formation.transport.events import JoinTimeout
from formation.transport.node import NodeLoop, PeerLeft
from formation.transport.runtime import HEARTBEAT_S
from formation.world.node import AgentLost, Conflicting, PathFailed, RoleLost, Send, WorldNode
from formation.world.saturation import CpuPressure, Saturation, TickWindows
from formation.world.tick import run_ticks

PROG = "formation world"
EXIT_AGENT_LOST = 4
FAULT_CONFIRM_S = 5.0  # how long the orchestrator may take to confirm a process fault
BYE_WAIT_S = 2.0  # after the end, how long to wait for every process's final counters


class LockstepWorld(WorldNode):
    """A WorldNode whose followers answer over the network: outs and the leader's states come
    through the node loop, with the tick's deadline; process faults go through the orchestrator;
    progress (and, with ``--pace``, the wall clock) at the start of every tick. The trajectory
    streams to ``trajectory.npy`` in the ``--result`` directory as the run goes (without one, it
    is not kept): the world's memory does not grow with the run (docs/architecture.md)."""

    def __init__(
        self, scenario: Scenario, send: Send, loop: NodeLoop, keys: Keys, args: argparse.Namespace
    ) -> None:
        self.stream = TrajectoryStream(
            Path(args.result) / STREAM_FILE if getattr(args, "result", None) else None,
            scenario.run.ticks,
            scenario.n,
            scenario.dim,
            scenario.topology.edges,
        )
        super().__init__(scenario, send, self.stream, keys)
        self.loop = loop
        self.keys = keys
        self.args = args
        self.deadline_s = scenario.run.loss_deadline_s
        self.start = 0.0
        self.last_progress = 0.0
        self.pace = self.dt / args.pace if args.pace > 0 else 0.0  # recording: wall s per tick
        # each tick's wall time and the host's CPU stall within it (world/saturation.py)
        self.pressure = CpuPressure()
        self.saturation = Saturation()
        self.windows = TickWindows(self.pressure.stall_s)  # one reading a tick

    def begin_tick(self, k: int) -> None:
        if self.pace:  # recording (--live): tick k waits until start + k * pace; no number changes
            while (ahead := self.start + k * self.pace - time.monotonic()) > 0:
                time.sleep(min(ahead, HEARTBEAT_S))
                self.loop.fire_timers()  # the heartbeat goes on while the world paces
        now = time.monotonic()
        self.windows.start()  # the run's first tick only
        if now - self.last_progress >= 0.1:
            self.last_progress = now
            self.send(
                "progress",
                0,
                Progress(k, self._seq("progress"), self.ticks, now - self.start).encode(),
            )

    def apply_faults(self, k: int) -> None:
        if self.core.links.faults.has_process_faults:
            apply_process_faults(self, self.loop, self.args)

    def wait_for_answers(self) -> None:
        deadline = self.deadline_s
        self.loop.run_until(
            lambda: self.tick_complete,
            deadline,
            "every active follower's out and the leader's next state",
            on_timeout=lambda: self.missed_deadline(deadline),
        )
        wall, stall = self.windows.end()
        self.saturation.tick(wall, stall, self.tick_network_drops)

    def counters(self) -> dict[str, object]:
        return {**super().counters(), **self.saturation.as_dict()}

    def on_liveliness(self, key: str, alive: bool) -> None:
        """While the run goes: a follower whose token vanished is lost."""
        if alive:
            return
        parsed = self.keys.parse_alive(key)
        if parsed and parsed[0] == "agent" and parsed[1] is not None and 1 <= parsed[1] <= self.n:
            self.on_agent_gone(parsed[1])


def run_lockstep(node: LockstepWorld, endpoints: str) -> int:
    """Join, every tick, the end; the exit code (0, 1: the leader or the orchestrator left,
    4: a follower lost under ``on_agent_loss = "abort"``)."""
    scenario, loop, keys, args = node.scenario, node.loop, node.keys, node.args

    def join_timeout() -> None:
        missing = [f"agent/{i}" for i in scenario.ids if i not in node.hellos]
        if 0 not in node.leader:
            missing.append("leader")
        raise JoinTimeout(
            f"not joined after {args.join_timeout:g} s: {', '.join(missing)} "
            f"(endpoints tried: {endpoints})"
        )

    # While the peers are still meshing, Zenoh may report a token gone and back (seen with
    # --auth): only from tick 0 on is a vanished token a lost process; a process that really
    # dies while joining never says hello, and the join deadline names it.
    loop.run_until(
        lambda: node.joined,
        args.join_timeout,
        "every follower's hello and the leader's first state",
        on_timeout=join_timeout,
    )
    # from here on a vanished token is a lost process
    loop.watch(keys.alive("leader"), "leader")
    loop.watch(keys.alive("orchestrator"), "orchestrator")
    loop.on_liveliness = node.on_liveliness
    node.start = time.monotonic()
    ticks = node.ticks
    # recording: the run has joined (an event for the log; nobody acts on it)
    node.send(
        "event",
        0,
        Event(0, node._seq("event"), "join", followers=tuple(sorted(node.hellos))).encode(),
    )
    try:
        try:
            run_ticks(node.core, node.traj, node)
        except PeerLeft as exc:
            raise RoleLost(exc.role, node.core.k) from None
        node.end_run()
    except AgentLost as exc:
        node.aborted = str(exc)
        if node.publish_state:  # recording: the last state (the truncated trajectory's last row)
            node.send_state(node.core.k)
        node.events.append(
            {"k": exc.tick, "event": "lost", "follower": exc.fid, "cause": exc.cause}
        )
        node.send(
            "event",
            0,
            Event(
                exc.tick, node._seq("event"), "abort", follower=exc.fid, cause=exc.cause
            ).encode(),
        )
        print(
            f'{PROG}: {exc}; aborting the run (on_agent_loss = "abort")',
            file=sys.stderr,
            flush=True,
        )
        return EXIT_AGENT_LOST
    except PathFailed as exc:
        node.aborted = str(exc)
        if node.publish_state:  # recording
            node.send_state(node.core.k)
        node.send(
            "event",
            0,
            Event(
                exc.tick,
                node._seq("event"),
                "abort",
                receiver=exc.receiver,
                senders=tuple(exc.senders),
                cause=str(exc),
            ).encode(),
        )
        print(f"{PROG}: {exc}; stopping", file=sys.stderr, flush=True)
        return 1
    except Conflicting as exc:
        node.aborted = str(exc)
        if node.publish_state:  # recording
            node.send_state(node.core.k)
        node.send(
            "event",
            0,
            Event(node.core.k, node._seq("event"), "abort", cause=str(exc)).encode(),
        )
        print(f"{PROG}: {exc}; stopping", file=sys.stderr, flush=True)
        return 1
    except RoleLost as exc:
        node.aborted = str(exc)
        if node.publish_state:  # recording
            node.send_state(node.core.k)
        node.send(
            "event",
            0,
            Event(exc.tick, node._seq("event"), "abort", role=exc.role, cause=str(exc)).encode(),
        )
        print(f"{PROG}: {exc}; stopping", file=sys.stderr, flush=True)
        return 1
    loop.unwatch()  # from here on, processes leaving is the normal end
    loop.on_liveliness = None
    node.wall_s = wall = time.monotonic() - node.start
    node.send("progress", 0, Progress(node.core.k, node._seq("progress"), ticks, wall).encode())
    expected = {f"agent/{i}" for i in scenario.ids if node.core.active[i - 1]} | {"leader"}

    def no_byes() -> None:
        missing = sorted(expected - set(node.byes))
        print(
            f"{PROG}: no final counters from {', '.join(missing)} within {BYE_WAIT_S:g} s",
            file=sys.stderr,
            flush=True,
        )
        expected.clear()

    loop.run_until(
        lambda: expected <= set(node.byes),
        BYE_WAIT_S,
        "every process's final counters",
        on_timeout=no_byes,
    )
    return 0


def apply_process_faults(node: WorldNode, loop: NodeLoop, args: argparse.Namespace) -> None:
    """Execute the kill / freeze / restart faults due at this tick, through the orchestrator.

    The world waits for the orchestrator to confirm each one before it publishes the tick, so
    the fault acts at exactly this tick (``docs/faults.md``); a restart also waits for the new
    process's hello.
    """
    core = node.core
    for action in core.links.faults.process_actions(core.k):
        fid = action.fid
        if action.role == "agent" and fid is not None:
            if action.kind in ("kill", "freeze") and not core.active[fid - 1]:
                continue
            if action.kind == "restart" and core.active[fid - 1]:
                continue
        node.fault_done.clear()
        if action.role == "agent" and fid is not None and action.kind in ("kill", "freeze"):
            node.faulted[fid] = (
                "killed (fault)"
                if action.kind == "kill"
                else f"no control within the {node.scenario.run.loss_deadline_s:g} s deadline "
                "(frozen, fault)"
            )
        node.request_fault(action.kind, action.role, fid, action.duration)
        if action.role == "world":
            if action.kind == "kill":
                # this process's own death, at this tick: it waits for the orchestrator's
                # SIGKILL rather than run on (a short run would otherwise end first, exit 0)
                loop.run_until(
                    lambda: False,
                    FAULT_CONFIRM_S,
                    "the orchestrator's kill of this world process",
                    on_timeout=partial(_no_confirmation, action.kind, action.role, None),
                )
            continue  # a freeze: the orchestrator stops it; nothing to wait for here
        what = (
            f"the orchestrator's confirmation of the {action.kind} of {action.role} {fid or ''}"
        ).rstrip()
        loop.run_until(
            lambda: bool(node.fault_done),
            FAULT_CONFIRM_S,
            what,
            on_timeout=partial(_no_confirmation, action.kind, action.role, action.fid),
        )
        done = node.fault_done[0]
        if not done.ok:
            print(
                f"{PROG}: fault {action.kind} of {action.role} {fid or ''} at tick {core.k} not "
                f"done: {done.detail}",
                file=sys.stderr,
                flush=True,
            )
            continue
        if action.role == "agent" and fid is not None:
            if action.kind == "kill" and core.active[fid - 1]:
                node.lose(fid, "killed (fault)")
            elif action.kind == "restart":
                loop.run_until(
                    partial(_said_hello, node, fid),
                    args.join_timeout,
                    f"the hello of restarted follower {fid}",
                    on_timeout=partial(_no_rejoin, fid, args.join_timeout),
                )


def _no_confirmation(kind: str, role: str, fid: int | None) -> None:
    raise RoleLost(
        "orchestrator",
        -1,
        f"no confirmation of the {kind} of {role} {fid or ''} within {FAULT_CONFIRM_S:g} s",
    )


def _said_hello(node: WorldNode, fid: int) -> bool:
    """Whether restarted follower ``fid`` has said hello (its rejoin waits for the next tick)."""
    return fid in node.pending_rejoin


def _no_rejoin(fid: int, timeout: float) -> None:
    raise JoinTimeout(f"restarted follower {fid} did not say hello within {timeout:g} s")
