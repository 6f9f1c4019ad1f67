"""A process's lifetime at start-up, in process (issue 23, items 1 and 2): a blocking call made
interruptible by SIGTERM (``transport.lifetime.interruptible``, around ``zenoh.open``), a
process's state from /proc (``orchestrator.proc.proc_state``), and the orchestrator's own
pauses (``orchestrator.monitor.Pauses``) turned into the line that ends the run."""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from formation.transport import lifetime
from formation.transport.lifetime import StopRequested, interruptible

pytestmark = pytest.mark.fast


@pytest.fixture
def handlers() -> Iterator[None]:
    """The test process's SIGTERM / SIGINT handlers and wake-up fd, as they were after it."""
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    fd = signal.set_wakeup_fd(-1)
    signal.set_wakeup_fd(fd)
    requested = list(lifetime._requested)
    yield
    for sig, handler in before.items():
        signal.signal(sig, handler)
    signal.set_wakeup_fd(fd)
    lifetime._requested[:] = requested


class Pushed:
    def __init__(self) -> None:
        self.items: list[tuple[str, str, bytes]] = []

    def push(self, tag: str, key: str, payload: bytes) -> None:
        self.items.append((tag, key, payload))


def test_interruptible_returns_the_call_s_value_and_raises_its_error(handlers: None) -> None:
    assert interruptible(lambda: 42) == 42

    def fails() -> int:
        raise ValueError("no")

    with pytest.raises(ValueError, match="no"):
        interruptible(fails)
    assert signal.getsignal(signal.SIGTERM) is not None  # restored, not left as interruptible's


def test_a_sigterm_ends_the_wait_at_once_and_the_late_result_is_abandoned(
    handlers: None,
) -> None:
    """The call blocks (as zenoh.open retrying an endpoint); SIGTERM comes from another thread,
    so the kernel may give it to any thread: the wait still ends at once, with the code of the
    stop signal, after the handler installed before it ran; the result that comes later is
    handed to ``abandon``."""
    queue = Pushed()
    lifetime.install_stop_signals(queue)
    lifetime._requested.clear()
    release, handed = threading.Event(), threading.Event()
    abandoned: list[str] = []

    def abandon(session: str) -> None:
        abandoned.append(session)
        handed.set()

    def blocks() -> str:
        os.kill(os.getpid(), signal.SIGTERM)
        release.wait(10)
        return "session"

    start = time.monotonic()
    with pytest.raises(StopRequested) as stopped:
        interruptible(blocks, abandon=abandon)
    took = time.monotonic() - start
    assert stopped.value.code == 143
    assert took < 5, took  # not the call's 10 s
    assert queue.items == [("stop", "", b"143")]  # the handler before it ran too
    release.set()
    assert handed.wait(10), "the late result was not handed to abandon"
    assert abandoned == ["session"]


def test_a_stop_that_came_before_the_wait_ends_it_before_it_begins(handlers: None) -> None:
    """A SIGTERM between install_stop_signals and the call (its item waits in a queue nobody
    reads yet) ends the wait at once."""
    queue = Pushed()
    lifetime.install_stop_signals(queue)
    lifetime._requested.clear()
    signal.raise_signal(signal.SIGTERM)  # runs the handler now, in this thread
    called: list[bool] = []
    with pytest.raises(StopRequested):
        interruptible(lambda: called.append(True))
    assert queue.items == [("stop", "", b"143")]


def test_proc_state_names_a_process_s_state() -> None:
    from formation.orchestrator.proc import PROC_STATES, proc_state

    assert proc_state(os.getpid()) in ("running", "sleeping")
    assert PROC_STATES["T"] == "stopped by a signal"
    assert proc_state(2**22 + 12345) is None  # above pid_max's default: no such process


def test_a_pause_longer_than_half_the_lease_shapes_the_failure_line(tmp_path: Path) -> None:
    from formation.contract.errors import RunFailed
    from formation.contract.keys import Keys
    from formation.contract.scenario import load_scenario
    from formation.orchestrator.launch import Launcher
    from formation.orchestrator.monitor import Pauses, RunMonitor
    from formation.transport.events import EventQueue

    pauses = Pauses()
    monitor = RunMonitor(
        EventQueue(),
        Keys("x"),
        load_scenario("paper-example-1"),
        Launcher(tmp_path, on_exit=lambda c, code: None),
        None,  # type: ignore[arg-type]  # the world: not looked at here
        endpoints="tcp/127.0.0.1:1",
        listen=(),
        on_fault=lambda payload: None,
        pauses=pauses,
        lease_s=2.0,
    )
    with pytest.raises(RunFailed) as plain:
        monitor._fail("the world exited with code 1: x", 1)
    assert str(plain.value) == "the world exited with code 1: x"
    pauses.awake_at -= 0.5
    pauses.on_continue(signal.SIGCONT, None)  # a pause of 0.5 s: less than half the lease
    assert 0.5 <= pauses.stopped_s < 1.0
    assert monitor.silent_for("world", since=time.monotonic() - 5) < 0.1  # a fresh deadline
    with pytest.raises(RunFailed):
        monitor._fail("the world exited with code 1: x", 4)
    pauses.awake_at -= 3.0
    pauses.on_continue(signal.SIGCONT, None)
    with pytest.raises(RunFailed) as paused:
        monitor._fail("the world exited with code 4: x | agent 1 ...", 4, "the world: x")
    line = str(paused.value)
    assert line.startswith("this orchestrator was stopped for 3.0 s before tick 0"), line
    assert "the Zenoh lease is 2 s" in line and line.endswith("the world: x"), line
    assert paused.value.exit_code == 1


class FakeClock:
    """``time.monotonic`` for the monitor and the event queue, moved by hand."""

    def __init__(self, now: float) -> None:
        self.now = now

    def monotonic(self) -> float:
        return self.now


class FakeSample:
    """What a Zenoh callback gets: the key and the payload."""

    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr = key
        self.payload = self

        def to_bytes() -> bytes:
            return payload

        self.to_bytes = to_bytes


def test_a_heartbeat_handled_late_is_no_freeze_and_a_real_silence_is(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Silence is judged by when a heartbeat arrived (stamped where it is queued), not by when the
    monitor, busy elsewhere, handles it."""
    from types import SimpleNamespace

    from formation.contract.errors import RunFailed
    from formation.contract.keys import Keys
    from formation.contract.messages.control import Heartbeat
    from formation.contract.scenario import load_scenario
    from formation.orchestrator import monitor as monitor_module
    from formation.orchestrator.launch import Launcher
    from formation.orchestrator.monitor import RunMonitor
    from formation.transport import events as events_module
    from formation.transport.events import EventQueue
    from formation.transport.runtime import heartbeat_deadline

    clock = FakeClock(1000.0)
    monkeypatch.setattr(monitor_module, "time", clock)
    monkeypatch.setattr(events_module, "time", clock)
    keys, scenario, events = Keys("x"), load_scenario("paper-example-1"), EventQueue()
    world = SimpleNamespace(popen=SimpleNamespace(pid=2**22 + 12345), host=None, where="here")
    monitor = RunMonitor(
        events,
        keys,
        scenario,
        Launcher(tmp_path, on_exit=lambda c, code: None),
        world,  # type: ignore[arg-type]  # only its pid, host and where are read
        endpoints="tcp/127.0.0.1:1",
        listen=(),
        on_fault=lambda payload: None,
    )
    deadline = heartbeat_deadline(scenario.run.loss_deadline_s)
    arrive = events.callback("heartbeat", stamp=True)
    since = clock.now
    # the monitor is busy for twice the deadline while the world beats every 0.1 s
    for seq in range(int(2 * deadline / 0.1)):
        clock.now += 0.1
        beat = Heartbeat(seq, seq, "world").encode()
        arrive(FakeSample(keys.heartbeat("world"), beat))  # type: ignore[arg-type]
    assert monitor.silent_for("world", since) < 0.2
    monitor.check_heartbeats(since)  # no freeze: the beats came in time, handled late
    while (item := events.get(0.0)) is not None:
        monitor.handle(item)
    clock.now += deadline + 0.1  # a real silence
    with pytest.raises(RunFailed, match=r"sent no heartbeat for \d+\.\d s"):
        monitor.check_heartbeats(since)


def test_a_new_loop_starts_unstopped_after_an_earlier_loop_was_stopped(handlers: None) -> None:
    """A stop recorded by an earlier loop of this process (an in-process test's SIGTERM) must not
    end the next loop's start-up: ``install_stop_signals`` starts it afresh, and a stop after it
    still counts (seen in CI: one test's SIGTERM made every later in-process session open raise
    StopRequested)."""
    lifetime.install_stop_signals(Pushed())
    os.kill(os.getpid(), signal.SIGTERM)
    assert lifetime._requested == [143]
    queue = Pushed()
    lifetime.install_stop_signals(queue)
    assert lifetime._requested == []
    assert lifetime.interruptible(lambda: 7) == 7
    os.kill(os.getpid(), signal.SIGTERM)
    assert lifetime._requested == [143] and queue.items[0][0] == "stop"
