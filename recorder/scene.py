"""Foxglove scenes of a run: the swarm in 3-D (2-D scenarios at z = 0), built from world states.

Topics (Foxglove-typed, protobuf; the schemas are foxglove-sdk's descriptors, written into the
file by ``recorder/core.py``; only when foxglove-sdk is installed):

* ``/scene/swarm`` (``foxglove.SceneUpdate``): one entity ``follower/<i>`` per follower (a sphere
  of diameter 2r, blue; grey while lost; its id as a label), the entity ``leader`` (the virtual
  leader, gold), and the entity ``links``: every graph link as a line coloured by its state:
  green while up with d < R_t, orange while up inside the CP band R_t <= d < R_out, red (thin)
  while down (out of range, a link fault, or an endpoint lost);
* ``/scene/shells`` (``foxglove.SceneUpdate``): translucent spheres of radius r_out (the safe
  distance) and R_out (the communication range) around every follower; toggle the topic in the
  3D panel;
* ``/events`` (``foxglove.Log``): joins, losses, rejoins, faults, the end (stamped with their
  simulated time, as every message; the text says the tick, the simulated time and the wall
  clock when the recorder got it).

Frames are logged at least :data:`SCENE_FPS` times per simulated second (every ``stride`` ticks,
and the last tick), with ``log_time`` = simulated time (one clock). ``docs/logs.md`` says how to
look at them.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any

import numpy as np

from formation.contract.geometry import pair_lengths
from formation.contract.messages.recording import WorldState
from formation.contract.scenario import Scenario

if TYPE_CHECKING:
    from foxglove.messages import LinePrimitive, Log, Pose, SceneUpdate, Timestamp

SCENE_FPS = 30.0  # frames per simulated second, at least (every 3rd tick at dt = 0.01: 33 a second)
SWARM_TOPIC = "/scene/swarm"
SHELLS_TOPIC = "/scene/shells"
EVENTS_TOPIC = "/events"
FRAME_ID = "world"

# Link colours (r, g, b, a).
UP_COLOUR = (0.15, 0.75, 0.25, 1.0)
BAND_COLOUR = (1.0, 0.6, 0.0, 1.0)
DOWN_COLOUR = (0.9, 0.1, 0.1, 0.8)
FOLLOWER_COLOUR = (0.2, 0.45, 0.95, 1.0)
LOST_COLOUR = (0.55, 0.55, 0.55, 0.6)
LEADER_COLOUR = (0.95, 0.75, 0.1, 1.0)


def stride_for(dt: float, fps: float = SCENE_FPS) -> int:
    """Ticks between two scene frames so that there are at least ``fps`` frames per simulated
    second (or one every tick when ticks are longer than 1/fps)."""
    return max(1, int(1.0 / (fps * dt) + 1e-9))


def timestamp(ns: int) -> Timestamp:
    from foxglove.messages import Timestamp

    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


class SceneBuilder:
    """Builds the Foxglove messages of a run from its world states (no I/O)."""

    def __init__(self, scenario: Scenario) -> None:
        from foxglove import messages as fm

        self.fm = fm
        self.scenario = scenario
        self.n = scenario.n
        self.dim = scenario.dim
        law = scenario.law
        self.r = law.r
        self.r_out = law.r_out
        self.R_t = law.R_t
        self.R_out = law.R_out
        self.stride = stride_for(scenario.run.dt)
        self.edges = np.array(scenario.topology.edges, dtype=np.intp).reshape(-1, 2) - 1
        c = fm.Color
        self.colours = {
            "up": c(r=UP_COLOUR[0], g=UP_COLOUR[1], b=UP_COLOUR[2], a=UP_COLOUR[3]),
            "band": c(r=BAND_COLOUR[0], g=BAND_COLOUR[1], b=BAND_COLOUR[2], a=BAND_COLOUR[3]),
            "down": c(r=DOWN_COLOUR[0], g=DOWN_COLOUR[1], b=DOWN_COLOUR[2], a=DOWN_COLOUR[3]),
            "follower": c(
                r=FOLLOWER_COLOUR[0],
                g=FOLLOWER_COLOUR[1],
                b=FOLLOWER_COLOUR[2],
                a=FOLLOWER_COLOUR[3],
            ),
            "lost": c(r=LOST_COLOUR[0], g=LOST_COLOUR[1], b=LOST_COLOUR[2], a=LOST_COLOUR[3]),
            "leader": c(
                r=LEADER_COLOUR[0], g=LEADER_COLOUR[1], b=LEADER_COLOUR[2], a=LEADER_COLOUR[3]
            ),
            "text": c(r=1.0, g=1.0, b=1.0, a=1.0),
            "shell_in": c(r=1.0, g=0.3, b=0.3, a=0.12),
            "shell_out": c(r=0.3, g=0.6, b=1.0, a=0.04),
        }
        self.identity = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        d = 2.0 * self.r
        self.body_size = fm.Vector3(x=d, y=d, z=d)
        self.leader_size = fm.Vector3(x=0.8 * d, y=0.8 * d, z=0.8 * d)
        self.shell_in = fm.Vector3(x=2 * self.r_out, y=2 * self.r_out, z=2 * self.r_out)
        self.shell_out = fm.Vector3(x=2 * self.R_out, y=2 * self.R_out, z=2 * self.R_out)
        self.zero = fm.Vector3(x=0.0, y=0.0, z=0.0)
        self.origin = fm.Pose(position=self.zero, orientation=self.identity)

    def wants(self, k: int, last: bool = False) -> bool:
        """Whether tick k gets a scene frame."""
        return last or k % self.stride == 0

    def _xyz(self, row: np.ndarray) -> tuple[float, float, float]:
        return (float(row[0]), float(row[1]), float(row[2]) if self.dim == 3 else 0.0)

    def _points(self, p: np.ndarray) -> list[list[float]]:
        """Rows of p as [x, y, z] Python floats (z = 0 in 2-D), converted once per frame."""
        if self.dim == 2:
            p = np.column_stack([p, np.zeros(p.shape[0])])
        return p.tolist()

    def _pose(self, row: np.ndarray) -> Pose:
        x, y, z = self._xyz(row)
        return self.fm.Pose(position=self.fm.Vector3(x=x, y=y, z=z), orientation=self.identity)

    def _label_pose(self, row: np.ndarray) -> Pose:
        x, y, z = self._xyz(row)
        return self.fm.Pose(
            position=self.fm.Vector3(x=x, y=y, z=z + 1.6 * self.r), orientation=self.identity
        )

    def swarm(self, st: WorldState, log_ns: int) -> SceneUpdate:
        """The SceneUpdate of one tick: followers, leader, links."""
        fm = self.fm
        ts = timestamp(log_ns)
        pts = self._points(st.p)
        lift = 1.6 * self.r
        entities = []
        for i, (x, y, z) in enumerate(pts):
            active = bool(st.active[i])
            pose = fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=self.identity)
            label_pose = fm.Pose(
                position=fm.Vector3(x=x, y=y, z=z + lift), orientation=self.identity
            )
            entities.append(
                fm.SceneEntity(
                    timestamp=ts,
                    frame_id=FRAME_ID,
                    id=f"follower/{i + 1}",
                    spheres=[
                        fm.SpherePrimitive(
                            pose=pose,
                            size=self.body_size,
                            color=self.colours["follower" if active else "lost"],
                        )
                    ],
                    texts=[
                        fm.TextPrimitive(
                            pose=label_pose,
                            billboard=True,
                            font_size=14.0,
                            scale_invariant=True,
                            color=self.colours["text"],
                            text=str(i + 1) if active else f"{i + 1} (lost)",
                        )
                    ],
                )
            )
        entities.append(
            fm.SceneEntity(
                timestamp=ts,
                frame_id=FRAME_ID,
                id="leader",
                spheres=[
                    fm.SpherePrimitive(
                        pose=self._pose(st.p0), size=self.leader_size, color=self.colours["leader"]
                    )
                ],
                texts=[
                    fm.TextPrimitive(
                        pose=self._label_pose(st.p0),
                        billboard=True,
                        font_size=14.0,
                        scale_invariant=True,
                        color=self.colours["leader"],
                        text="leader",
                    )
                ],
            )
        )
        lines = self._links(st, pts)
        if lines:
            entities.append(
                fm.SceneEntity(timestamp=ts, frame_id=FRAME_ID, id="links", lines=lines)
            )
        return fm.SceneUpdate(entities=entities)

    def _links(self, st: WorldState, pts: list[list[float]]) -> list[LinePrimitive]:
        """Up to three LINE_LIST primitives: links up, up inside the CP band, down."""
        fm = self.fm
        if not len(self.edges):
            return []
        a, b = self.edges[:, 0], self.edges[:, 1]
        dist = pair_lengths(st.p, a, b)
        down = st.link_state != 0
        band = ~down & (dist >= self.R_t)
        up = ~down & ~band
        out = []
        point = fm.Point3
        for mask, colour, thickness in (
            (up, "up", 0.25),
            (band, "band", 0.35),
            (down, "down", 0.12),
        ):
            idx = np.flatnonzero(mask).tolist()
            if not idx:
                continue
            line = []
            for e in idx:
                for x, y, z in (pts[a[e]], pts[b[e]]):
                    line.append(point(x=x, y=y, z=z))
            out.append(
                fm.LinePrimitive(
                    type=fm.LinePrimitiveLineType.LineList,
                    pose=self.origin,
                    thickness=thickness,
                    scale_invariant=False,
                    points=line,
                    color=self.colours[colour],
                )
            )
        return out

    def shells(self, st: WorldState, log_ns: int) -> SceneUpdate:
        """Translucent r_out and R_out shells around every active follower."""
        fm = self.fm
        ts = timestamp(log_ns)
        entities = []
        for i, (x, y, z) in enumerate(self._points(st.p)):
            spheres = []
            if st.active[i]:
                pose = fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=self.identity)
                spheres = [
                    fm.SpherePrimitive(
                        pose=pose, size=self.shell_in, color=self.colours["shell_in"]
                    ),
                    fm.SpherePrimitive(
                        pose=pose, size=self.shell_out, color=self.colours["shell_out"]
                    ),
                ]
            entities.append(
                fm.SceneEntity(
                    timestamp=ts, frame_id=FRAME_ID, id=f"shells/{i + 1}", spheres=spheres
                )
            )
        return fm.SceneUpdate(entities=entities)

    def event_log(self, event: dict[str, Any], log_ns: int, wall_ns: int | None = None) -> Log:
        """A foxglove.Log line for one event message of the run. Its ``timestamp`` is the
        message's log time, simulated time from 0 (log format 2: one clock for the timeline and
        the Log panel); the text names the tick, the simulated time and, given ``wall_ns``, the
        wall clock (UTC) when the recorder got it."""
        fm = self.fm
        name = str(event.get("event", "?"))
        level = {"lost": fm.LogLevel.Warning, "abort": fm.LogLevel.Error}.get(
            name, fm.LogLevel.Info
        )
        skip = ("ver", "type", "k", "seq", "src", "event")
        details = ", ".join(f"{k}={v}" for k, v in event.items() if k not in skip)
        text = f"tick {event.get('k')} (t = {log_ns / 1e9:g} s): {name}" + (
            f" ({details})" if details else ""
        )
        if wall_ns is not None:
            wall = datetime.fromtimestamp(wall_ns / 1e9, UTC).strftime("%Y-%m-%dT%H:%M:%S.%f")
            text += f" [wall {wall[:-3]}Z]"
        return fm.Log(
            timestamp=timestamp(log_ns),
            level=level,
            message=text,
            name=str(event.get("src", "world")),
        )
