"""Hostile peer sessions on 127.0.0.1 against a real run (docs/architecture.md, "Threat
model"; docs/multi-host.md, "TLS"). The unit tests of the accept function are
tests/test_accept.py.

* Without TLS the listeners let in only the run's own sessions: a client-mode stranger at
  follower 1's neighbour listener, which a peer would broker for, reaches no process (and with
  that policy off, the positive control, its puts reach the world and follower 1's neighbours).
* A stranger that claims a session id of the run (follower 4's: ids are no secret) links to
  follower 1's neighbour listener and puts wildcards, numbers that are not float64, ticks out of
  the window: every one is dropped by cause and the trajectory is the reference's, bit for bit.
  A well-formed forgery for follower 1's current tick is a conflict: the run (emulated links)
  stops naming the key and the tick; with network links it is counted and flagged in the row.
* With ``--tls`` a host of the run that runs none of the followers puts each wildcard form that
  intersects follower 2's keys on both hubs and on follower 1's listener: Zenoh's access control
  denies every one (nothing reaches any process, the trajectory is the reference's); with the
  access control of before (deny rules), the same puts reach follower 1's subscriptions.
"""

from __future__ import annotations

import dataclasses
import json
import queue
import time
from pathlib import Path
from typing import Any

import msgpack
import pytest

from formation.contract.errors import RunFailed
from formation.contract.keys import PUBLISHES, Keys, follower_publishes
from formation.contract.messages.lockstep import decode_nbr, encode_nbr
from formation.contract.messages.wire import pack
from formation.orchestrator import run, simulate
from formation.orchestrator.certs import make_certs
from formation.orchestrator.placement import Placement
from formation.orchestrator.recording import RecordOptions
from formation.transport.options import ZenohOptions
from formation.transport.session import declare_publisher, open_session
from tests.helpers import (  # noqa: F401 (fixture)
    ReportingThread,
    assert_same_trajectory,
    no_orphans,
    star_port,
)

pytestmark = pytest.mark.processes

T = 3.0  # simulated s, paced at real time (the world's ticks follow the wall clock)
SHORT = [f"run.T={T:g}"]
PACED = RecordOptions(speed=1.0)  # no file, no live view: the world paced at real time


def child_args(run_id: str, fid: int, deadline_s: float = 20.0) -> list[str]:
    """The command line of follower ``fid`` of run ``run_id`` (read from /proc)."""
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        for proc in Path("/proc").iterdir():
            if not proc.name.isdigit():
                continue
            try:
                args = (proc / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            words = [a.decode(errors="replace") for a in args]
            if (
                "formation.agent" in words
                and run_id in words
                and words[words.index("--id") + 1] == str(fid)
            ):
                return words
        time.sleep(0.05)  # polling /proc for a child that is being spawned; bounded above
    raise TimeoutError(f"no follower {fid} of run {run_id} after {deadline_s:g} s")


def listen_endpoint(run_id: str, fid: int) -> str:
    """Where follower ``fid`` listens for its neighbours (its --listen)."""
    words = child_args(run_id, fid)
    return words[words.index("--listen") + 1]


def session_id(run_id: str, fid: int) -> tuple[tuple[str, str], ...]:
    """Follower ``fid``'s Zenoh session id, as the ``extra`` of options that claim it: a
    stranger that knows it (any process of the host can read a command line) is let in."""
    words = child_args(run_id, fid)
    for i, word in enumerate(words[:-1]):
        if word == "--zenoh-set" and words[i + 1].startswith("id="):
            return (("id", words[i + 1][3:]),)
    raise AssertionError(f"follower {fid} has no session id: {words}")


# The processes a put of ``stranger_puts`` reaches when a listener passes it on (the world, and
# follower 1's neighbours 2 and 3): a stranger that puts at once waits for their liveliness tokens
# first (ZENOH-NOTES.md, "Pitfalls" 1: a put from a session just opened, sent before the session
# has heard of the receivers, is lost; each process declares its subscribers before its token).
RECEIVERS = (("world", None), ("agent", 2), ("agent", 3))


class Stranger(ReportingThread):
    """A Zenoh session of no process of the run: ``options(keys)`` says how it links (once the
    run ticks); it follows follower 1's own data (agent/1/nbr, which it gets as a subscriber on
    follower 1's listener) to learn the tick (``at_tick``; None: it puts as soon as it has seen
    the liveliness tokens of ``RECEIVERS``, which a stranger may watch), and puts
    ``puts(keys, k)``."""

    def __init__(self, keys: Keys, options: Any, puts: Any, at_tick: int | None = 20) -> None:
        super().__init__("stranger")
        self.keys, self.options, self.puts, self.at_tick = keys, options, puts, at_tick
        self.sent: list[tuple[str, int]] = []  # (key, tick it was sent at)

    def _run(self) -> None:
        opts = dataclasses.replace(self.options(self.keys), gossip=False, connect_timeout_s=20.0)
        ticks: queue.SimpleQueue[int] = queue.SimpleQueue()
        tokens: queue.SimpleQueue[str] = queue.SimpleQueue()
        with open_session(opts) as s:
            sub = s.declare_subscriber(
                self.keys.agent_nbr(1), lambda smp: ticks.put(_tick_of(smp.payload.to_bytes()))
            )
            live = s.liveliness().declare_subscriber(
                self.keys.alive_all,
                lambda smp: (
                    tokens.put(str(smp.key_expr)) if "PUT" in str(smp.kind).upper() else None
                ),
                history=True,
            )
            k = -1
            end = time.monotonic() + 30.0
            while self.at_tick is not None and k < self.at_tick:
                k = max(k, ticks.get(timeout=max(end - time.monotonic(), 0.01)))
            wanted = {self.keys.alive(role, i) for role, i in RECEIVERS}
            seen: set[str] = set()
            while self.at_tick is None and not wanted <= seen:
                try:
                    seen.add(tokens.get(timeout=max(end - time.monotonic(), 0.01)))
                except queue.Empty:
                    raise TimeoutError(
                        f"the stranger saw no token of {sorted(wanted - seen)} within 30 s"
                    ) from None
            for key, payload in self.puts(self.keys, k):
                pub = declare_publisher(s, key)
                pub.put(payload)
                del pub
                self.sent.append((key, k))
            if self.at_tick is None:  # let the puts travel before the session closes
                flushed = time.monotonic() + 1.0
                while time.monotonic() < flushed:
                    time.sleep(0.1)
            del sub, live


def _tick_of(payload: bytes) -> int:
    return decode_nbr(payload, 2).k


def nbr(keys: Keys, j: int, k: int, p: float = 0.0, **changes: Any) -> bytes:
    payload = encode_nbr(k, 0, j, [p, p], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0])
    if changes:
        obj = msgpack.unpackb(payload, raw=False)
        obj.update(changes)
        payload = pack(obj)
    return payload


# ---- without TLS ------------------------------------------------------------------------------

# What the stranger puts (on follower 1's listener, every put reaching only follower 1: a peer
# does not pass a peer's puts on) and what follower 1 counts for it.
WILDCARDS = {  # key expression (after the run's prefix, or whole) -> follower 1's deliveries
    "agent/*/nbr": 2,  # its subscriptions of agent/2/nbr and agent/3/nbr
    "agent/$*2/nbr": 1,
    "formation/*/agent/*/nbr": 2,
    "**": 4,  # the run's whole space: its inbox, the events, both neighbours' data
}


def malformed_puts(keys: Keys, k: int) -> list[tuple[str, bytes]]:
    exact = keys.agent_nbr(2)
    out = [
        (ke if ke.startswith("formation/") else keys.at(ke), nbr(keys, 2, k)) for ke in WILDCARDS
    ]
    zero = [0.0] * 8
    out += [
        (exact, nbr(keys, 2, k, d=[1] + zero[1:])),  # an int
        (exact, nbr(keys, 2, k, d=[True] + zero[1:])),  # a bool
        (exact, nbr(keys, 2, k, d=[2**64 - 1] + zero[1:])),  # a uint64
        (exact, nbr(keys, 2, k, d=[float("nan")] + zero[1:])),
        (exact, nbr(keys, 2, 10**6)),  # too early
        (exact, nbr(keys, 2, -5)),  # stale
    ]
    return out


MALFORMED_DROPS = {
    "key": sum(WILDCARDS.values()),
    "int": 1,
    "bool": 1,
    "uint64": 1,
    "nonfinite": 1,
    "early": 1,
    "stale": 1,
}


def insider(keys: Keys) -> ZenohOptions:
    """A peer at follower 1's listener with follower 4's session id (4 is no neighbour of 1:
    the listener has no session of that id yet)."""
    return ZenohOptions(
        connect=(listen_endpoint(keys.run_id, 1),), extra=session_id(keys.run_id, 4)
    )


def _attack_run(
    puts: Any, overrides: list[str], options: Any = insider, at_tick: int | None = 20
) -> tuple[Any, list[Stranger]]:
    strangers: list[Stranger] = []

    def on_running(keys: Keys, _startup_s: float) -> None:
        stranger = Stranger(keys, options, puts, at_tick)
        stranger.start()
        strangers.append(stranger)

    try:
        res: Any = run("paper-example-1", overrides=overrides, on_running=on_running, record=PACED)
    except RunFailed as exc:
        res = exc
    for stranger in strangers:
        stranger.join(timeout=30)
        assert not stranger.is_alive(), "the stranger did not finish"
        assert stranger.error is None, f"the stranger failed: {stranger.error!r}"
    return res, strangers


def test_a_strangers_wildcards_bad_numbers_and_wrong_ticks_are_dropped_by_cause():
    ref = simulate("paper-example-1", overrides=SHORT)
    res, (stranger,) = _attack_run(malformed_puts, SHORT)
    assert not isinstance(res, RunFailed), res
    assert len(stranger.sent) == len(malformed_puts(Keys("x"), 0))
    dropped = {cause: n for cause, n in res.info["messages_dropped_by_cause"].items() if n}
    assert dropped == MALFORMED_DROPS, res.info["messages_dropped_by_cause"]
    assert res.row()["conflicts"] == []
    assert_same_trajectory(res.trajectory, ref.trajectory)


def forged_puts(keys: Keys, k: int) -> list[tuple[str, bytes]]:
    """Well-formed data of follower 2 for follower 1's current tick and the next ones (k: the
    tick of follower 1's latest data): within follower 1's window, whatever came first."""
    return [(keys.agent_nbr(2), nbr(keys, 2, t, 1e-3)) for t in range(k - 1, k + 3)]


def test_a_forgery_with_emulated_links_stops_the_run_naming_the_key_and_the_tick():
    res, (stranger,) = _attack_run(forged_puts, SHORT)
    assert isinstance(res, RunFailed), "the run went on with two different data of one tick"
    assert res.exit_code == 1, res
    assert "follower 1 got two different messages on agent/2/nbr for tick " in str(res), res


def test_a_forgery_with_network_links_is_counted_and_flagged_in_the_row():
    res, (stranger,) = _attack_run(forged_puts, [*SHORT, "run.links=network"])
    assert not isinstance(res, RunFailed), res
    row = res.row()
    assert row["messages_dropped_by_cause"].get("conflict", 0) >= 1, row
    assert row["conflicts"] and {c["receiver"] for c in row["conflicts"]} == {"agent/1"}, row
    assert {c["key"] for c in row["conflicts"]} == {"agent/2/nbr"}, row


def stranger_puts(keys: Keys, _k: int) -> list[tuple[str, bytes]]:
    """On keys follower 1 does not subscribe to: only if passed on do they reach anyone (the
    world: agent/2/out, leader/state; follower 1's neighbours: agent/1/nbr)."""
    junk = b"\xc1 a stranger"
    return [(keys.agent_out(2), junk), (keys.leader_state, junk), (keys.agent_nbr(1), junk)]


def client_stranger(keys: Keys) -> ZenohOptions:
    """A client session, with an id of its own, at follower 1's neighbour listener."""
    return ZenohOptions(connect=(listen_endpoint(keys.run_id, 1),), mode="client")


def test_no_listener_passes_a_strangers_puts_on():
    """A peer brokers for its clients: a client at follower 1's listener would reach the world and
    follower 1's neighbours through it. The listeners let in only the run's sessions, so nothing
    of the stranger reaches any process."""
    res, (stranger,) = _attack_run(stranger_puts, SHORT, client_stranger, at_tick=None)
    assert not isinstance(res, RunFailed), res
    assert len(stranger.sent) == 3
    dropped = {cause: n for cause, n in res.info["messages_dropped_by_cause"].items() if n}
    assert dropped == {}, f"a stranger's put was passed on: {dropped}"


def test_without_the_run_sessions_policy_a_listener_passes_a_clients_puts_on(monkeypatch):
    """The positive control: the same stranger, the listeners' policy switched off."""
    monkeypatch.setattr(
        "formation.orchestrator.network.run_sessions_acl", lambda _zids: '{"enabled": false}'
    )
    res, _ = _attack_run(stranger_puts, SHORT, client_stranger, at_tick=None)
    assert not isinstance(res, RunFailed), res
    dropped = {cause: n for cause, n in res.info["messages_dropped_by_cause"].items() if n}
    assert dropped == {"undecodable": 4}, dropped  # the world's two, follower 2's and 3's


# ---- the leader's clock and the recorder's inputs ----------------------------------------------


class ClockAndBookForger(ReportingThread):
    """With the orchestrator's guest id (no secret: docs/architecture.md, "Threat model"): a
    client at the world's listener, which the world brokers for, puts clocks the leader must
    drop; a peer at the recorder's listener puts byes and events the recorder must keep out of
    its books. Each waits for the token its target declares after its subscribers."""

    def __init__(self, keys: Keys, port: int) -> None:
        super().__init__("forger")
        self.keys, self.port = keys, port

    def _session(self, mode: str, port: int, role: str) -> Any:
        from formation.orchestrator.access import guest_session_id
        from formation.transport.session import declare_liveliness_subscriber

        opts = ZenohOptions(
            connect=(f"tcp/127.0.0.1:{port}",),
            mode=mode,
            gossip=False,
            connect_timeout_s=20.0,
            extra=(("id", json.dumps(guest_session_id(self.keys.run_id))),),
        )
        session = open_session(opts).__enter__()
        seen: queue.SimpleQueue[bool] = queue.SimpleQueue()
        watch = declare_liveliness_subscriber(
            session, self.keys.alive(role), lambda smp: seen.put(True)
        )
        seen.get(timeout=20.0)  # its token: its subscribers are known to this session
        del watch
        return session

    def _run(self) -> None:
        from formation.contract.messages.control import Bye
        from formation.contract.messages.lockstep import Clock

        keys = self.keys
        clock = Clock(10**6, 0, 0.0).encode()
        with self._session("client", self.port + 1, "leader") as s:
            ticks: queue.SimpleQueue[int] = queue.SimpleQueue()
            sub = s.declare_subscriber(
                keys.world_clock, lambda smp: ticks.put(Clock.decode(smp.payload.to_bytes()).k)
            )
            k, end = 0, time.monotonic() + 30.0
            while k < 32:  # the leader is past tick 5: a clock of tick 5 is stale
                k = max(k, ticks.get(timeout=max(end - time.monotonic(), 0.01)))
            del sub
            for key, payload in [
                (keys.at("world/c$*"), Clock(16, 0, 0.16).encode()),  # a key expression
                (keys.world_clock, msgpack.packb({**msgpack.unpackb(clock), "src": 3})),
                (keys.world_clock, msgpack.packb({**msgpack.unpackb(clock), "t": 1})),  # an int
                (keys.world_clock, clock),  # too early
                (keys.world_clock, Clock(5, 0, 0.05).encode()),  # before the leader's window
            ]:
                declare_publisher(s, key).put(payload)
            self._flush(s, keys.alive("leader"))
        bye = Bye(1, 0, 3, {"sent_by_key": {"agent/3/out": 10**6}}).encode()
        with self._session("peer", self.port + 2, "recorder") as s:
            for key, payload in [
                (keys.at("bye/*"), bye),  # a key expression
                (keys.bye("stranger"), Bye(1, 0, "stranger", {}).encode()),  # no process
                (keys.bye("agent", 3), msgpack.packb({**msgpack.unpackb(bye), "src": 2})),
                (keys.events, b"\xc1 not msgpack"),
            ]:
                declare_publisher(s, key).put(payload)
            self._flush(s, keys.alive("recorder"))

    def _flush(self, session: Any, token: str) -> None:
        """The puts are on their way once a query after them is answered (one link: in order)."""
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not list(session.liveliness().get(token)):
            time.sleep(0.05)  # a liveliness query answered: the link is flushed; bounded above


def test_the_leaders_clock_and_the_recorders_books_drop_a_forgery_by_cause(tmp_path):
    ref = simulate("paper-example-1", overrides=SHORT)
    port = star_port()
    forgers: list[ClockAndBookForger] = []

    def on_running(keys: Keys, _startup_s: float) -> None:
        forger = ClockAndBookForger(keys, port)
        forger.start()
        forgers.append(forger)
        forger.join(timeout=60)  # the run waits here: the forgeries come before its end

    res = run(
        "paper-example-1",
        overrides=SHORT,
        zenoh=ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)),
        record=RecordOptions(path=tmp_path / "run.mcap"),
        on_running=on_running,
    )
    (forger,) = forgers
    assert not forger.is_alive() and forger.error is None, forger.error
    row = res.row()
    dropped = {cause: n for cause, n in row["messages_dropped_by_cause"].items() if n}
    assert dropped == {"key": 1, "sender": 1, "int": 1, "early": 1, "stale": 1}, dropped
    assert row["recording_dropped_by_cause"] == {"key": 2, "sender": 1, "undecodable": 1}, row
    assert row["messages_lost"] == 0 and row["exit_code"] == 0, row
    assert_same_trajectory(res.trajectory, ref.trajectory)


# ---- with TLS: the access control -------------------------------------------------------------

# Each form a host might put to reach follower 2's data: none is within lab2's own keys.
FORMS = ("agent/$*2/nbr", "agent/*/nbr", "formation/*/agent/*/nbr", "**")


def wildcard_puts(keys: Keys, k: int) -> list[tuple[str, bytes]]:
    return [
        (form if form.startswith("formation/") else keys.at(form), nbr(keys, 2, t, 1e-3))
        for form in FORMS
        for t in range(k - 1, k + 3)
    ]


def old_publish_acl(placement: Placement, home: str, names: Any, followers: Any) -> str | None:
    """The access control of before (deny rules over a default allow): the positive control.
    A deny of formation/*/agent/2/** does not include a put on agent/*/nbr, so Zenoh lets it
    through."""
    hosts = sorted({*names, *placement.machines} - {home})
    rules, subjects, policies = [], [], []
    for name in hosts:
        own = set(placement.manual)
        denied = [k for fid in followers if fid not in own for k in follower_publishes(fid)]
        for keys in PUBLISHES.values():
            denied += keys
        rules.append(
            {
                "id": f"not-of-{name}",
                "permission": "deny",
                "flows": ["ingress"],
                "messages": ["put", "delete", "liveliness_token"],
                "key_exprs": [f"formation/*/{k}" for k in denied],
            }
        )
        subjects.append({"id": f"host-{name}", "cert_common_names": [name]})
        policies.append(
            {"id": f"policy-{name}", "rules": [f"not-of-{name}"], "subjects": [f"host-{name}"]}
        )
    if not hosts:
        return None
    return json.dumps(
        {
            "enabled": True,
            "default_permission": "allow",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        }
    )


def _tls_attack(tmp_path: Path, puts: Any) -> tuple[Any, Stranger]:
    certs = tmp_path / "certs"
    make_certs(str(certs), ["local=127.0.0.1", "lab2=127.0.0.1"])
    port = star_port()
    hubs = [f"tls/127.0.0.1:{port}", f"tls/127.0.0.1:{port + 1}"]  # orchestrator, world
    lab2 = ZenohOptions(tls_dir=str(certs), tls_host="lab2")
    strangers: list[Stranger] = []

    def on_running(keys: Keys, _startup_s: float) -> None:
        stranger = Stranger(
            keys,
            lambda ks: dataclasses.replace(lab2, connect=(*hubs, listen_endpoint(ks.run_id, 1))),
            puts,
        )
        stranger.start()
        strangers.append(stranger)

    res = run(
        "paper-example-1",
        overrides=SHORT,
        zenoh=ZenohOptions(tls_dir=str(certs), listen=(hubs[0],)),
        on_running=on_running,
        record=PACED,
    )
    (stranger,) = strangers
    stranger.join(timeout=30)
    assert not stranger.is_alive() and stranger.error is None, stranger.error
    return res, stranger


def test_with_tls_no_wildcard_of_another_hosts_keys_passes_the_access_control(tmp_path):
    ref = simulate("paper-example-1", overrides=SHORT)
    res, stranger = _tls_attack(tmp_path, wildcard_puts)
    assert len(stranger.sent) == len(FORMS) * 4
    dropped = {cause: n for cause, n in res.info["messages_dropped_by_cause"].items() if n}
    assert dropped == {}, f"a wildcard put of lab2 reached a process of the run: {dropped}"
    assert_same_trajectory(res.trajectory, ref.trajectory)


def test_the_access_control_of_before_lets_the_same_wildcards_through(tmp_path, monkeypatch):
    """The positive control: the same test with the old deny rules. The puts reach follower 1's
    subscriptions (its accept function drops them by their key: tests/test_accept.py). (The
    run-wide ``**`` is left out here: it would reach the orchestrator's own subscriptions too.)"""
    monkeypatch.setattr("formation.orchestrator.network.publish_acl", old_publish_acl)

    def control_puts(keys: Keys, k: int) -> list[tuple[str, bytes]]:
        return [(key, payload) for key, payload in wildcard_puts(keys, k) if "**" not in key]

    res, _ = _tls_attack(tmp_path, control_puts)
    dropped = {cause: n for cause, n in res.info["messages_dropped_by_cause"].items() if n}
    assert dropped.get("key", 0) > 0, dropped
