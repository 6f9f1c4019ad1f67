"""``formation run``: the orchestrator of a distributed run.

:func:`run_distributed` reads as its steps. It plans the run (:func:`plan_run`: the placement,
the network plan, the join deadline, the directories), opens its session on its listen endpoint
and declares what it serves and hears (:func:`declare_channels`: the scenario, the tokens, the
world's progress and heartbeats, its fault requests), starts the world, the leader and N
followers as separate OS processes (:func:`start_children`: all at once, a follower retries the
world's endpoint until it listens; recorded, then the recorder), follows the run until the world
exits (:func:`follow`, with the run's monitor, ``orchestrator/monitor.py``), collects the world's
result (:func:`collect_result`) and stops everything. The processes form a star
(``orchestrator/network.py``): the followers and the leader link to the orchestrator and to the
world only. See ``docs/architecture.md``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import shutil
import signal
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from formation.contract.errors import RunFailed, UserError
from formation.contract.hosts import Inventory
from formation.contract.keys import BUILDS, FAULT_DONE, Keys
from formation.contract.messages import control
from formation.contract.messages.wire import MessageError
from formation.contract.scenario import Scenario
from formation.contract.trajectory import Trajectory
from formation.contract.trajectory_stream import STREAM_FILE, read_trajectory
from formation.orchestrator.launch import Child, Launcher
from formation.orchestrator.monitor import (
    Pauses,
    Progress,
    RunMonitor,
    failed_at_start,
    run_credentials,
)
from formation.orchestrator.network import NetworkPlan, announce_manual, plan_network
from formation.orchestrator.placement import Placement, join_deadline
from formation.orchestrator.versions import BuildCheck
from formation.transport.events import EventQueue
from formation.transport.lifetime import StopRequested
from formation.transport.options import ZenohOptions
from formation.transport.session import (
    declare_publisher,
    declare_queryable,
    declare_token,
    open_session,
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
    inventory: Inventory | None = None,
    manual: Sequence[int] = (),
    allow_version_mismatch: bool = False,
    allow_platform_mismatch: bool = False,
) -> DistributedOutcome:
    """Run the scenario as separate processes over Zenoh and return the world's trajectory.

    ``zenoh`` given with its own ``listen``/``connect`` endpoints is passed through (multi-host);
    by default the orchestrator listens on a free port of 127.0.0.1, the world on another, and
    every other child connects to both (a star, gossip off: ``orchestrator/network.py``).
    ``inventory`` places the processes on hosts (else the scenario's ``[hosts]``); ``manual``:
    the followers someone starts by hand. ``on_started(pids, keys)`` is called once the
    children are started (tests use it), and ``on_running(keys, startup_s)`` once the world has
    started tick 0. ``recording`` (an ``orchestrator.recording.RecordOptions``) records the run
    and/or shows it live. Every process's build is checked when it joins
    (``orchestrator/versions.py``): sources that differ from the orchestrator's stop the run
    with exit code 3, unless ``allow_version_mismatch``; so does another platform
    (``contract/fingerprint.py``), unless ``allow_platform_mismatch``. The outcome's
    ``bit_comparable`` says whether every process ran this one's sources on this one's platform.
    """
    plan = plan_run(scenario, zenoh, run_id, join_timeout_s, work_dir, recording, inventory, manual)
    placement = plan.network.placement
    events = EventQueue()
    check: BuildCheck | None = None
    pauses = Pauses()  # its own stops (SIGSTOP, Ctrl-Z): docs/faults.md
    with sigterm_stops(), pauses.noted():
        launcher = Launcher(
            plan.logs, on_exit=lambda c, code: events.push("exit", c.name, str(code).encode())
        )
        try:
            launcher.prepare()  # the fork server imports while this process opens its session
            with open_session(plan.network.own) as session:
                check = BuildCheck(
                    plan.keys.run_id,
                    plan.keys.scenario,
                    control.ScenarioReply(scenario.source, dict(scenario.raw)).encode(),
                    lambda r: placement.where(r.role, r.follower, r.host),
                    events.push,
                    allow_version_mismatch,
                    allow_platform_mismatch,
                )
                channels = declare_channels(session, plan, events, check)
                started = start_children(plan, session, launcher, events)
                if on_started is not None:
                    on_started(started.pids(launcher), plan.keys)
                injector = FaultInjector(
                    launcher,
                    channels.fault_done.put,
                    lambda i: plan.agent_args(i, rejoin=True),
                    lambda i: placement.host("agent", i),
                )
                monitor = follow(
                    plan,
                    events,
                    launcher,
                    started,
                    channels,
                    check,
                    injector,
                    progress,
                    on_running,
                    pauses,
                )
                outcome = collect_result(plan, monitor, started, channels, injector, launcher)
                outcome.info["bit_comparable"] = check.bit_comparable
                del started, channels  # the token, subscribers and queryable: before the close
        except BaseException as exc:  # a failure, an interrupt: the children's logs are kept
            exc.logs = str(plan.logs)  # type: ignore[attr-defined]  # any exception, Ctrl-C too, carries where the logs are (cli/main.py)
            if isinstance(exc, RunFailed):  # what is known of the run, for its row
                launcher.stop_all()
                failed_run_info(exc, plan, launcher, check)
            raise
        finally:
            launcher.stop_all()
    if work_dir is None:
        shutil.rmtree(plan.work, ignore_errors=True)
    return outcome


@dataclass(frozen=True)
class RunPlan:
    """A run before anything starts: its scenario and keys, its network plan (with the
    placement), its join deadline, its working directory (the world's result; temporary unless
    ``work_dir`` was given, and kept when the run fails: its path is in the error) and where the
    children's logs go (in the run's directory when it is recorded, ``runs/<run>/logs/``)."""

    scenario: Scenario
    keys: Keys
    network: NetworkPlan
    join_timeout: float
    work: Path
    temporary: bool  # the working directory is deleted after a run that completed
    logs: Path
    recording: Any  # an orchestrator.recording.RecordOptions, or None

    @property
    def recorded(self) -> bool:
        return self.recording is not None and self.recording.active

    @property
    def result_dir(self) -> Path:
        return self.work / "result"

    def args(self, role: str, fid: int | None = None) -> list[str]:
        """A child's command line: the run, its join deadline (recorded: every process waits for
        the recorder before it publishes) and its Zenoh options."""
        base = ["--run", self.keys.run_id, "--join-timeout", f"{self.join_timeout:g}"]
        if self.recorded:
            base.append("--wait-recorder")
        return [*base, *self.network.options(role, fid).as_args()]

    def world_args(self) -> list[str]:
        """The world's command line: where it writes its result; recorded, it publishes its state
        (through its relay, unless the recorder subscribes directly); --speed / --realtime: it
        waits, at that pace."""
        extra: list[str] = []
        if self.recording is not None and self.recording.speed:
            extra += ["--pace", repr(self.recording.speed)]
        if self.recorded:
            extra += ["--publish-state"] + ([] if self.recording.direct else ["--relay"])
        return [*self.args("world"), "--result", str(self.result_dir), *extra]

    def agent_args(self, fid: int, rejoin: bool = False) -> list[str]:
        return [*self.args("agent", fid), "--id", str(fid), *(["--rejoin"] if rejoin else [])]


def plan_run(
    scenario: Scenario,
    zenoh: ZenohOptions | None,
    run_id: str | None,
    join_timeout_s: float | None,
    work_dir: Path | None,
    recording: Any,
    inventory: Inventory | None,
    manual: Sequence[int],
) -> RunPlan:
    """The run's keys, placement and network plan, join deadline and directories."""
    zenoh = zenoh or ZenohOptions()
    if zenoh.lease_ms is None:
        # Set the Zenoh lease to match the loss deadline, so a frozen or cut-off process is
        # noticed within the deadline (docs/faults.md).
        zenoh = dataclasses.replace(zenoh, lease_ms=int(scenario.run.loss_deadline_s * 1000))
    keys = Keys(run_id or make_run_id(scenario.name))
    recorded = recording is not None and recording.active
    placement = Placement(inventory if inventory is not None else scenario.hosts, tuple(manual))
    network = plan_network(
        zenoh,
        placement,
        recorder=recorded,
        followers=scenario.ids,
        edges=scenario.topology.edges,
        run_id=keys.run_id,
    )
    join_timeout = join_deadline(
        join_timeout_s,
        scenario.run.join_timeout_s,
        "join_timeout_s" in (scenario.raw.get("run") or {}),
        placement.manual,
    )
    work = (
        Path(tempfile.mkdtemp(prefix=f"formation-{keys.run_id}-")) if work_dir is None else work_dir
    )
    logs = (recording.path.parent if recorded and recording.path is not None else work) / "logs"
    return RunPlan(scenario, keys, network, join_timeout, work, work_dir is None, logs, recording)


@contextlib.contextmanager
def sigterm_stops() -> Iterator[None]:
    """SIGTERM ends the run like Ctrl-C (only the main thread may set handlers; from another
    thread, e.g. two runs at once in a notebook, the caller's handling stays as it is)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _raise_stop(signum: int, frame: Any) -> None:
    raise StopRequested(143)


@dataclass
class Channels:
    """What the orchestrator's session declares, alive until the run's end (transport's
    handles): the scenario's queryable (each query checked by the build check), the subscribers
    that feed its event queue, the fault confirmations it publishes, and, recorded, its bye and
    every process's build for the log."""

    scenario: Any
    alive: Any
    progress: Any
    faults: Any
    heartbeats: Any
    fault_done: Any
    failed: Any = None  # followers started by hand that gave up (failed/agent/<i>)
    bye: Any = None
    builds: Any = None


def declare_channels(
    session: Any, plan: RunPlan, events: EventQueue, check: BuildCheck
) -> Channels:
    """Declare the orchestrator's channels, through transport: every item they hear goes to the
    run's event queue."""
    keys = plan.keys
    channels = Channels(
        scenario=declare_queryable(session, keys.scenario, check.on_query),
        alive=events.subscribe_liveliness(session, keys.alive_all, "alive"),  # with history
        progress=events.subscribe(session, keys.world_progress, "progress"),
        faults=events.subscribe(session, keys.fault_request, "fault"),
        # stamped: silence is judged by arrival, not by when the monitor handles it
        heartbeats=events.subscribe(session, keys.heartbeat_all, "heartbeat", stamp=True),
        # Zenoh's defaults (DROP, no encoding), as this publisher always had
        fault_done=declare_publisher(session, keys.fault_done, drop=True, encoding=None),
        failed=events.subscribe(session, keys.failed_all, "failed"),
    )
    if plan.recorded:
        channels.bye = declare_publisher(session, keys.bye("orchestrator"))
        channels.builds = declare_publisher(session, keys.builds)
    return channels


@dataclass(frozen=True)
class Started:
    """The children as started: the world, and, recorded, the recorder (and where it writes its
    summary); the orchestrator's token, which every other process waits for; when the first child
    was started (time.monotonic)."""

    world: Child
    recorder: Child | None
    recorder_summary: Path | None
    token: Any  # transport's handle
    at: float

    def pids(self, launcher: Launcher) -> list[int]:
        """Every child's pid but the recorder's."""
        return [c.popen.pid for c in launcher.children if c is not self.recorder]


def start_children(plan: RunPlan, session: Any, launcher: Launcher, events: EventQueue) -> Started:
    """Start the world, the leader and every follower not started by hand (their commands are
    printed), all at once. Recorded, the recorder after them: the orchestrator's token, which
    every other process waits for before it can publish anything, comes only once the recorder
    listens."""
    keys, placement = plan.keys, plan.network.placement
    token = None
    if not plan.recorded:
        token = declare_token(session, keys.alive("orchestrator"))
    launcher.open_masters(
        [placement.host("leader"), *(placement.host("agent", i) for i in plan.scenario.ids)],
        keys.run_id,
    )
    at = time.monotonic()
    world = launcher.spawn("world", plan.world_args())
    launcher.spawn("leader", plan.args("leader"), host=placement.host("leader"))
    for i in plan.scenario.ids:
        if i not in placement.manual:
            launcher.spawn("agent", plan.agent_args(i), fid=i, host=placement.host("agent", i))
    announce_manual(
        plan.network, keys.run_id, plan.join_timeout, ("--wait-recorder",) if plan.recorded else ()
    )
    recorder = summary = None
    if plan.recorded:
        from formation.orchestrator import recording as rec_mod

        args, summary = rec_mod.recorder_args(
            keys,
            plan.scenario,
            plan.recording,
            plan.work,
            plan.network.options("recorder").as_args(),
            plan.join_timeout,
        )
        recorder = launcher.spawn(rec_mod.MODULE, args)
        rec_mod.wait_ready(
            events,
            keys,
            recorder,
            plan.join_timeout,
            other_exit=lambda name, code: failed_at_start(launcher, name, code),
            stopped_note=launcher.stopped_note,
            since=at,
        )
        token = declare_token(session, keys.alive("orchestrator"))
    assert token is not None
    launcher.settle()  # every child shows its own command line before anyone is told its pid
    return Started(world, recorder, summary, token, at)


def follow(
    plan: RunPlan,
    events: EventQueue,
    launcher: Launcher,
    started: Started,
    channels: Channels,
    check: BuildCheck,
    injector: FaultInjector,
    progress: Progress | None,
    on_running: Callable[[Keys, float], None] | None,
    pauses: Pauses | None = None,
) -> RunMonitor:
    """Follow the run with its monitor until every process has joined, then until the world
    exits (``orchestrator/monitor.py``)."""
    keys, network = plan.keys, plan.network
    builds = channels.builds
    monitor = RunMonitor(
        events,
        keys,
        plan.scenario,
        launcher,
        started.world,
        endpoints=network.connect,
        listen=(*network.own.listen, *network.world_listen, *network.recorder_listen),
        on_fault=injector.execute,
        progress=progress,
        on_tick0=None
        if on_running is None
        else lambda: on_running(keys, time.monotonic() - started.at),
        recorder=None if started.recorder is None else (started.recorder.name, plan.recording.path),
        publish_builds=None
        if builds is None
        else lambda seq: builds.put(
            control.Builds(0, seq, check.snapshot(), check.platforms_snapshot()).encode()
        ),
        pauses=pauses,
        lease_s=None if network.own.lease_ms is None else network.own.lease_ms / 1000,
        world_finished=(plan.result_dir / "result.json").is_file,
        credentials=run_credentials(bool(network.base.auth_file), bool(network.base.tls_dir)),
    )
    try:
        # from the first spawn, as each child's own deadline counts from its start: the
        # orchestrator's ends first and names who did not join (a forked world starts its own
        # deadline at once; an exec'd one only after its imports)
        monitor.wait_joined(plan.join_timeout, since=started.at)
        monitor.wait_world()
    except RunFailed as exc:
        exc.info.setdefault("ticks_done", max(monitor.last_tick, 0))  # as the world last said
        raise
    return monitor


def collect_result(
    plan: RunPlan,
    monitor: RunMonitor,
    started: Started,
    channels: Channels,
    injector: FaultInjector,
    launcher: Launcher,
) -> DistributedOutcome:
    """The world's result and trajectory, the recorder's counts (after the orchestrator's bye),
    and every child as the launcher reaped it, once the others have exited (3 s at most)."""
    info: dict[str, Any] = {
        "startup_s": round(monitor.tick0_at - started.at, 4) if monitor.tick0_at else None
    }
    info.update(json.loads((plan.result_dir / "result.json").read_text()))
    # the world streamed it there; mapped, not read (contract/trajectory_stream.py)
    traj = read_trajectory(plan.result_dir / STREAM_FILE, plan.scenario.topology.edges)
    if started.recorder is not None and channels.bye is not None:
        from formation.orchestrator import recording as rec_mod

        channels.bye.put(
            control.Bye(
                max(monitor.last_tick, 0),
                0,
                "orchestrator",
                {"sent_by_key": {FAULT_DONE: injector.seq, BUILDS: monitor.builds_sent}},
            ).encode()
        )
        assert started.recorder_summary is not None
        info.update(
            rec_mod.collect(
                monitor, started.recorder.name, started.recorder_summary, plan.recording
            )
        )
    monitor.wait_others(3.0)
    injector.cancel()
    # Every child as the launcher reaped it: pid and exit status (-9: SIGKILL; None: still
    # running, stopped below). Seen from outside the run's own bookkeeping (docs/faults.md).
    info["processes"] = {
        c.name: {"pid": c.popen.pid, "exit": monitor.exited.get(c.name)} for c in launcher.children
    }
    kept = plan.logs.parent != plan.work or not plan.temporary
    info["logs"] = str(plan.logs) if kept else None  # None: deleted
    return DistributedOutcome(trajectory=traj, info=info)


def failed_run_info(
    exc: RunFailed, plan: RunPlan, launcher: Launcher, check: BuildCheck | None
) -> None:
    """Fill ``exc.info`` for the row of a run that failed, its children stopped: the ticks done
    (the world's own count when it wrote its result, as it does when it aborts; else the last
    tick its progress said, 0 before tick 0), the world's result and trajectory when there are
    (``exc.info["trajectory"]``), every child as the launcher reaped it, and whether the run was
    bit-comparable."""
    info = exc.info
    info.setdefault("ticks_done", 0)
    try:
        result = json.loads((plan.result_dir / "result.json").read_text())
        trajectory = read_trajectory(plan.result_dir / STREAM_FILE, plan.scenario.topology.edges)
    except (OSError, ValueError, KeyError, UserError):
        pass  # no result: the world did not get to write one (or its trajectory is cut)
    else:
        info.update(result, trajectory=trajectory)
    info["processes"] = {
        c.name: {"pid": c.popen.pid, "exit": c.popen.returncode} for c in launcher.children
    }
    info["bit_comparable"] = None if check is None else check.bit_comparable
    info["logs"] = str(plan.logs)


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
