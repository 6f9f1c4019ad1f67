"""Secured links: a peer with a wrong password or a foreign certificate can neither join a run
nor inject messages into it, and the refused process says so clearly. Real Zenoh on 127.0.0.1.

The live tests hold a run at real time (the world paced, ``--realtime``) and, while it ticks,
try each of the run's hubs (the orchestrator's endpoint and the world's: the run is a star, and
the world's endpoint is the orchestrator's port + 1 when that port is fixed) with the wrong
credentials, and assert the refusal itself: the endpoint answers but the session is refused,
not "nothing answers". A client with the right credentials, on the same hubs in the same run,
publishes bad messages on a follower's key and sees them counted as dropped by cause: the
rogue's path would have been seen, had it got in.
"""

from __future__ import annotations

import dataclasses
import json
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation.contract.keys import Keys
from formation.contract.messages.lockstep import Clock, encode_out
from formation.orchestrator import run, simulate
from formation.orchestrator.certs import make_certs
from formation.orchestrator.recording import RecordOptions
from formation.transport.options import ZenohOptions
from formation.transport.session import ConnectFailed, declare_publisher, open_session
from tests.helpers import (  # noqa: F401 (fixture)
    ReportingThread,
    assert_same_trajectory,
    hand_command,
    no_orphans,
    star_port,
)

pytestmark = pytest.mark.processes

FORMATION = [sys.executable, "-m", "formation.cli"]
T = 6.0  # simulated s; paced at real time, so the run ticks for T s of wall time
SHORT = [f"run.T={T:g}"]
ROGUE_TIMEOUT_S = 2.0  # a refused session is only known when Zenoh gives up trying
# What a rogue (or the insider) puts on follower 2's key: one undecodable message and one that
# claims to come from follower 3. The world drops both and counts each by its cause.
EXPECTED_DROPS = {"undecodable": 1, "sender": 1}


def bad_messages(keys: Keys, k: int, dim: int) -> list[tuple[str, bytes]]:
    z = np.zeros(dim)
    return [
        (keys.agent_out(2), b"\xc1 garbage \x00\xff"),
        (keys.agent_out(2), encode_out(k + 2, 0, 3, z + 1e6, z, z, z, z)),
    ]


def put_all(session: Any, puts: list[tuple[str, bytes]]) -> None:
    for key, payload in puts:
        pub = declare_publisher(session, key)  # CongestionControl.BLOCK, as the run's own
        pub.put(payload)
        del pub


@dataclasses.dataclass
class Secured:
    """A run's security flags, the insider's (right) options and the rogues' (wrong) ones."""

    run: ZenohOptions  # what the orchestrator gets (listen filled in by the test)
    good: ZenohOptions
    rogues: dict[str, ZenohOptions]
    proto: str


def secured(mode: str, tmp_path: Path) -> Secured:
    if mode == "password":
        good, bad = tmp_path / "auth.txt", tmp_path / "bad.txt"
        good.write_text("alice:correct-horse\n")
        bad.write_text("alice:wrong\n")
        right = ZenohOptions(auth_file=str(good))
        return Secured(
            run=right,
            good=right,
            proto="tcp",
            rogues={
                "wrong password": ZenohOptions(auth_file=str(bad)),
                "no credentials": ZenohOptions(),
            },
        )
    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    make_certs(str(ours), ["local=127.0.0.1"])
    make_certs(str(theirs), ["local=127.0.0.1"])  # a CA of their own
    return Secured(
        run=ZenohOptions(tls_dir=str(ours)),
        proto="tls",
        good=ZenohOptions(tls_dir=str(ours), tls_host="local"),
        rogues={"foreign certificate": ZenohOptions(tls_dir=str(theirs), tls_host="local")},
    )


class Attack(ReportingThread):
    """Started at the run's tick 0. The insider links to both hubs and follows the world's clock;
    once the run ticks, every rogue tries every hub on its own, in parallel (and, should its
    session open, puts the bad messages); then the insider puts them itself."""

    def __init__(self, keys: Keys, hubs: tuple[str, ...], sec: Secured, dim: int) -> None:
        super().__init__("attack")
        self.keys, self.hubs, self.sec, self.dim = keys, hubs, sec, dim
        self.outcomes: dict[tuple[str, str], str] = {}
        self.k_start = -1
        self.k_after_rogues: int | None = None
        self.ended_during_attack = False

    def _run(self) -> None:
        clock: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        state = {"k": -1, "end": False}

        def tick(wait_for: int = -1, deadline_s: float = 0.0) -> int:
            """The world's latest tick: what its clock has said so far (waiting up to
            deadline_s until it says wait_for)."""
            end = time.monotonic() + deadline_s
            while True:
                try:
                    if state["k"] >= wait_for:
                        payload = clock.get_nowait()
                    else:
                        payload = clock.get(timeout=max(end - time.monotonic(), 0.0))
                except queue.Empty:
                    if state["k"] < wait_for:
                        raise TimeoutError(
                            f"the world's clock did not say tick {wait_for} within "
                            f"{deadline_s:g} s (at {state['k']})"
                        ) from None
                    return state["k"]
                msg = Clock.decode(payload)
                state["k"], state["end"] = max(state["k"], msg.k), state["end"] or msg.end

        insider = dataclasses.replace(
            self.sec.good, connect=self.hubs, gossip=False, connect_timeout_s=20.0
        )
        with open_session(insider) as s:
            sub = s.declare_subscriber(
                self.keys.world_clock, lambda smp: clock.put(smp.payload.to_bytes())
            )
            self.k_start = tick(wait_for=5, deadline_s=20.0)
            threads = [
                threading.Thread(target=self._rogue, args=(name, opts, hub), daemon=True)
                for name, opts in self.sec.rogues.items()
                for hub in self.hubs
            ]
            for th in threads:
                th.start()
            for th in threads:
                th.join(timeout=ROGUE_TIMEOUT_S + 20)
            self.k_after_rogues = tick()
            self.ended_during_attack = state["end"]
            put_all(s, bad_messages(self.keys, self.k_after_rogues, self.dim))
            del sub

    def _rogue(self, name: str, opts: ZenohOptions, hub: str) -> None:
        rogue = dataclasses.replace(
            opts, connect=(hub,), gossip=False, connect_timeout_s=ROGUE_TIMEOUT_S
        )
        try:
            with open_session(rogue) as s:
                put_all(s, bad_messages(self.keys, self.k_start, self.dim))
                self.outcomes[(name, hub)] = "the session opened (and the bad messages were put)"
        except ConnectFailed as exc:
            self.outcomes[(name, hub)] = str(exc)


@pytest.mark.parametrize("mode", ["password", "certificate"])
def test_a_rogue_is_refused_by_every_hub_of_a_live_run_and_an_insider_is_counted(tmp_path, mode):
    sec = secured(mode, tmp_path)
    port = star_port()
    # the orchestrator's endpoint, and the world's beside it (orchestrator/network.py)
    hubs = (f"{sec.proto}/127.0.0.1:{port}", f"{sec.proto}/127.0.0.1:{port + 1}")
    ref = simulate("paper-example-1", overrides=SHORT)
    attacks: list[Attack] = []

    def on_running(keys: Keys, startup_s: float) -> None:
        attack = Attack(keys, hubs, sec, ref.scenario.dim)
        attack.start()
        attacks.append(attack)

    res = run(
        "paper-example-1",
        overrides=SHORT,
        zenoh=dataclasses.replace(sec.run, listen=(hubs[0],)),
        on_running=on_running,
        record=RecordOptions(speed=1.0),
    )
    (attack,) = attacks
    attack.join(timeout=30)
    assert not attack.is_alive(), "the attack did not finish"
    assert attack.error is None, f"the attack failed: {attack.error!r}"
    ticks = res.scenario.run.ticks
    # Every attempt was over while the run still ticked, far enough from its end for the
    # insider's messages to be seen.
    k = attack.k_after_rogues
    assert not attack.ended_during_attack and k is not None and k < ticks - 100, (k, ticks)
    # The refusal itself, at each hub, for each rogue: the endpoint answers, the session is refused.
    tried = {(name, hub) for name in sec.rogues for hub in hubs}
    assert set(attack.outcomes) == tried, attack.outcomes
    for (name, hub), outcome in attack.outcomes.items():
        assert f"{hub} answers, but the Zenoh session was refused" in outcome, (name, hub, outcome)
        assert "nothing answers" not in outcome, (name, hub, outcome)
    # The insider's messages (the rogue's path) were seen and dropped by cause; nothing else was.
    dropped = {cause: n for cause, n in res.info["messages_dropped_by_cause"].items() if n}
    assert dropped == EXPECTED_DROPS, res.info
    assert res.info["messages_dropped"] == sum(EXPECTED_DROPS.values()), res.info
    assert_same_trajectory(res.trajectory, ref.trajectory)


@pytest.mark.parametrize("mode", ["password", "certificate"])
def test_refused_with_a_clear_message_while_the_right_one_joins(tmp_path, mode):
    """A run waits for a hand-started follower 3: the impostor, started while the run waits, is
    refused, saying why; the right one then joins and the run completes."""
    if mode == "password":
        good, bad = tmp_path / "auth.txt", tmp_path / "bad.txt"
        good.write_text("alice:correct-horse\n")
        bad.write_text("alice:wrong\n")
        run_flags, swap = ["--auth", str(good)], (str(good), str(bad))
    else:
        make_certs(str(tmp_path / "ours"), ["local=127.0.0.1"])
        make_certs(str(tmp_path / "theirs"), ["local=127.0.0.1"])
        run_flags = ["--tls", str(tmp_path / "ours")]
        swap = (str(tmp_path / "ours"), str(tmp_path / "theirs"))
    # --manual needs an address
    listen = f"{'tls' if mode == 'certificate' else 'tcp'}/127.0.0.1:{star_port()}"
    orch = subprocess.Popen(
        [
            *FORMATION,
            "run",
            "--set",
            "run.T=2",
            "--manual",
            "3",
            *run_flags,
            "--listen",
            listen,
            "--join-timeout",
            "60",
            "--json",
            "--no-record",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        args = hand_command(orch)
        if mode == "certificate":
            args += ["--tls-host", "local"]
        wrong = [swap[1] if a == swap[0] else a for a in args]
        wrong[wrong.index("--join-timeout") + 1] = "3"
        refused = subprocess.run(
            [sys.executable, "-m", "formation.agent", *wrong],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        assert orch.poll() is None, "the run ended before the impostor's attempt did"
        assert refused.returncode == 3, refused.stderr
        hubs = [wrong[i + 1] for i, a in enumerate(wrong) if a == "--connect"]
        for hub in hubs:
            assert f"{hub} answers, but the Zenoh session was refused" in refused.stderr, (
                refused.stderr
            )
        assert "nothing answers" not in refused.stderr, refused.stderr
        assert len(refused.stderr.strip().splitlines()) == 1, refused.stderr
        assert "Traceback" not in refused.stderr
        joined_ok = subprocess.run(
            [sys.executable, "-m", "formation.agent", *args],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        assert joined_ok.returncode == 0, joined_ok.stderr
        out, err = orch.communicate(timeout=120)
        assert orch.returncode == 0, err
        assert json.loads(out.strip().splitlines()[-1])["ticks"] == 200
    finally:
        stop(orch)


def test_a_refusal_is_told_as_one_also_when_the_run_ended_meanwhile(tmp_path):
    """docs/multi-host.md's case (issue 15): a follower with a wrong password keeps trying past
    the run's own join deadline; the run gives up and its listeners close; the follower, when
    its own deadline comes, still says the session was refused, not that nothing answers.
    Deadlines for a loaded machine: the run's (10 s) lets its own processes start and join and
    the impostor be refused; the impostor's (22 s, from its own start, after the run's) outlasts
    the run's end, its stop included."""
    good, bad = tmp_path / "auth.txt", tmp_path / "bad.txt"
    good.write_text("alice:correct-horse\n")
    bad.write_text("alice:wrong\n")
    orch = subprocess.Popen(
        [
            *FORMATION,
            "run",
            "--set",
            "run.T=2",
            "--manual",
            "3",
            "--auth",
            str(good),
            "--listen",
            f"tcp/127.0.0.1:{star_port()}",
            "--join-timeout",
            "10",
            "--json",
            "--no-record",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    follower = None
    try:
        args = [str(bad) if a == str(good) else a for a in hand_command(orch)]
        args[args.index("--join-timeout") + 1] = "22"
        follower = subprocess.Popen(
            [sys.executable, "-m", "formation.agent", *args],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        _, run_err = orch.communicate(timeout=60)
        assert orch.returncode == 3, "the run should have given up waiting for follower 3"
        # the run's side (item 9): not only "not joined", but that sessions were refused meanwhile
        assert "not joined after 10 s: agent 3 (started by hand)" in run_err, run_err
        assert (
            "sessions to this run's endpoints were refused meanwhile" in run_err
            and "--auth" in run_err
        ), run_err
        assert follower.poll() is None, "the follower gave up before the run did"
        _, err = follower.communicate(timeout=60)
        assert follower.returncode == 3, err
        hubs = [args[i + 1] for i, a in enumerate(args) if a == "--connect"]
        for hub in hubs:
            assert (
                f"{hub} answered, but the Zenoh session was refused" in err
                and "it answers no more (the run may have ended)" in err
            ), err
        # (issue 25) it said so at once too, naming what it presents: a line before the last,
        # while the run still waited
        lines = err.strip().splitlines()
        assert "nothing answers" not in err and len(lines) == 2, err
        assert "gave no Zenoh session within 3 s: refused there, likely: its password" in lines[0]
        assert f"--auth {bad}" in lines[0], lines[0]
    finally:
        stop(orch)
        if follower is not None:
            stop(follower)


def test_nothing_answers_is_not_a_refusal(tmp_path):
    """The other side of the diagnosis: no listener at all is "nothing answers", even with
    credentials that would be refused."""
    bad = tmp_path / "bad.txt"
    bad.write_text("alice:wrong\n")
    endpoint = f"tcp/127.0.0.1:{star_port()}"  # nobody listens there
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "formation.agent",
            "--id",
            "3",
            "--run",
            "nosuch",
            "--join-timeout",
            "1",
            "--connect",
            endpoint,
            "--auth",
            str(bad),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 3, proc.stderr
    assert f"nothing answers at {endpoint}" in proc.stderr, proc.stderr
    assert "refused" not in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


def stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=10)


def test_missing_certificate_is_a_clear_error(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "formation.agent",
            "--id",
            "1",
            "--run",
            "x",
            "--connect",
            "tls/127.0.0.1:9",
            "--tls",
            str(tmp_path),
            "--tls-host",
            "h9",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 2
    # the files host h9 needs, and the copy from the CA's host, not the CA's own ca.pem (issue 25)
    line = proc.stderr.strip()
    assert f"host h9's bundle is not there (no {Path(tmp_path) / 'h9'}/" in line, line
    assert "h9.pem and h9-key.pem" in line and f"scp -r CA_HOST:{Path(tmp_path) / 'h9'}" in line
    assert len(line.splitlines()) == 1, line


@pytest.mark.parametrize("spec", ["lab1", "=1.2.3.4", "a/b=1.2.3.4"])
def test_bad_certs_host_flag(tmp_path, spec):
    proc = subprocess.run(
        [*FORMATION, "certs", str(tmp_path), "--host", spec],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 2 and "expected NAME=ADDRESS" in proc.stderr


def test_certs_writes_one_bundle_per_host_and_the_ca_key_stays(tmp_path):
    """Issue 15, item 10: DIR/NAME/ holds exactly what host NAME needs (the CA certificate, its
    own certificate and key), the CA key is only in DIR, and each bundle verifies on its own."""
    proc = subprocess.run(
        [
            *FORMATION,
            "certs",
            str(tmp_path),
            "--host",
            "lab1=10.0.0.1",
            "--host",
            "lab2=lab2.example",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_file() and p.suffix == ".pem") == [
        "ca-key.pem",
        "ca.pem",
    ]
    for name in ("lab1", "lab2"):
        bundle = tmp_path / name
        assert sorted(p.name for p in bundle.iterdir()) == [
            "ca.pem",
            f"{name}-key.pem",
            f"{name}.pem",
        ]
        assert (bundle / f"{name}-key.pem").stat().st_mode & 0o077 == 0
        check = subprocess.run(
            ["openssl", "verify", "-CAfile", str(bundle / "ca.pem"), str(bundle / f"{name}.pem")],
            capture_output=True,
            text=True,
            timeout=30,
            check=False,
        )
        assert check.returncode == 0, check.stdout + check.stderr
    assert not list(tmp_path.rglob("*/ca-key.pem")), "a bundle holds the CA's key"


def test_an_openssl_failure_is_one_plain_line(tmp_path):
    (tmp_path / "ca.pem").write_text("not a certificate\n")  # an existing (broken) CA is reused
    (tmp_path / "ca-key.pem").write_text("not a key\n")
    proc = subprocess.run(
        [*FORMATION, "certs", str(tmp_path), "--host", "lab1=10.0.0.1"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "openssl x509 -req failed: " in lines[0], lines
    assert "['" not in lines[0] and "Traceback" not in proc.stderr, lines


def test_a_follower_hosts_certificate_may_publish_only_its_own_followers_keys(tmp_path):
    """Issue 15, item 12: with --tls the hubs hold an access-control policy by host. A peer with
    lab2's certificate (a host of the run, which runs none of followers 1-4) puts one undecodable
    message on follower 2's key and one on the world's events: both refused by the hubs (the
    world drops nothing for them, the log holds neither); the same on follower 5's key (started
    by hand: allowed from any host of the run) reaches the world and is dropped and counted."""
    from mcap.reader import make_reader

    make_certs(str(tmp_path / "certs"), ["local=127.0.0.1", "lab2=127.0.0.1", "lab3=127.0.0.1"])
    port = star_port()
    hubs = tuple(f"tls/127.0.0.1:{port + i}" for i in range(3))  # orchestrator, world, recorder
    orch = subprocess.Popen(
        [
            *FORMATION,
            "run",
            "--set",
            "run.T=4",
            "--realtime",
            "--manual",
            "5",
            "--listen",
            hubs[0],
            "--tls",
            str(tmp_path / "certs"),
            "--out",
            str(tmp_path / "rec"),
            "--json",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    follower = None
    try:
        args = hand_command(orch)
        run_id = args[args.index("--run") + 1]
        keys = Keys(run_id)
        follower = subprocess.Popen(
            [sys.executable, "-m", "formation.agent", *args, "--tls-host", "lab3"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        garbage = b"\xc1 from lab2 \x00"
        insider = ZenohOptions(
            connect=hubs,
            tls_dir=str(tmp_path / "certs"),
            tls_host="lab2",
            gossip=False,
            connect_timeout_s=30.0,
        )
        with open_session(insider) as s:
            seen: queue.SimpleQueue[str] = queue.SimpleQueue()
            live = s.liveliness().declare_subscriber(
                keys.alive("world"), lambda smp: seen.put(str(smp.kind)), history=True
            )
            assert "PUT" in seen.get(timeout=60).upper(), "the world's token was not seen"
            put_all(
                s,
                [
                    (keys.agent_out(2), garbage),
                    (keys.events, garbage),
                    (keys.agent_out(5), garbage),
                ],
            )
            del live
        out, err = orch.communicate(timeout=90)
        assert orch.returncode == 0, err
        assert follower.wait(timeout=30) == 0, follower.stderr.read() if follower.stderr else ""
    finally:
        stop(orch)
        if follower is not None:
            stop(follower)
    summary = json.loads(out.strip().splitlines()[-1])
    dropped = {cause: n for cause, n in summary["messages_dropped_by_cause"].items() if n}
    assert dropped == {"undecodable": 1}, (
        summary
    )  # follower 5's key only: 2's never reached the world
    with open(tmp_path / "rec" / "run.mcap", "rb") as fh:
        reader = make_reader(fh)
        from_lab2 = [(ch.topic) for _, ch, msg in reader.iter_messages() if msg.data == garbage]
    assert from_lab2 == [keys.agent_out(5)], (
        from_lab2
    )  # the recorder too: not follower 2's, not events
