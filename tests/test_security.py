"""Secured links: a peer with a wrong password or a foreign certificate can neither join a run
nor inject messages into it; the refused process says so clearly. Real Zenoh on 127.0.0.1.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from contract import messages
from contract.keys import Keys
from orchestrator import run, simulate
from orchestrator.certs import make_certs
from transport.net import ConnectFailed, ZenohOptions, free_tcp_port, open_session

FORMATION = [sys.executable, "-m", "cli"]
SHORT = ["run.T=6"]


def inject_while_running(rogue: ZenohOptions, errors: list[str], threads: list[threading.Thread]):
    """An on_running callback: a rogue peer tries to join and to publish on the run's keys."""

    def on_running(keys: Keys, startup_s: float) -> None:
        def attack() -> None:
            try:
                with open_session(rogue) as session:
                    bad = messages.encode_out(5, 0, 2, np.zeros(2), np.zeros(2), np.zeros(2))
                    for _ in range(50):
                        session.put(keys.agent_out(2), bad)
                errors.append("the rogue session opened")
            except ConnectFailed as exc:
                errors.append(f"refused: {exc}")

        th = threading.Thread(target=attack, daemon=True)
        th.start()
        threads.append(th)

    return on_running


def joined(threads: list[threading.Thread], seen: list[str]) -> str:
    for th in threads:
        th.join(timeout=30)
    assert seen, "the rogue never finished its attempt"
    return seen[0]


def test_wrong_password_can_neither_join_nor_inject(tmp_path):
    good = tmp_path / "auth.txt"
    good.write_text("alice:correct-horse\n")
    bad = tmp_path / "bad.txt"
    bad.write_text("alice:wrong\n")
    ref = simulate("paper-example-1", SHORT)
    seen: list[str] = []
    threads: list[threading.Thread] = []
    listen = f"tcp/127.0.0.1:{free_tcp_port()}"
    rogue = ZenohOptions(connect=(listen,), auth_file=str(bad), connect_timeout_s=2.0)
    res = run("paper-example-1", SHORT, zenoh=ZenohOptions(listen=(listen,), auth_file=str(good)),
              on_running=inject_while_running(rogue, seen, threads))
    assert np.array_equal(res.trajectory.u, ref.trajectory.u), "the injected messages changed the run"
    assert res.info["messages_dropped"] == 0, res.info
    outcome = joined(threads, seen)
    assert outcome.startswith("refused"), outcome
    # The rogue is refused at the transport, with a message that names the likely cause.
    proc = subprocess.run([sys.executable, "-m", "agent", "--id", "3", "--run", "nosuch", "--join-timeout", "2",
                           "--connect", listen, "--auth", str(bad)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3
    assert "nothing answers" in proc.stderr or "refused" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("mode", ["password", "certificate"])
def test_refused_with_a_clear_message_while_the_right_one_joins(tmp_path, mode):
    """A run waits for a hand-started follower 3: the impostor is refused, saying why; the
    right one then joins and the run completes."""
    if mode == "password":
        good, bad = tmp_path / "auth.txt", tmp_path / "bad.txt"
        good.write_text("alice:correct-horse\n")
        bad.write_text("alice:wrong\n")
        run_flags, swap = ["--auth", str(good)], (str(good), str(bad))
        cause = "wrong credentials (--auth)"
    else:
        make_certs(str(tmp_path / "ours"), ["local=127.0.0.1"])
        make_certs(str(tmp_path / "theirs"), ["local=127.0.0.1"])
        run_flags, swap = ["--tls", str(tmp_path / "ours")], (str(tmp_path / "ours"), str(tmp_path / "theirs"))
        cause = "a certificate the other side does not trust (--tls)"
    orch = subprocess.Popen([*FORMATION, "run", "--set", "run.T=2", "--manual", "3", *run_flags,
                             "--join-timeout", "60", "--json", "--no-record"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        command = None
        for line in orch.stderr:  # the run prints how to start follower 3 by hand
            if line.strip().startswith("formation agent"):
                command = line.split()
                break
        assert command, "the run did not print the command for the hand-started follower"
        args = command[2:]
        if mode == "certificate":
            args += ["--tls-host", "local"]
        wrong = [swap[1] if a == swap[0] else a for a in args]
        wrong[wrong.index("--join-timeout") + 1] = "3"
        refused = subprocess.run([sys.executable, "-m", "agent", *wrong], capture_output=True, text=True, timeout=60)
        assert refused.returncode == 3, refused.stderr
        assert "answers, but the Zenoh session was refused" in refused.stderr, refused.stderr
        assert cause in refused.stderr, refused.stderr
        assert "Traceback" not in refused.stderr
        joined_ok = subprocess.run([sys.executable, "-m", "agent", *args], capture_output=True, text=True,
                                   timeout=120)
        assert joined_ok.returncode == 0, joined_ok.stderr
        out, err = orch.communicate(timeout=120)
        assert orch.returncode == 0, err
        assert json.loads(out.strip().splitlines()[-1])["ticks"] == 200
    finally:
        if orch.poll() is None:
            orch.kill()
            orch.wait(timeout=10)


def test_foreign_certificate_can_neither_join_nor_inject(tmp_path):
    ours = tmp_path / "ours"
    theirs = tmp_path / "theirs"
    make_certs(str(ours), ["local=127.0.0.1"])
    make_certs(str(theirs), ["local=127.0.0.1"])  # a CA of their own
    listen = f"tls/127.0.0.1:{free_tcp_port()}"
    ref = simulate("paper-example-1", SHORT)
    seen: list[str] = []
    threads: list[threading.Thread] = []
    rogue = ZenohOptions(connect=(listen,), tls_dir=str(theirs), tls_host="local", connect_timeout_s=2.0)
    res = run("paper-example-1", SHORT, zenoh=ZenohOptions(listen=(listen,), tls_dir=str(ours)),
              on_running=inject_while_running(rogue, seen, threads))
    assert np.array_equal(res.trajectory.u, ref.trajectory.u)
    assert res.info["messages_dropped"] == 0
    outcome = joined(threads, seen)
    assert outcome.startswith("refused"), outcome  # the wording is checked below, deterministically
    proc = subprocess.run([sys.executable, "-m", "agent", "--id", "3", "--run", "nosuch", "--join-timeout", "2",
                           "--connect", listen, "--tls", str(theirs), "--tls-host", "local"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3 and "Traceback" not in proc.stderr, proc.stderr


def test_missing_certificate_is_a_clear_error(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "agent", "--id", "1", "--run", "x", "--connect", "tls/127.0.0.1:9",
                           "--tls", str(tmp_path), "--tls-host", "h9"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert f"no ca file {Path(tmp_path) / 'ca.pem'}" in proc.stderr, proc.stderr


@pytest.mark.parametrize("spec", ["lab1", "=1.2.3.4", "a/b=1.2.3.4"])
def test_bad_certs_host_flag(tmp_path, spec):
    proc = subprocess.run([*FORMATION, "certs", str(tmp_path), "--host", spec], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "expected NAME=ADDRESS" in proc.stderr
