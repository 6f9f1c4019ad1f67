"""The one node loop (``transport/node.py``): waits and their deadlines, watched peers, stop
requests, timers, the batched queue on a real Zenoh session; and the recorder process, which runs
on it, ending the three ways it can besides the run's end (its orchestrator gone, never seen,
a SIGTERM), with the log flushed while it waits.

The loop's own tests feed it through its real queue (``EventQueue.push``, what a signal handler
and a Zenoh callback do); the batched queue and the recorder talk Zenoh on 127.0.0.1.
"""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import pytest

from formation.contract.keys import Keys
from formation.contract.logformat import META_RECORDING
from formation.contract.messages.control import Event
from formation.contract.scenario import load_scenario
from formation.transport import lifetime
from formation.transport.events import EventQueue
from formation.transport.lifetime import StopRequested
from formation.transport.node import ALIVE, BatchedQueue, DeadlinePassed, NodeLoop, PeerLeft
from formation.transport.options import ZenohOptions
from formation.transport.ports import listen_endpoint
from formation.transport.session import declare_publisher, open_session
from tests.helpers import free_port, module_cmd, no_orphans  # noqa: F401  (no_orphans: autouse)

# --------------------------------------------------------------------------------------------
# NodeLoop
# --------------------------------------------------------------------------------------------


def _loop() -> NodeLoop:
    return NodeLoop(events=EventQueue())


@pytest.mark.fast
def test_run_until_hands_every_input_to_its_handler_until_ready() -> None:
    loop = _loop()
    got: list[tuple[str, bytes]] = []
    loop.on("a", lambda key, payload: got.append((key, payload)))
    for i in range(5):
        loop.queue.push("a", f"k{i}", bytes([i]))
    loop.queue.push("nobody", "x", b"dropped: no handler")
    loop.run_until(lambda: len(got) == 3, 5.0, "three inputs")
    assert got == [("k0", b"\x00"), ("k1", b"\x01"), ("k2", b"\x02")]  # in order, and no further
    loop.run_until(lambda: len(got) == 5, 5.0, "five inputs")
    assert got[-1] == ("k4", b"\x04")


@pytest.mark.fast
def test_a_deadline_says_what_was_waited_for_or_is_handed_to_the_role() -> None:
    loop = _loop()
    start = time.monotonic()
    with pytest.raises(DeadlinePassed, match=r"^waited 0.2 s for tick 7 from the world$") as exc:
        loop.run_until(lambda: False, 0.2, lambda: "tick 7 from the world")
    assert exc.value.seconds == 0.2 and time.monotonic() - start >= 0.2
    called: list[bool] = []
    loop.run_until(lambda: False, 0.05, "anything", on_timeout=lambda: called.append(True))
    assert called == [True]  # and the wait ended there


@pytest.mark.fast
@pytest.mark.parametrize("path", ["plain", "with a timer"])
def test_an_idle_deadline_restarts_with_every_input(path: str) -> None:
    """A peer sends an input every 0.05 s for 1.5 s: a 1 s idle deadline never passes, a 1 s
    deadline from the start does. (The loop takes another path when it has timers.)"""

    def wait(idle: bool) -> float:
        loop = _loop()
        got: list[bytes] = []
        loop.on("t", lambda key, payload: got.append(payload))
        if path == "with a timer":
            loop.every(0.5, lambda: None)
        stop = threading.Event()

        def peer() -> None:  # a process that sends at its own pace
            for _ in range(30):
                if stop.wait(0.05):
                    return
                loop.queue.push("t", "", b"")

        sender = threading.Thread(target=peer, daemon=True)
        start = time.monotonic()
        sender.start()
        try:
            loop.run_until(lambda: len(got) == 30, 1.0, "the peer", idle=idle)
        finally:
            stop.set()
            sender.join(timeout=5.0)
        return time.monotonic() - start

    assert wait(idle=True) > 1.0  # longer than the deadline, yet no DeadlinePassed
    with pytest.raises(DeadlinePassed):
        wait(idle=False)


@pytest.mark.fast
def test_a_watched_token_that_vanishes_ends_the_node_and_names_its_role() -> None:
    loop = _loop()
    seen: list[tuple[str, bool]] = []
    loop.on_liveliness = lambda key, alive: seen.append((key, alive))
    for key in ("r/alive/world", "r/alive/agent/2", "r/alive/orchestrator"):
        loop.queue.push(ALIVE, key, b"put")
    loop.run_until(lambda: len(loop.present) == 3, 5.0, "three tokens")
    loop.watch_present({"r/alive/world": "world", "r/alive/leader": "leader"})  # no leader here
    assert set(loop.watched) == {"r/alive/world"}
    loop.queue.push(ALIVE, "r/alive/agent/2", b"delete")  # not watched: only tracked
    loop.queue.push(ALIVE, "r/alive/world", b"delete")
    with pytest.raises(PeerLeft, match="the world left") as exc:
        loop.run_until(lambda: False, 5.0, "the end")
    assert exc.value.role == "world"
    assert loop.present == {"r/alive/orchestrator"}
    assert seen[-2:] == [("r/alive/agent/2", False), ("r/alive/world", False)]
    loop.unwatch()
    loop.queue.push(ALIVE, "r/alive/orchestrator", b"delete")
    loop.run_until(lambda: not loop.present, 5.0, "the orchestrator to go")  # the normal end now


@pytest.mark.fast
def test_a_watched_token_with_a_grace_may_come_back_in_time() -> None:
    loop = _loop()
    loop.queue.push(ALIVE, "r/alive/orchestrator", b"put")
    loop.run_until(lambda: bool(loop.present), 5.0, "the token")
    loop.watch("r/alive/orchestrator", "orchestrator", grace_s=0.3)
    loop.queue.push(ALIVE, "r/alive/orchestrator", b"delete")
    loop.queue.push(ALIVE, "r/alive/orchestrator", b"put")  # back within the grace
    loop.run_until(lambda: False, 0.6, "nothing", on_timeout=lambda: None)  # no PeerLeft
    loop.queue.push(ALIVE, "r/alive/orchestrator", b"delete")
    start = time.monotonic()
    with pytest.raises(PeerLeft):
        loop.run_until(lambda: False, None, "the orchestrator's grace")  # bounded by the watch
    assert 0.3 <= time.monotonic() - start < 3.0


@pytest.mark.fast
def test_a_wait_without_a_deadline_needs_a_watched_peer() -> None:
    with pytest.raises(ValueError, match="without a deadline"):
        _loop().run_until(lambda: False, None, "forever")


@pytest.mark.fast
def test_a_stop_request_ends_any_wait_and_a_last_drain_takes_the_rest() -> None:
    loop = _loop()
    got: list[str] = []
    loop.on("a", lambda key, payload: got.append(key))
    loop.queue.push("a", "1", b"")
    loop.queue.push("stop", "", b"143")
    loop.queue.push("a", "2", b"")
    with pytest.raises(StopRequested) as exc:
        loop.run_until(lambda: False, 5.0, "the end")
    assert exc.value.code == 143 and loop.stopped == 143 and got == ["1"]
    loop.queue.push("stop", "", b"130")
    loop.drain()  # what is queued is handled; a stop no longer raises
    assert got == ["1", "2"] and loop.stopped == 130


@pytest.mark.fast
def test_timers_run_while_waiting_and_a_time_dependent_ready_is_seen() -> None:
    loop = _loop()
    calls: list[float] = []
    loop.every(0.05, lambda: calls.append(time.monotonic()))
    start = time.monotonic()
    loop.run_until(lambda: time.monotonic() - start >= 0.3, 10.0, "0.3 s to pass")
    took = time.monotonic() - start
    assert 0.3 <= took < 2.0, took  # not the 10 s deadline: no input ever came
    assert len(calls) >= 3


# --------------------------------------------------------------------------------------------
# BatchedQueue on a real Zenoh session
# --------------------------------------------------------------------------------------------


@pytest.mark.processes
def test_the_batched_queue_delivers_every_sample_in_order_and_wakes_at_a_stop() -> None:
    endpoint = listen_endpoint(free_port())
    with open_session(ZenohOptions(listen=(endpoint,), gossip=False)) as session:
        loop = NodeLoop(session, BatchedQueue(0.005, 1 << 14))
        got: list[bytes] = []
        loop.subscribe("nodeloop/test/data", lambda key, payload: got.append(payload))
        loop.subscribe_liveliness("nodeloop/test/alive/**")
        pub = declare_publisher(session, "nodeloop/test/data")
        for i in range(2000):
            pub.put(i.to_bytes(2, "big"))
        loop.run_until(lambda: len(got) == 2000, 10.0, "2000 samples")
        assert got == [i.to_bytes(2, "big") for i in range(2000)]
        token = session.liveliness().declare_token("nodeloop/test/alive/a")
        loop.run_until(lambda: "nodeloop/test/alive/a" in loop.present, 10.0, "the token")
        token.undeclare()
        loop.run_until(lambda: not loop.present, 10.0, "the token to go")
        loop.queue.push("stop", "", b"143")
        start = time.monotonic()
        with pytest.raises(StopRequested):
            loop.run_until(lambda: False, 10.0, "the stop")
        assert time.monotonic() - start < 1.0
        loop.close()


# --------------------------------------------------------------------------------------------
# ChannelQueue (transport/channels.py) on a real Zenoh session: what wakes a blocked recv()
# --------------------------------------------------------------------------------------------


def _channel_loop(session: Any) -> tuple[NodeLoop, list[bytes], list[bytes]]:
    loop = NodeLoop(session)  # the default queue: ChannelQueue
    hot: list[bytes] = []
    cold: list[bytes] = []
    loop.subscribe("chq/test/hot", lambda key, payload: hot.append(payload), hot=True)
    loop.subscribe("chq/test/cold", lambda key, payload: cold.append(payload))
    loop.subscribe_liveliness("chq/test/alive/**")
    return loop, hot, cold


@pytest.mark.processes
def test_the_channel_queue_wakes_a_blocked_wait_for_every_kind_of_input() -> None:
    """The main thread blocks in Rust on the hot channel; a hot sample, a cold one, a token,
    the wait's deadline and a stop request each end that block, and each in well under its
    deadline (a wake-up is one local put)."""
    endpoint = listen_endpoint(free_port())
    with open_session(ZenohOptions(listen=(endpoint,), gossip=False)) as session:
        loop, hot, cold = _channel_loop(session)
        pub_hot = declare_publisher(session, "chq/test/hot")
        pub_cold = declare_publisher(session, "chq/test/cold")

        def later(fn: Any, delay: float = 0.2) -> threading.Timer:
            t = threading.Timer(delay, fn)
            t.start()
            return t

        tokens: list[Any] = []  # kept alive while the loop looks at it
        for what, fire, ready in (
            ("a hot sample", lambda: pub_hot.put(b"h"), lambda: hot == [b"h"]),
            ("a cold sample", lambda: pub_cold.put(b"c"), lambda: cold == [b"c"]),
            (
                "a token",
                lambda: tokens.append(session.liveliness().declare_token("chq/test/alive/x")),
                lambda: "chq/test/alive/x" in loop.present,
            ),
        ):
            start = time.monotonic()
            later(fire)
            loop.run_until(ready, 20.0, what)
            assert time.monotonic() - start < 10.0, what
        start = time.monotonic()
        with pytest.raises(DeadlinePassed):
            loop.run_until(lambda: False, 0.3, "nothing")
        assert 0.3 <= time.monotonic() - start < 5.0
        later(lambda: loop.queue.push("stop", "", b"143"))
        start = time.monotonic()
        with pytest.raises(StopRequested):
            loop.run_until(lambda: False, 20.0, "the stop")
        assert time.monotonic() - start < 10.0
        loop.close()


@pytest.mark.processes
def test_a_sigterm_ends_a_wait_blocked_inside_zenoh() -> None:
    """A Python signal handler cannot run while the main thread blocks in Rust: the signal's
    byte on the wakeup fd wakes the waker, which wakes the main thread, and the handler's stop
    ends the wait."""
    from formation.transport.lifetime import install_stop_signals

    previous = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    endpoint = listen_endpoint(free_port())
    try:
        with open_session(ZenohOptions(listen=(endpoint,), gossip=False)) as session:
            loop, _hot, _cold = _channel_loop(session)
            install_stop_signals(loop.queue)
            threading.Timer(0.3, lambda: signal.raise_signal(signal.SIGTERM)).start()
            start = time.monotonic()
            with pytest.raises(StopRequested) as exc:
                loop.run_until(lambda: False, 30.0, "a signal")
            assert exc.value.code == 143 and time.monotonic() - start < 10.0
            loop.close()
    finally:
        signal.signal(signal.SIGTERM, previous[0])
        signal.signal(signal.SIGINT, previous[1])
        lifetime._requested.clear()  # this process's stop was the test's, not the next test's


@pytest.mark.processes
def test_a_flood_on_a_hot_key_drops_its_oldest_and_never_blocks_the_session() -> None:
    """A stranger floods a hot key far past its ring: the oldest are dropped, Zenoh's receive
    thread never blocks (a token still comes through), and what is left is the newest."""
    from formation.transport.channels import ChannelQueue

    endpoint = listen_endpoint(free_port())
    with open_session(ZenohOptions(listen=(endpoint,), gossip=False)) as session:
        loop = NodeLoop(session, ChannelQueue(depth=64))
        got: list[int] = []
        loop.subscribe(
            "chq/test/flood",
            lambda key, payload: got.append(int.from_bytes(payload, "big")),
            hot=True,
        )
        loop.subscribe_liveliness("chq/test/alive/**")
        pub = declare_publisher(session, "chq/test/flood")
        for i in range(1, 5001):
            pub.put(i.to_bytes(2, "big"))
        token = session.liveliness().declare_token("chq/test/alive/y")
        loop.run_until(lambda: "chq/test/alive/y" in loop.present, 20.0, "the token")
        loop.run_until(lambda: 5000 in got, 20.0, "the last sample")
        assert len(got) <= 64 + 1 and got == sorted(got), got[:5]
        del token
        loop.close()


# --------------------------------------------------------------------------------------------
# The recorder process on the node loop
# --------------------------------------------------------------------------------------------


class Recorder:
    """``python -m formation.recorder`` started by hand, linked to this test's session (which plays
    the orchestrator's part where a test wants it)."""

    def __init__(self, tmp: Path, join_timeout: float = 10.0) -> None:
        sc = load_scenario("paper-example-1")
        spec = tmp / "scenario.json"
        spec.write_text(json.dumps({"source": sc.source, "raw": dict(sc.raw)}, default=str))
        self.keys = Keys(f"nodeloop-{uuid.uuid4().hex[:8]}")
        self.log, self.summary = tmp / "run.mcap", tmp / "recording.json"
        self.endpoint = listen_endpoint(free_port())
        self.session = open_session(ZenohOptions(listen=(self.endpoint,), gossip=False))
        self.seen: queue.SimpleQueue[tuple[str, bool]] = queue.SimpleQueue()

        def on_alive(sample: Any) -> None:
            self.seen.put((str(sample.key_expr), str(sample.kind).upper().endswith("PUT")))

        self.live = self.session.liveliness().declare_subscriber(
            self.keys.alive("recorder"), on_alive, history=True
        )
        self.proc = subprocess.Popen(
            module_cmd(
                "recorder",
                "--run",
                self.keys.run_id,
                "--scenario-json",
                spec,
                "--out",
                self.log,
                "--summary",
                self.summary,
                "--join-timeout",
                join_timeout,
                "--connect",
                self.endpoint,
                "--no-gossip",
                "--nice",
                0,
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )

    def wait_listening(self, timeout_s: float = 30.0) -> None:
        try:
            key, alive = self.seen.get(timeout=timeout_s)
        except queue.Empty:
            pytest.fail(f"the recorder's token did not show within {timeout_s:g} s")
        assert alive and key == self.keys.alive("recorder")

    def finish(self, timeout_s: float) -> dict[str, Any]:
        try:
            _out, err = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.communicate()
            pytest.fail(f"the recorder did not end within {timeout_s:g} s")
        assert self.proc.returncode == 0, err
        return json.loads(self.summary.read_text())

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()
        del self.live
        self.session.close()


@pytest.fixture
def recorder(tmp_path: Path) -> Any:
    made: list[Recorder] = []

    def make(**kwargs: Any) -> Recorder:
        made.append(Recorder(tmp_path, **kwargs))
        return made[-1]

    yield make
    for r in made:
        r.close()


def _messages_in(path: Path, topic: str) -> int:
    """Messages on ``topic`` readable now in a log its writer still holds open."""
    from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    ids: set[int] = set()
    count = 0
    with open(path, "rb") as fh:
        try:
            for record in StreamReader(fh, skip_magic=False, emit_chunks=False).records:
                if isinstance(record, Channel) and record.topic == topic:
                    ids.add(record.id)
                elif isinstance(record, Message) and record.channel_id in ids:
                    count += 1
        except (EndOfFile, RecordLengthLimitExceeded):  # the open chunk at the end
            return count
    return count


@pytest.mark.processes
def test_the_recorder_flushes_while_it_waits_and_ends_when_its_orchestrator_leaves(
    recorder: Any,
) -> None:
    r = recorder()
    token = r.session.liveliness().declare_token(r.keys.alive("orchestrator"))
    r.wait_listening()
    pub = declare_publisher(r.session, r.keys.events)
    pub.put(Event(0, 0, "join", followers=(1, 2, 3, 4, 5)).encode())
    # One small message and then silence: only the writer's periodic flush (every 0.2 s, a timer
    # of the node loop) puts it in the file while the recorder waits.
    end = time.monotonic() + 10.0
    while _messages_in(r.log, r.keys.events) < 1:
        assert time.monotonic() < end, "the event never reached the file while the recorder waited"
        time.sleep(0.05)  # polling a file from outside, with a deadline
    assert r.proc.poll() is None
    token.undeclare()
    gone = time.monotonic()
    summary = r.finish(15.0)
    assert time.monotonic() - gone >= 1.0  # the orchestrator's grace
    assert summary["note"] == "the orchestrator left before the run's end"
    assert summary["received_by_key"] == {"events": 1} and summary["messages_lost"] == 0


@pytest.mark.processes
def test_the_recorder_without_an_orchestrator_ends_at_the_join_deadline(recorder: Any) -> None:
    r = recorder(join_timeout=1.0)
    r.wait_listening()
    summary = r.finish(15.0)
    want = f"waited 1 s for the orchestrator of run {r.keys.run_id} before the run's end"
    assert summary["note"] == want


@pytest.mark.processes
def test_a_sigterm_ends_the_recorder_with_a_closed_log(recorder: Any) -> None:
    from mcap.reader import make_reader

    r = recorder()
    token = r.session.liveliness().declare_token(r.keys.alive("orchestrator"))
    r.wait_listening()
    r.proc.send_signal(signal.SIGTERM)
    summary = r.finish(10.0)
    assert summary["note"] == "stopped by signal 15 before the run's end"
    with open(r.log, "rb") as fh:
        meta = {m.name for m in make_reader(fh).iter_metadata()}
    assert META_RECORDING in meta, meta  # the counts: written at the end, then the file closed
    token.undeclare()
