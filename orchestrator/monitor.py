"""The run's monitor: the orchestrator's view of a run from its event queue, from the start of
the children to the world's exit.

It tracks the liveliness tokens (who has joined), the world's progress and heartbeats (and, in
a recorded run, the recorder's), the children's exits and every process's build (checked by
``orchestrator/versions.py``), hands the world's fault requests to the fault injector, and stops
the run with one clear message (``RunFailed``) when a process does not join, fails, or freezes.
``orchestrator/distributed.py`` starts the run and reads the monitor at its end.
"""

from __future__ import annotations

import contextlib
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import NoReturn

from formation.contract.errors import RunFailed
from formation.contract.keys import Keys
from formation.contract.messages import control
from formation.contract.messages.wire import MessageError
from formation.contract.scenario import Scenario
from formation.orchestrator.launch import Child, Launcher
from formation.orchestrator.proc import proc_state
from formation.orchestrator.versions import ALLOWED, PLATFORM_ALLOWED, REFUSED, REPORTED
from formation.transport.diagnosis import refused_connection_ids, refused_connections
from formation.transport.events import EventQueue, JoinTimeout, track_liveliness
from formation.transport.runtime import heartbeat_deadline

Progress = Callable[[int, int], None]
# Zenoh's own bound on a session's close ("close operation timed out!"), the most a finished
# world's close takes (transport/session.py bounds it to the lease; a world whose links include
# one to a host gone silent closes that slowly)
ZENOH_CLOSE_S = 10.0
OLDER_GRACE_S = 2.0  # how long a refused older build has to exit, so the run can name it
# what a hub checks, when the run does not say (run_credentials)
CREDENTIALS = "the --auth file, or a --tls certificate not of this run's CA"
# a follower's join failure for neighbours not in view (agent/process.py,
# wait_for_world_and_neighbours)
NEIGHBOURS_UNSEEN = re.compile(
    r"cannot hear each other: no token of neighbours? (\d+(?:, \d+)*) in view"
)


class Pauses:
    """The orchestrator's own pauses: SIGSTOP, or Ctrl-Z (SIGTSTP to its process group; each
    child is in a session of its own and runs on). A SIGCONT handler notes when it was
    continued, and how long it was stopped: since the monitor last ran (``awake``, at every
    item it handles: the world's heartbeats come every 0.1 s), so within a heartbeat's period.

    Meanwhile the run goes on without it. A pause shorter than the Zenoh lease is invisible to
    the children, and the monitor gives every heartbeat a fresh deadline from the continue (so
    no freeze is declared for its own pause). A longer one: the children's sessions dropped it,
    its token vanished, and each child ended by its own deadline ("the orchestrator left");
    continued, the orchestrator ends the run with one line that says so (docs/faults.md)."""

    def __init__(self) -> None:
        self.awake_at = time.monotonic()
        self.continued_at: float | None = None
        self.stopped_s = 0.0  # the longest pause so far

    def awake(self) -> None:
        self.awake_at = time.monotonic()

    def on_continue(self, signum: int, frame: object) -> None:
        now = time.monotonic()
        self.stopped_s = max(self.stopped_s, now - self.awake_at)
        self.continued_at = self.awake_at = now

    @contextlib.contextmanager
    def noted(self) -> Iterator[None]:
        """While the run goes on: SIGCONT noted (the main thread only sets handlers)."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = signal.signal(signal.SIGCONT, self.on_continue)
        try:
            yield
        finally:
            signal.signal(signal.SIGCONT, previous)


class RunMonitor:
    """Follows a run from the orchestrator's event queue: joins, progress, heartbeats, builds,
    fault requests and the exits of children.

    ``endpoints``: where the children connect (named when one does not join); ``listen``: the
    run's listen endpoints on this host (the hint when sessions to them were refused);
    ``on_fault``: executes a fault request of the world (the fault injector); ``progress(k,
    ticks)`` on each of the world's progress messages and ``on_tick0()`` once, at the first.
    Recording: ``recorder`` is the recorder's name and log (its heartbeat is watched too:
    ``record.on_stall``), and ``publish_builds(seq)`` publishes every process's build for the
    log, once all have joined and again on each restart. ``pauses``: the orchestrator's own
    stops (:class:`Pauses`); one longer than ``lease_s`` (the children's Zenoh lease) ends the
    run with a line that says so. ``world_finished()``: whether the world has written its
    result (it has finished its run, and is closing); ``credentials``: what a hub of this run
    checks (:func:`run_credentials`), named when sessions were refused."""

    def __init__(
        self,
        events: EventQueue,
        keys: Keys,
        scenario: Scenario,
        launcher: Launcher,
        world: Child,
        *,
        endpoints: str,
        listen: tuple[str, ...],
        on_fault: Callable[[bytes], None],
        progress: Progress | None = None,
        on_tick0: Callable[[], None] | None = None,
        recorder: tuple[str, Path | None] | None = None,
        publish_builds: Callable[[int], None] | None = None,
        pauses: Pauses | None = None,
        lease_s: float | None = None,
        world_finished: Callable[[], bool] | None = None,
        credentials: str = CREDENTIALS,
    ) -> None:
        self.events = events
        self.keys = keys
        self.scenario = scenario
        self.launcher = launcher
        self.world = world
        self.endpoints = endpoints
        self.listen = listen
        self.on_fault = on_fault
        self.progress = progress
        self.on_tick0 = on_tick0
        self.recorder = recorder
        self._publish_builds = publish_builds
        self.pauses = pauses if pauses is not None else Pauses()
        # how long the children's sessions keep a silent orchestrator (its token)
        self.lease_s = lease_s if lease_s is not None else scenario.run.loss_deadline_s
        self.world_finished = world_finished  # whether the world's result is written
        self.credentials = credentials
        # the refused connections in TIME_WAIT before this run (an earlier run's: no hint)
        self.refused_before = refused_connection_ids(listen)
        self.present: set[str] = set()
        self.ever_present: set[str] = set()  # every token seen at least once
        # follower -> the absent neighbours it gave up on
        self.waited_for: dict[str, tuple[int, ...]] = {}
        self.exited: dict[str, int] = {}
        self.joined = False  # every process has joined (wait_joined)
        self.tick0_at: float | None = None
        self.last_tick = -1
        self.builds_sent = 0
        # a query without a version: when, the line
        self.older_refused: tuple[float, str] | None = None
        # role -> (when, its tick) of its last heartbeat
        self.heartbeat_at: dict[str, tuple[float, int]] = {}
        # recording: why, once the recorder's heartbeat stopped (on_stall)
        self.recorder_stalled: str | None = None

    def expected(self) -> dict[str, str]:
        out = {self.keys.alive("world"): "world", self.keys.alive("leader"): "leader"}
        for i in self.scenario.ids:
            out[self.keys.alive("agent", i)] = f"agent {i}"
        return out

    def handle(self, item: tuple[str, str, bytes]) -> None:
        self.pauses.awake()
        tag, key, payload = item
        if tag == "alive":
            track_liveliness(item, self.present)
            self.ever_present |= self.present
        elif tag == "exit":
            self.exited[key] = int(payload)
        elif tag == "failed":
            self._hand_started_failed(key, payload.decode(errors="replace"))
        elif tag == "fault":
            self.on_fault(payload)
        elif tag in (REFUSED, ALLOWED, PLATFORM_ALLOWED, REPORTED):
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
        """A process's build, checked by the orchestrator's BuildCheck
        (orchestrator/versions.py)."""
        if tag == REFUSED and name:
            raise RunFailed(line, JoinTimeout.exit_code)
        if tag == REFUSED:  # an older build, which does not say who it is: named by its exit, below
            self.older_refused = self.older_refused or (time.monotonic(), line)
        elif tag in (ALLOWED, PLATFORM_ALLOWED):
            flag = "--allow-version-mismatch" if tag == ALLOWED else "--allow-platform-mismatch"
            print(f"formation run: warning ({flag}): {line}", file=sys.stderr, flush=True)
        else:
            self.publish_builds()

    def publish_builds(self) -> None:
        """Recording: every process's build into the log (once all have joined)."""
        if self._publish_builds is not None and self.joined:
            self._publish_builds(self.builds_sent)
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
                    # a consequence: the neighbour it waited for never joined (wait_joined
                    # names it)
                    continue
                # 3: it could not join (e.g. a neighbour's link is not up: the line names both)
                self._fail(
                    f"{name} {child.where} exited with code {code} {during}: {detail}"
                    + failure_hint(child, code, detail)
                    + self.launcher.stopped_note(),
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

    def _fail(self, line: str, code: int, short: str | None = None) -> NoReturn:
        """Stop the run with ``line``, or, just after the orchestrator itself was stopped for
        half the children's lease or more, with the line that says so: they took it for gone and
        ended by their own deadlines (what they said is in their logs; ``short``: the line
        without the others' words)."""
        stopped, since = self.pauses.stopped_s, self.pauses.continued_at
        # the children end within about twice the lease and a second of its stop (the lease,
        # their bounded close, the recorder's grace): a failure later than that is not its own
        recent = since is not None and time.monotonic() - since <= 2 * self.lease_s + 1.0
        if recent and stopped >= self.lease_s / 2:
            where = f"at tick {self.last_tick}" if self.tick0_at is not None else "before tick 0"
            line = (
                f"this orchestrator was stopped for {stopped:.1f} s {where} (SIGSTOP, or Ctrl-Z "
                f"until fg) and the Zenoh lease is {self.lease_s:g} s: the run's processes took "
                f"it for gone and ended by their own deadlines (their logs say so); "
                f"{short or line}"
            )
            code = 1
        raise RunFailed(line, code)

    def wait_joined(self, timeout_s: float, since: float | None = None) -> None:
        """Until every process's token is in view (then, recording, the builds go to the log), or
        stop the run with who did not join and why, ``timeout_s`` after ``since`` (a
        ``time.monotonic``; None: now)."""
        expected = self.expected()
        end = (time.monotonic() if since is None else since) + timeout_s
        while not set(expected) <= self.present:
            if time.monotonic() >= end:  # its own verdict first: every child's deadline is as
                failed = self._not_joined(timeout_s, expected)  # long, counted from later
                self._fail(str(failed), failed.exit_code)
            if self.older_refused is not None:
                self._older_build()
            if "world" in self.exited:
                self._world_failed()
            self._child_failed("before joining")
            wait = end - time.monotonic()
            if self.older_refused is not None:
                wait = min(wait, self.older_refused[0] + OLDER_GRACE_S - time.monotonic())
            item = self.events.get(wait)
            if item is None and self.older_refused is not None:
                self._older_build()
            if item is None:
                failed = self._not_joined(timeout_s, expected)
                self._fail(str(failed), failed.exit_code)
            self.handle(item)
        self.joined = True
        self.publish_builds()

    def wait_world(self) -> None:
        """Until the world exits. The world's heartbeat (and, recording, the recorder's) must
        come within ``run.loss_deadline_s``: the world stalls legitimately while it waits for a
        frozen follower's deadline or a restart, which its tick progress cannot tell from a
        frozen world."""
        start = time.monotonic()
        while "world" not in self.exited:
            if self.older_refused is not None:  # a restarted process of an older build
                raise RunFailed(self.older_refused[1], JoinTimeout.exit_code)
            due = self.check_heartbeats(start)
            item = self.events.get(due - time.monotonic())
            if item is not None:
                self.handle(item)
            if self.tick0_at is None:  # not started yet: a child that fails cannot have joined
                self._child_failed("before the run started")
            # Once it runs, a follower or leader exiting is the world's to judge (on_agent_loss).
        if self.exited["world"] != 0:
            self._world_failed()

    def silent_for(self, role: str, since: float) -> float:
        """How long ``role`` has sent no heartbeat (counted from ``since`` at the most), by when
        its latest heartbeat arrived, handled or still queued: a monitor busy elsewhere (a slow
        callback, a loaded machine) does not make a beating world silent."""
        at = max(self.heartbeat_at.get(role, (since, -1))[0], since)
        arrived = self.events.arrived_at(self.keys.heartbeat(role))
        if arrived is not None:
            at = max(at, arrived)
        if self.pauses.continued_at is not None:  # its own pause is no silence of theirs
            at = max(at, self.pauses.continued_at)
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
            allowed = deadline + (self.blocked_allowance() if role == "world" else 0.0)
            if silent > allowed or (
                role == "recorder" and self.recorder is not None and self.recorder[0] in self.exited
            ):  # a dead recorder: at once
                self._stalled(role, silent)
            else:
                due = min(due, time.monotonic() + allowed - silent)
        return due + 0.01

    def blocked_allowance(self) -> float:
        """How much longer than its heartbeat deadline a silent world is given while its
        liveliness token is in view: its Zenoh session is up, so it is not frozen (a frozen
        process's token goes with its lease, and then the deadline alone holds), but its loop
        may be blocked in a put to a host cut off without a FIN, for up to the lease (Zenoh's
        ``wait_before_close``, transport/options.py), after which it loses that host's followers
        itself and applies ``on_agent_loss``. A world that reports within that is not blamed,
        nor one that has written its result (``world_finished``) and is closing."""
        if self.world_finished is not None and self.world_finished():
            # its result is written (world/process.py): it is saying goodbye (a put that a silent
            # host blocks for up to the lease) and closing its session, which Zenoh gives up
            # after ZENOH_CLOSE_S at most: its exit, and its exit code, come within that
            return self.lease_s + ZENOH_CLOSE_S
        return self.lease_s if self.keys.alive("world") in self.present else 0.0

    def _stalled(self, role: str, silent: float) -> None:
        if role == "world":
            state = proc_state(self.world.popen.pid) if self.world.host is None else None
            self._fail(
                f"the world (pid {self.world.popen.pid}, {self.world.where}"
                f"{', ' + state if state else ''}) sent no heartbeat "
                f"for {silent:.1f} s (at tick {self.last_tick}): it is frozen or stuck, or its "
                f"host is cut off (run.loss_deadline_s = {self.scenario.run.loss_deadline_s:g})",
                1,
            )
        assert self.recorder is not None
        name, path = self.recorder
        child = next(c for c in self.launcher.children if c.name == name)
        k = self.heartbeat_at.get("recorder", (0.0, 0))[1]
        why = (
            f"exited with code {self.exited[name]}"
            if name in self.exited
            else f"(pid {child.popen.pid}) sent no heartbeat for {silent:.1f} s: it is frozen "
            "or stalled"
        )
        salvage = (
            f"the log so far is salvageable: formation log recover {path} OUT"
            if path is not None
            else "the live view stopped"
        )
        policy = self.scenario.record.on_stall
        line = f"the recorder {why} (recorded up to tick {k}, the run at tick {self.last_tick})"
        if policy == "abort":
            self._fail(f'{line}; stopping the run (record.on_stall = "abort"); {salvage}', 5)
        self.recorder_stalled = line
        print(
            f"formation run: {line}; the run goes on unrecorded "
            f'(record.on_stall = "continue") and will exit 5; {salvage}',
            file=sys.stderr,
            flush=True,
        )

    def _hand_started_failed(self, key: str, line: str) -> None:
        """A follower started by hand gave up before it joined and said why (``failed/agent/<i>``,
        transport/runtime.py: ``say_failed``): the run ends at once with its words and who else
        has not joined, instead of at its join deadline. Once joined, a follower's end is the
        world's to judge; the run's own children are judged by their exits."""
        fid = key.rpartition("/")[2]
        name = f"agent {fid}"
        if self.joined or self._child(name) is not None:
            return
        line = line if line.startswith("formation agent") else f"formation agent: {line}"
        raise self._not_joined(
            None, self.expected(), head=f"{name} (started by hand) gave up: {line}"
        )

    def _not_joined(
        self, timeout_s: float | None, expected: dict[str, str], head: str | None = None
    ) -> RunFailed:
        """The join deadline passed: who never joined (only those: a process whose token was
        seen has joined, even if Zenoh reported it gone and back meanwhile), where, what each
        said last (a follower refused by a hub says so at once: transport/diagnosis.py), who
        gave up on a neighbour, and sessions refused from a missing process's address."""
        never = [
            name
            for key, name in expected.items()
            if key not in self.ever_present and name not in self.waited_for
        ]
        left = [
            name
            for key, name in expected.items()
            if key in self.ever_present
            and key not in self.present
            and name not in never
            and name not in self.waited_for
        ]
        gave_up = "".join(
            f"; {name} gave up waiting for its neighbour{'s' if len(ids) > 1 else ''} "
            f"{', '.join(map(str, ids))}"
            for name, ids in sorted(self.waited_for.items())
        )
        gone = f"; joined, then gone: {', '.join(left)}" if left else ""
        if any(self._child(name) is None for name in never):  # started by hand
            gone += f"; this run's id is {self.keys.run_id}: a follower started by hand joins "
            gone += f"with --run {self.keys.run_id}, as in its printed command"
        said = ", ".join(self._said(n) for n in never if head is None or n not in head)
        first = (
            f"not joined after {timeout_s:g} s: {said}"
            if head is None
            else f"{head}; not joined yet: {said or 'none'}"
        )
        return RunFailed(
            first
            + f" (endpoints tried: {self.endpoints})"
            + gave_up
            + gone
            + self._refusals(never),
            JoinTimeout.exit_code,
        )

    def _said(self, name: str) -> str:
        """'agent 3 on lab3 (10.0.0.3)', and what it said last when it said anything (its log)."""
        child = self._child(name)
        last = child.last_lines(1) if child is not None else []
        return self._who(name, state=True) + (f" (it says: {last[0].strip()})" if last else "")

    def _child(self, name: str) -> Child | None:
        return next((c for c in reversed(self.launcher.children) if c.name == name), None)

    def _address_of(self, name: str) -> tuple[str, ...] | None:
        """The addresses a process's connections come from: its host's (over SSH), this host's
        (a local child: loopback or the run's listen address), None: unknown (started by hand)."""
        child = self._child(name)
        if child is None:
            return None
        if child.host is not None:
            return (child.host.address,)
        own = tuple(ep.partition("/")[2].rpartition(":")[0].strip("[]") for ep in self.listen)
        return ("127.0.0.1", "::1", *own)

    def _refusals(self, missing: list[str]) -> str:
        """A hint when sessions to the run's endpoints were refused during this run
        (transport/diagnosis.py: ``refused_connections``, less those in TIME_WAIT before it
        started) from the address of a process that did not join: it tried with other
        credentials. Refusals from elsewhere (an earlier run's) are no hint."""
        refused = refused_connections(self.listen, exclude=self.refused_before)
        addresses: set[str] = set()
        for name in missing:
            got = self._address_of(name)
            if got is None:
                addresses = set(refused)  # started by hand: from anywhere
                break
            addresses.update(got)
        refused = {peer: n for peer, n in refused.items() if peer in addresses}
        if not refused:
            return ""
        peers = ", ".join(f"{n} from {peer}" for peer, n in sorted(refused.items()))
        return (
            f"; sessions to this run's endpoints were refused meanwhile ({peers}): a process "
            f"with other credentials? ({self.credentials}; it says so itself)"
        )

    def _who(self, name: str, state: bool = False) -> str:
        """'agent 3 on lab2 (10.0.0.2)', 'agent 5 (started by hand)', 'world': a process and
        where; with ``state``, a local one's pid and state from /proc ('agent 1 (pid 123,
        stopped by a signal)')."""
        child = next((c for c in reversed(self.launcher.children) if c.name == name), None)
        if child is None:
            return f"{name} (started by hand)" if name.startswith("agent") else name
        if child.host is None:
            return f"{name} {child.state()}" if state else name
        return f"{name} {child.where}"

    def _world_failed(self) -> NoReturn:
        code = self.exited["world"]
        # its verdict, not the close that a silent peer made slow after it (transport/session.py)
        said = [ln for ln in self.world.last_lines(3) if "closing the Zenoh session" not in ln]
        detail = " | ".join(said[-2:]) or "(no output)"
        own = f"the world exited with code {code}: {detail}"
        for child in self.launcher.children:
            exit_code = self.exited.get(child.name)
            if child is not self.world and exit_code not in (None, 0) and not child.expected_exit:
                lines = child.last_lines(2)
                if followed_the_world(lines):
                    continue  # a consequence, and its tick is its own: the world's tick says it
                detail += f" | {self._who(child.name)} exited with code {exit_code}: " + (
                    " | ".join(lines) or "(no output)"
                )
        self._fail(
            f"the world exited with code {code}: {detail}", code if code in (3, 4) else 1, own
        )

    def wait_others(self, timeout_s: float) -> None:
        names = {c.name for c in self.launcher.children}
        end = time.monotonic() + timeout_s
        while not names <= set(self.exited):
            item = self.events.get(end - time.monotonic())
            if item is None:
                return  # stop_all() ends whoever is left
            self.handle(item)


def failed_at_start(launcher: Launcher, name: str, code: int) -> NoReturn:
    """Stop the run for child ``name``, which exited with ``code`` while the run was starting and
    nobody could join yet (the orchestrator waits for its recorder): the world's exit with 1
    (3 or 4: its own), another's with 3, as when it exits before joining."""
    child = next(c for c in reversed(launcher.children) if c.name == name)
    detail = " | ".join(child.last_lines(3)) or "(no output)"
    if child.role == "world":
        raise RunFailed(
            f"the world exited with code {code} before the run started: {detail}",
            code if code in (3, 4) else 1,
        )
    raise RunFailed(
        f"{name} {child.where} exited with code {code} before joining: {detail}"
        + failure_hint(child, code, detail)
        + launcher.stopped_note(),
        JoinTimeout.exit_code,
    )


# a host's missing TLS bundle, as transport/tls.py: check_tls_dir says it
MISSING_BUNDLE = re.compile(r"--tls (\S+): host (\S+)'s bundle is not there")


def copy_bundle_hint(target: str, tls_dir: str, name: str) -> str:
    """The command that copies host ``name``'s bundle there from this host (the CA's, where
    ``formation certs`` wrote every bundle), or, when this host has none either, how to make it."""
    bundle = Path(tls_dir) / name
    if not (bundle / f"{name}.pem").is_file():
        return (
            f" (this host has no {bundle}/ either: 'formation certs' made no bundle for {name}; "
            f"make the CA and every host's bundle again with a --host {name}=ADDRESS among them)"
        )
    return f" (copy it from this host: scp -r {bundle} {target}:{tls_dir}/)"


def run_credentials(auth: bool, tls: bool) -> str:
    """What the run's hubs check of a process: its password (``--auth``), its certificate and
    its CA (``--tls``); a run with neither refuses none for credentials."""
    kinds = (["a password not in this run's --auth file"] if auth else []) + (
        ["a certificate not of this run's CA, or a CA other than this run's (--tls)"] if tls else []
    )
    return " or ".join(kinds) or "this run checks no credentials: --auth or --tls on its side?"


def followed_the_world(lines: list[str]) -> bool:
    """Whether a child's last lines say it only left because the world did ("the world left at
    tick K; exiting", agent/process.py and leader/process.py): a consequence of the world's exit,
    whose tick (where that process was) differs from the world's, so the run does not repeat it:
    the run's line carries one tick, the world's."""
    return any("the world left at tick" in line for line in lines)


def failure_hint(child: Child, code: int, detail: str) -> str:
    """What a failure of a child started over SSH likely means (docs/multi-host.md)."""
    if child.host is None:
        return ""
    if code == 255:  # the OpenSSH client's own failure
        return (
            f" (ssh {child.host.ssh_target} failed: check the host's address in the inventory, "
            "that its sshd runs and that the key lets this host in without a prompt: BatchMode)"
        )
    bundle = MISSING_BUNDLE.search(detail)
    if code == 2 and bundle is not None:
        return copy_bundle_hint(child.host.ssh_target, bundle.group(1), bundle.group(2))
    if code == 2 and "unrecognized arguments" in detail:
        return " (the host may run an older build of formation: update its checkout)"
    if code in (2, 127) and any(
        word in detail for word in ("no such file", "No such file", "not found", "--tls", "--auth")
    ):
        return (
            " (every host needs the package at its inventory's venv or python, and the files of "
            "--tls, --auth and --zenoh-config at the same absolute path as on this host: "
            "docs/multi-host.md)"
        )
    return ""
