"""``formation run``: the orchestrator of a distributed run.

It opens its listen endpoint, serves the scenario, starts the world, the leader and N
followers as separate OS processes (all at once: a follower retries the world's endpoint until it
listens), waits for all of them to join, follows the run, collects the world's result and stops
everything. The processes form a star (``orchestrator/placement.py``): the followers and the
leader link to the orchestrator and to the world only. See ``docs/architecture.md``.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import signal
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from formation.contract.errors import RunFailed
from formation.contract.hosts import Placement
from formation.contract.keys import BUILDS, FAULT_DONE, Keys
from formation.contract.messages import control
from formation.contract.messages.wire import MessageError
from formation.contract.scenario import Scenario
from formation.contract.trajectory import Trajectory
from formation.orchestrator.launch import Child, Launcher
from formation.orchestrator.placement import announce_manual, join_deadline, plan_network
from formation.orchestrator.versions import ALLOWED, REFUSED, REPORTED, BuildCheck
from formation.transport.diagnosis import refused_connections
from formation.transport.events import EventQueue, JoinTimeout, track_liveliness
from formation.transport.options import ZenohOptions
from formation.transport.runtime import (
    StopRequested,
    heartbeat_deadline,
)
from formation.transport.session import declare_publisher, declare_token, open_session

Progress = Callable[[int, int], None]
OLDER_GRACE_S = 2.0  # how long a refused older build has to exit, so the run can name it
# a follower's join failure for neighbours not in view (agent/process.py, wait_for_world_and_neighbours)
NEIGHBOURS_UNSEEN = re.compile(
    r"cannot hear each other: no token of neighbours? (\d+(?:, \d+)*) in view"
)


@dataclass
class DistributedOutcome:
    trajectory: Trajectory
    info: dict[str, Any] = field(default_factory=dict)


def make_run_id(name: str) -> str:
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in name)[:40]
    return f"{safe}-{uuid.uuid4().hex[:8]}"


def run_distributed(
    scenario: Scenario,
    zenoh: ZenohOptions | None = None,
    progress: Progress | None = None,
    run_id: str | None = None,
    join_timeout_s: float | None = None,
    work_dir: Path | None = None,
    on_started: Callable[[list[int], Keys], None] | None = None,
    on_running: Callable[[Keys, float], None] | None = None,
    recording: Any = None,
    placement: Placement | None = None,
    manual: Sequence[int] = (),
    allow_version_mismatch: bool = False,
) -> DistributedOutcome:
    """Run the scenario as separate processes over Zenoh and return the world's trajectory.

    ``zenoh`` given with its own ``listen``/``connect`` endpoints is passed through (multi-host);
    by default the orchestrator listens on a free port of 127.0.0.1, the world on another, and every
    other child connects to both (a star, gossip off: ``orchestrator/placement.py``).
    ``on_started(pids, keys)`` is called once the children are started (tests use it), and
    ``on_running(keys, startup_s)`` once the world has started tick 0.
    ``recording`` (an ``orchestrator.recording.RecordOptions``) records the run and/or shows it live.
    Every process's build is checked when it joins (``orchestrator/versions.py``): sources that
    differ from the orchestrator's stop the run with exit code 3, unless ``allow_version_mismatch``.
    """
    zenoh = zenoh or ZenohOptions()
    if zenoh.lease_ms is None:
        # Set the Zenoh lease to match the loss deadline, so a frozen or cut-off process is
        # noticed within the deadline (docs/faults.md).
        zenoh = dataclasses.replace(zenoh, lease_ms=int(scenario.run.loss_deadline_s * 1000))
    keys = Keys(run_id or make_run_id(scenario.name))
    recorded = recording is not None and recording.active
    plan = plan_network(
        zenoh,
        placement if placement is not None else scenario.placement,
        tuple(manual),
        recorder=recorded,
        followers=scenario.ids,
        edges=scenario.topology.edges,
    )
    join_timeout = join_deadline(
        join_timeout_s,
        scenario.run.join_timeout_s,
        "join_timeout_s" in (scenario.raw.get("run") or {}),
        plan.manual,
    )
    own = plan.own
    tmp = (
        Path(tempfile.mkdtemp(prefix=f"formation-{keys.run_id}-")) if work_dir is None else work_dir
    )
    inbox = EventQueue()
    # SIGTERM ends the run like Ctrl-C (only the main thread may set handlers; from another
    # thread, e.g. two runs at once in a notebook, the caller's handling stays as it is).
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_stop) if main_thread else None
    # the children's logs: in the run's directory when it is recorded (runs/<run>/logs/), else in the
    # temporary directory, which is kept when the run fails (its path is in the error)
    logs = (recording.path.parent if recorded and recording.path is not None else tmp) / "logs"
    launcher = Launcher(
        logs, on_exit=lambda c, code: inbox.push("exit", c.name, str(code).encode())
    )
    ok = False
    try:
        with open_session(own) as session:
            payload = control.ScenarioReply(scenario.source, dict(scenario.raw)).encode()
            check = BuildCheck(
                keys.run_id,
                keys.scenario,
                payload,
                lambda r: plan.where(r.role, r.follower, r.host),
                inbox.push,
                allow_version_mismatch,
            )
            queryable = session.declare_queryable(keys.scenario, check.on_query)
            live = session.liveliness().declare_subscriber(
                keys.alive_all, inbox.liveliness_callback("alive"), history=True
            )
            prog_sub = session.declare_subscriber(keys.world_progress, inbox.callback("progress"))
            fault_sub = session.declare_subscriber(keys.fault_request, inbox.callback("fault"))
            beat_sub = session.declare_subscriber(keys.heartbeat_all, inbox.callback("heartbeat"))
            fault_pub = session.declare_publisher(keys.fault_done)
            # recording: with a recorder, the orchestrator's token (which every other process waits
            # for before it can publish anything) comes only once the recorder listens
            rec_mod = rec = None
            world_extra: list[str] = []
            if recording is not None and recording.speed:  # --speed / --realtime: the world waits
                world_extra += ["--pace", repr(recording.speed)]
            if recording is not None and recording.active:
                from formation.orchestrator import recording as rec_mod

                rec_bye = declare_publisher(session, keys.bye("orchestrator"))
                builds_pub = declare_publisher(
                    session, keys.builds
                )  # every process's build, for the log
                world_extra += ["--publish-state"] + ([] if recording.direct else ["--relay"])
            token = None if rec_mod else declare_token(session, keys.alive("orchestrator"))
            base = ["--run", keys.run_id, "--join-timeout", f"{join_timeout:g}"]
            if (
                rec_mod is not None
            ):  # recording: every process waits for the recorder before it publishes
                base.append("--wait-recorder")

            def args_of(role: str, fid: int | None = None) -> list[str]:
                return [*base, *plan.options(role, fid).as_args()]

            common = args_of("leader")
            launcher.open_masters(
                [plan.host("leader"), *(plan.host("agent", i) for i in scenario.ids)], keys.run_id
            )
            spawn_start = time.monotonic()
            world = launcher.spawn(
                "world", [*args_of("world"), "--result", str(tmp / "result"), *world_extra]
            )
            launcher.spawn("leader", common, host=plan.host("leader"))
            for i in scenario.ids:
                if i not in plan.manual:
                    launcher.spawn(
                        "agent",
                        [*args_of("agent", i), "--id", str(i)],
                        fid=i,
                        host=plan.host("agent", i),
                    )
            announce_manual(
                plan, keys.run_id, join_timeout, ("--wait-recorder",) if rec_mod is not None else ()
            )
            if rec_mod is not None:  # recording
                rec_args, rec_summary = rec_mod.recorder_args(
                    keys, scenario, recording, tmp, plan.options("recorder").as_args(), join_timeout
                )
                rec = launcher.spawn(rec_mod.MODULE, rec_args)
                rec_mod.wait_ready(inbox, keys, rec, join_timeout)
                token = declare_token(session, keys.alive("orchestrator"))
            if on_started is not None:
                on_started([c.popen.pid for c in launcher.children if c is not rec], keys)
            injector = FaultInjector(
                launcher,
                fault_pub.put,
                lambda i: [*args_of("agent", i), "--id", str(i), "--rejoin"],
                lambda i: plan.host("agent", i),
            )
            follower = RunFollower(
                inbox, keys, scenario, launcher, world, progress, plan.connect, injector
            )
            if on_running is not None:
                follower.on_tick0 = lambda: on_running(keys, time.monotonic() - spawn_start)
            follower.listen = (*plan.own.listen, *plan.world_listen, *plan.recorder_listen)
            if rec is not None:  # recording: its heartbeat is watched too (record.on_stall)
                follower.recorder = (rec.name, recording.path)
            follower.wait_joined(join_timeout)
            if rec_mod is not None:  # recording: every process's build into the log's metadata
                follower.on_build = lambda: builds_pub.put(
                    control.Builds(0, follower.builds_sent, check.snapshot()).encode()
                )
                follower.publish_builds()
            follower.wait_world()
            info = dict(follower.info)
            info["startup_s"] = (
                round(follower.tick0_at - spawn_start, 4) if follower.tick0_at else None
            )
            result_dir = tmp / "result"
            info.update(json.loads((result_dir / "result.json").read_text()))
            traj = Trajectory.load(result_dir / "result.npz")
            if (
                rec_mod is not None and rec is not None
            ):  # recording: the orchestrator's bye, then the counts
                rec_bye.put(
                    control.Bye(
                        max(follower.last_tick, 0),
                        0,
                        "orchestrator",
                        {
                            "sent_by_key": {
                                FAULT_DONE: injector.seq,
                                BUILDS: follower.builds_sent,
                            }
                        },
                    ).encode()
                )
                info.update(rec_mod.collect(follower, rec.name, rec_summary, recording))
            follower.wait_others(3.0)
            injector.cancel()
            # Every child as the launcher reaped it: pid and exit status (-9: SIGKILL; None: still
            # running, stopped below). Seen from outside the run's own bookkeeping (docs/faults.md).
            info["processes"] = {
                c.name: {"pid": c.popen.pid, "exit": follower.exited.get(c.name)}
                for c in launcher.children
            }
            del token, prog_sub, fault_sub, fault_pub, live, queryable, beat_sub
        ok = True
        info["logs"] = (
            str(logs) if logs.parent != tmp or work_dir is not None else None
        )  # None: deleted
        return DistributedOutcome(trajectory=traj, info=info)
    except (
        BaseException
    ) as exc:  # a failure, an interrupt: the children's logs are kept, and said where
        exc.logs = str(logs)  # type: ignore[attr-defined]
        raise
    finally:
        launcher.stop_all()
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
        if ok and work_dir is None:
            shutil.rmtree(tmp, ignore_errors=True)


def _raise_stop(signum: int, frame: Any) -> None:
    raise StopRequested(143)


class RunFollower:
    """Follows a run from the orchestrator's inbox: joins, progress, exits of children."""

    def __init__(
        self,
        inbox: EventQueue,
        keys: Keys,
        scenario: Scenario,
        launcher: Launcher,
        world: Child,
        progress: Progress | None,
        endpoints: str,
        injector: FaultInjector | None = None,
    ) -> None:
        self.injector = injector
        self.inbox = inbox
        self.keys = keys
        self.scenario = scenario
        self.launcher = launcher
        self.world = world
        self.progress = progress
        self.endpoints = endpoints
        self.present: set[str] = set()
        self.ever_present: set[str] = set()  # every token seen at least once
        self.waited_for: dict[
            str, tuple[int, ...]
        ] = {}  # follower -> the absent neighbours it gave up on
        self.exited: dict[str, int] = {}
        self.tick0_at: float | None = None
        self.last_tick = -1
        self.info: dict[str, Any] = {}
        self.on_tick0: Callable[[], None] | None = None
        self.listen: tuple[
            str, ...
        ] = ()  # the run's listen endpoints on this host (the refusal hint)
        self.on_build: Callable[[], None] | None = (
            None  # recording: publish the builds (after the join)
        )
        self.builds_sent = 0
        self.older_refused: tuple[float, str] | None = (
            None  # a query without a version: when, the line
        )
        self.heartbeat_at: dict[
            str, tuple[float, int]
        ] = {}  # role -> (when, its tick) of its last heartbeat
        self.recorder: tuple[str, Path | None] | None = (
            None  # recording: the recorder's name and log
        )
        self.recorder_stalled: str | None = (
            None  # recording: why, once its heartbeat stopped (on_stall)
        )

    def expected(self) -> dict[str, str]:
        out = {self.keys.alive("world"): "world", self.keys.alive("leader"): "leader"}
        for i in self.scenario.ids:
            out[self.keys.alive("agent", i)] = f"agent {i}"
        return out

    def handle(self, item: tuple[str, str, bytes]) -> None:
        tag, key, payload = item
        if tag == "alive":
            track_liveliness(item, self.present)
            self.ever_present |= self.present
        elif tag == "exit":
            self.exited[key] = int(payload)
        elif tag == "fault" and self.injector is not None:
            self.injector.execute(payload)
        elif tag in (REFUSED, ALLOWED, REPORTED):
            self._on_build(tag, key, payload.decode(errors="replace"))
        elif tag == "heartbeat":
            try:
                beat = control.Heartbeat.decode(payload)
            except MessageError:
                return
            self.heartbeat_at[beat.src] = (time.monotonic(), beat.k)
        elif tag == "progress":
            try:
                msg = control.Progress.decode(payload)
            except MessageError:
                return
            if self.tick0_at is None:
                self.tick0_at = time.monotonic()
                if self.on_tick0 is not None:
                    self.on_tick0()
            self.last_tick = msg.k
            if self.progress is not None:
                self.progress(msg.k, msg.ticks)

    def _on_build(self, tag: str, name: str, line: str) -> None:
        """A process's build, checked by the orchestrator's BuildCheck (orchestrator/versions.py)."""
        if tag == REFUSED and name:
            raise RunFailed(line, JoinTimeout.exit_code)
        if tag == REFUSED:  # an older build, which does not say who it is: named by its exit, below
            self.older_refused = self.older_refused or (time.monotonic(), line)
        elif tag == ALLOWED:
            print(
                f"formation run: warning (--allow-version-mismatch): {line}",
                file=sys.stderr,
                flush=True,
            )
        else:
            self.publish_builds()

    def publish_builds(self) -> None:
        if self.on_build is not None:
            self.on_build()
            self.builds_sent += 1

    def _older_build(self) -> None:
        """Stop the run for a refused older build: named by the child that exited since (it
        fails on the refusal), or, after OLDER_GRACE_S, by who has not joined."""
        assert self.older_refused is not None
        at, line = self.older_refused
        for name, code in self.exited.items():
            child = next(c for c in self.launcher.children if c.name == name)
            if code != 0 and not child.expected_exit:
                raise RunFailed(f"{name} {child.where} was refused: {line}", JoinTimeout.exit_code)
        if time.monotonic() - at >= OLDER_GRACE_S:
            missing = [n for key, n in self.expected().items() if key not in self.present]
            raise RunFailed(
                f"{line} (not joined: {', '.join(missing) or 'none'})", JoinTimeout.exit_code
            )

    def _child_failed(self, during: str) -> None:
        """A child exited with an error before the world finished: stop with its message (one
        that could not join first: exit 3 names its cause; the others may only have followed)."""
        for name, code in sorted(self.exited.items(), key=lambda item: item[1] != 3):
            child = next(c for c in self.launcher.children if c.name == name)
            if code != 0 and name != "world" and not child.expected_exit:
                detail = " | ".join(child.last_lines(3)) or "(no output)"
                if (
                    during == "before joining"
                    and name in self.waited_for
                    or self._waited_for_absent(name, code, detail)
                ):
                    continue  # a consequence: the neighbour it waited for never joined (wait_joined names it)
                # 3: it could not join (e.g. a neighbour's link is not up: the line names both)
                raise RunFailed(
                    f"{name} {child.where} exited with code {code} {during}: {detail}"
                    + failure_hint(child, code, detail),
                    JoinTimeout.exit_code if during == "before joining" or code == 3 else 1,
                )

    def _waited_for_absent(self, name: str, code: int, detail: str) -> bool:
        """Whether follower ``name`` exited 3 at join because neighbours that never joined the
        run at all were not in view (``agent/process.py``: "cannot hear each other: no token of
        neighbour(s) ..."): then the cause is theirs, and the run names them, not the link."""
        match = NEIGHBOURS_UNSEEN.search(detail)
        if code != JoinTimeout.exit_code or match is None or not name.startswith("agent "):
            return False
        ids = tuple(int(j) for j in match.group(1).split(", "))
        absent = tuple(j for j in ids if self.keys.alive("agent", j) not in self.ever_present)
        if not absent:
            return False
        self.waited_for[name] = absent
        return True

    def wait_joined(self, timeout_s: float) -> None:
        expected = self.expected()
        end = time.monotonic() + timeout_s
        while not set(expected) <= self.present:
            if self.older_refused is not None:
                self._older_build()
            if "world" in self.exited:
                self._world_failed()
            self._child_failed("before joining")
            wait = end - time.monotonic()
            if self.older_refused is not None:
                wait = min(wait, self.older_refused[0] + OLDER_GRACE_S - time.monotonic())
            item = self.inbox.get(wait)
            if item is None and self.older_refused is not None:
                self._older_build()
            if item is None:
                missing = [
                    self._who(name)
                    for key, name in expected.items()
                    if key not in self.present and name not in self.waited_for
                ]
                gave_up = "".join(
                    f"; {name} gave up waiting for its neighbour{'s' if len(ids) > 1 else ''} "
                    f"{', '.join(map(str, ids))}"
                    for name, ids in sorted(self.waited_for.items())
                )
                raise RunFailed(
                    f"not joined after {timeout_s:g} s: {', '.join(missing)} "
                    f"(endpoints tried: {self.endpoints})" + gave_up + self._refusals(),
                    JoinTimeout.exit_code,
                )
            self.handle(item)

    def wait_world(self) -> None:
        """Until the world exits. The world's heartbeat (and, recording, the recorder's) must come
        within ``run.loss_deadline_s``: the world stalls legitimately while it waits for a frozen
        follower's deadline or a restart, which its tick progress cannot tell from a frozen world."""
        start = time.monotonic()
        while "world" not in self.exited:
            if self.older_refused is not None:  # a restarted process of an older build
                raise RunFailed(self.older_refused[1], JoinTimeout.exit_code)
            due = self.check_heartbeats(start)
            item = self.inbox.get(due - time.monotonic())
            if item is not None:
                self.handle(item)
            if self.tick0_at is None:  # not started yet: a child that fails cannot have joined
                self._child_failed("before the run started")
            # Once it runs, a follower or leader exiting is the world's to judge (on_agent_loss).
        if self.exited["world"] != 0:
            self._world_failed()

    def silent_for(self, role: str, since: float) -> float:
        """How long ``role`` has sent no heartbeat (counted from ``since`` at the most)."""
        at = max(self.heartbeat_at.get(role, (since, -1))[0], since)
        return time.monotonic() - at

    def check_heartbeats(self, since: float) -> float:
        """Stop the run (the world) or apply ``record.on_stall`` (the recorder) when a heartbeat
        is overdue; when the next one is due at the latest."""
        deadline = heartbeat_deadline(self.scenario.run.loss_deadline_s)
        roles = ["world"] + (
            ["recorder"] if self.recorder is not None and self.recorder_stalled is None else []
        )
        due = time.monotonic() + deadline
        for role in roles:
            silent = self.silent_for(role, since)
            if silent > deadline or (
                role == "recorder" and self.recorder is not None and self.recorder[0] in self.exited
            ):  # a dead recorder: at once
                self._stalled(role, silent)
            else:
                due = min(due, time.monotonic() + deadline - silent)
        return due + 0.01

    def _stalled(self, role: str, silent: float) -> None:
        if role == "world":
            raise RunFailed(
                f"the world (pid {self.world.popen.pid}, {self.world.where}) sent no heartbeat for "
                f"{silent:.1f} s (at tick {self.last_tick}): it is frozen or stuck, or its host is cut "
                f"off (run.loss_deadline_s = {self.scenario.run.loss_deadline_s:g})",
                1,
            )
        assert self.recorder is not None
        name, path = self.recorder
        child = next(c for c in self.launcher.children if c.name == name)
        k = self.heartbeat_at.get("recorder", (0.0, 0))[1]
        why = (
            f"exited with code {self.exited[name]}"
            if name in self.exited
            else f"(pid {child.popen.pid}) sent no heartbeat for {silent:.1f} s: it is frozen or stalled"
        )
        salvage = (
            f"the log so far is salvageable: formation log recover {path} OUT"
            if path is not None
            else "the live view stopped"
        )
        policy = self.scenario.record.on_stall
        line = f"the recorder {why} (recorded up to tick {k}, the run at tick {self.last_tick})"
        if policy == "abort":
            raise RunFailed(f'{line}; stopping the run (record.on_stall = "abort"); {salvage}', 5)
        self.recorder_stalled = line
        print(
            f'formation run: {line}; the run goes on unrecorded (record.on_stall = "continue") and will '
            f"exit 5; {salvage}",
            file=sys.stderr,
            flush=True,
        )

    def _refusals(self) -> str:
        """A hint when sessions to the run's endpoints were refused meanwhile
        (transport/diagnosis.py: ``refused_connections``): a process that tried with other
        credentials."""
        refused = refused_connections(self.listen)
        if not refused:
            return ""
        peers = ", ".join(f"{n} from {peer}" for peer, n in sorted(refused.items()))
        return (
            f"; sessions to this run's endpoints were refused meanwhile ({peers}): a process with other "
            "credentials? (the --auth file, or a --tls certificate not of this run's CA; it says so itself)"
        )

    def _who(self, name: str) -> str:
        """'agent 3 on lab2 (10.0.0.2)', 'agent 5 (started by hand)', 'world': a process and where."""
        child = next((c for c in reversed(self.launcher.children) if c.name == name), None)
        if child is None:
            return f"{name} (started by hand)" if name.startswith("agent") else name
        return name if child.host is None else f"{name} {child.where}"

    def _world_failed(self) -> None:
        code = self.exited["world"]
        detail = " | ".join(self.world.last_lines(2)) or "(no output)"
        for child in self.launcher.children:
            exit_code = self.exited.get(child.name)
            if child is not self.world and exit_code not in (None, 0) and not child.expected_exit:
                detail += f" | {self._who(child.name)} exited with code {exit_code}: " + (
                    " | ".join(child.last_lines(2)) or "(no output)"
                )
        raise RunFailed(
            f"the world exited with code {code}: {detail}", code if code in (3, 4) else 1
        )

    def wait_others(self, timeout_s: float) -> None:
        names = {c.name for c in self.launcher.children}
        end = time.monotonic() + timeout_s
        while not names <= set(self.exited):
            item = self.inbox.get(end - time.monotonic())
            if item is None:
                return  # stop_all() ends whoever is left
            self.handle(item)


def failure_hint(child: Child, code: int, detail: str) -> str:
    """What a failure of a child started over SSH likely means (docs/multi-host.md)."""
    if child.host is None:
        return ""
    if code == 255:  # the OpenSSH client's own failure
        return (
            f" (ssh {child.host.ssh_target} failed: check the host's address in the inventory, that its sshd "
            "runs and that the key lets this host in without a prompt: BatchMode)"
        )
    if code == 2 and "unrecognized arguments" in detail:
        return " (the host may run an older build of formation: update its checkout)"
    if code in (2, 127) and any(
        word in detail for word in ("no such file", "No such file", "not found", "--tls", "--auth")
    ):
        return (
            " (every host needs the package at its inventory's venv or python, and the files of --tls, "
            "--auth and --zenoh-config at the same absolute path as on this host: docs/multi-host.md)"
        )
    return ""


class FaultInjector:
    """Executes the process faults the world asks for (kill, freeze, restart) and confirms them.

    The world asks at the tick the fault is due and waits for the confirmation before it
    publishes that tick, so the fault acts at exactly that tick (docs/faults.md).
    """

    def __init__(
        self,
        launcher: Launcher,
        reply: Callable[[bytes], None],
        restart_args: Callable[[int], list[str]],
        host_of: Callable[[int], Any] = lambda i: None,
    ) -> None:
        self.host_of = host_of
        self.launcher = launcher
        self.reply = reply
        self.restart_args = restart_args
        self.timers: list[threading.Timer] = []
        self.seq = 0
        self.done: list[dict[str, Any]] = []

    def execute(self, payload: bytes) -> None:
        try:
            req = control.Fault.decode(payload)
        except MessageError:
            return
        action, role, fid = req.action, req.role, req.follower
        ok, detail = True, ""
        child = self.launcher.current(role, fid if role == "agent" else None)
        if action == "restart":
            if fid is None:
                ok, detail = False, "a restart names a follower"
            else:
                self.launcher.spawn(
                    "agent", self.restart_args(fid), fid=fid, host=self.host_of(fid)
                )
        elif child is None or child.popen.poll() is not None:
            ok, detail = False, f"no live {role} {fid or ''} process"
        elif action == "kill":
            child.expected_exit = True
            self.launcher.signal(child, signal.SIGKILL)
        else:  # freeze for a duration (wall clock), then thaw
            child.expected_exit = role == "agent"
            self.launcher.signal(child, signal.SIGSTOP)
            timer = threading.Timer(
                float(req.duration), self.launcher.signal, (child, signal.SIGCONT)
            )
            timer.daemon = True
            timer.start()
            self.timers.append(timer)
        self.done.append(
            {
                "k": req.k,
                "action": action,
                "role": role,
                "follower": fid,
                "ok": ok,
                "detail": detail,
            }
        )
        if role != "world":
            self.reply(control.FaultDone(req.k, self.seq, action, role, fid, ok, detail).encode())
            self.seq += 1

    def cancel(self) -> None:
        for timer in self.timers:
            timer.cancel()
