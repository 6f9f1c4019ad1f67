"""A recorded run in one process, over fakes for the transport: the world's node and its outlets
(``world/process.py: Outlets``, the relay to the recorder included), the leader's and every
follower's node, and the recorder's core writing a real MCAP file. Nothing is started and no
Zenoh session is opened: a fake session hands each publisher's puts to whoever subscribes to
that key, as the run's processes would get them.

It is how ``tests/test_memory.py`` holds the world's and the recorder's memory over tens of
thousands of ticks (docs/benchmarks.md, "Memory over a long run").
"""

from __future__ import annotations

import argparse
import collections
from collections.abc import Callable
from pathlib import Path
from typing import Any

from formation.agent.core import AgentCore
from formation.agent.process import AgentNode
from formation.contract.keys import Keys
from formation.contract.scenario import Scenario
from formation.contract.segments import SplitRule
from formation.contract.trajectory_stream import TrajectoryStream
from formation.leader.core import LeaderCore
from formation.leader.process import LeaderNode
from formation.recorder.core import RecorderCore
from formation.recorder.process import DIRECT_KEYS
from formation.world.node import WorldNode
from formation.world.process import Outlets
from formation.world.tick import run_ticks


class _Publisher:
    def __init__(self, key: str, route: Callable[[str, bytes], None]) -> None:
        self.key, self.route = key, route

    def put(self, payload: bytes) -> None:
        self.route(self.key, payload)


class FakeSession:
    """What ``transport.session.declare_publisher`` calls: publishers whose puts go to
    ``route(key, payload)``."""

    def __init__(self, route: Callable[[str, bytes], None]) -> None:
        self.route = route

    def declare_publisher(self, key: str, **_options: Any) -> _Publisher:
        return _Publisher(key, self.route)


class InProcessWorld(WorldNode):
    """A WorldNode whose followers answer through ``deliver``; ``after_tick(k)`` after each."""

    deliver: Callable[[], None]
    after_tick: Callable[[int], None] = staticmethod(lambda k: None)  # type: ignore[assignment]

    def wait_for_answers(self) -> None:
        self.deliver()
        assert self.tick_complete, f"tick {self.core.k}: not every answer came"

    def end_tick(self, k: int) -> None:
        self.after_tick(k)


class InProcessRun:
    """The world, the leader, the followers and (``record``: a path) the recorder of one run, in
    this process. ``trajectory``: where the world streams its trajectory (None: it keeps only
    the rows it has not written yet, and writes none). ``split``: the recorder's split rule
    (None: its default)."""

    def __init__(
        self,
        scenario: Scenario,
        record: Path | None,
        trajectory: Path | None = None,
        split: SplitRule | None = None,
    ) -> None:
        self.scenario = sc = scenario
        self.keys = keys = Keys("memory-00000000")
        self.to_world: collections.deque[tuple[str, int, bytes]] = collections.deque()
        self.to_leader: collections.deque[bytes] = collections.deque()
        self.to_agent: dict[int, collections.deque[tuple[str, int, bytes]]] = {
            i: collections.deque() for i in sc.ids
        }
        self.recorder = (
            None
            if record is None
            else RecorderCore(keys, sc, out=record, live=None, scene=None, split=split)
        )
        self.recorded_keys = {keys.at(rel) for rel in DIRECT_KEYS if "*" not in rel}
        self.recorded_keys.add(keys.world_relay)
        args = argparse.Namespace(publish_state=record is not None, relay=record is not None)
        self.outlets = Outlets(FakeSession(self._route), keys, sc.ids, args)  # type: ignore[arg-type]
        stream = TrajectoryStream(trajectory, sc.run.ticks, sc.n, sc.dim, sc.topology.edges)
        self.world = InProcessWorld(sc, self.outlets.send, stream)
        self.world.publish_state = record is not None
        self.world.deliver = self.deliver
        self.outlets.node = self.world
        self.leader = LeaderNode(
            LeaderCore(sc), sc.run.ticks, lambda b: self.to_world.append(("leader", 0, b))
        )
        self.agents = [
            AgentNode(AgentCore(sc, i), self._to_world_from(i), self._to_neighbours_of(i))
            for i in sc.ids
        ]

    def _to_world_from(self, fid: int) -> Callable[[bytes], None]:
        return lambda b: self.to_world.append(("out", fid, b))

    def _to_neighbours_of(self, fid: int) -> Callable[[bytes], None]:
        neighbours = self.scenario.topology.neighbours(fid)

        def put(b: bytes) -> None:
            for j in neighbours:
                self.to_agent[j].append(("nbr", fid, b))

        return put

    def _route(self, key: str, payload: bytes) -> None:
        """A put of the world's: to the followers, the leader and the recorder that subscribe."""
        keys = self.keys
        if key == keys.world_clock:
            self.to_leader.append(payload)
        elif key == keys.events:
            for q in self.to_agent.values():
                q.append(("event", 0, payload))
        elif key.startswith(keys.at("world/to/")):
            self.to_agent[int(key.rsplit("/", 1)[1])].append(("inbox", 0, payload))
        if self.recorder is not None and key in self.recorded_keys:
            self.recorder.on_sample(key, payload)

    def deliver(self) -> None:
        """Every queue run dry (the world's process copies what it receives for the relay)."""
        keys, world, outlets = self.keys, self.world, self.outlets
        while self.to_world or self.to_leader or any(self.to_agent.values()):
            while self.to_leader:
                self.leader.on_clock(self.to_leader.popleft())
            for i, box in self.to_agent.items():
                agent = self.agents[i - 1]
                while box:
                    kind, key_id, payload = box.popleft()
                    if kind == "nbr":
                        agent.on_nbr(key_id, payload)
                    elif kind == "inbox":
                        agent.on_inbox(payload)
                    else:
                        agent.on_event(payload)
            while self.to_world:
                kind, fid, payload = self.to_world.popleft()
                if kind == "out":
                    outlets.copy(keys.agent_out(fid), payload)
                    world.on_out(fid, payload)
                else:
                    outlets.copy(keys.leader_state, payload)
                    world.on_leader(payload)

    def run(self, after_tick: Callable[[int], None] | None = None) -> dict[str, Any] | None:
        """Join, every tick, the end; the recorder's summary (None: not recorded). The world's
        trajectory file is closed (complete)."""
        world = self.world
        if after_tick is not None:
            world.after_tick = after_tick  # type: ignore[method-assign]
        for agent in self.agents:
            agent.hello()
        self.leader.send_state()
        self.deliver()
        assert world.joined
        run_ticks(world.core, world.traj, world)
        world.end_run()
        self.deliver()
        self.outlets.flush()
        world.traj.close(world.core.k + 1)
        return None if self.recorder is None else self.recorder.finish()
