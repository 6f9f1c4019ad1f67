"""Starting and stopping the processes of a run: never fork after zenoh.open (subprocess only),
every child in its own session (a Ctrl-C reaches only the orchestrator, which stops them), every
child told to die with its parent, and nothing left behind.
"""

from __future__ import annotations

import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from contract.hosts import Host
from transport.net import PARENT_PID_VAR, PDEATHSIG_EXEC


@dataclass
class Child:
    """One started process: its role ('world', 'leader', 'agent'), follower id, and log file."""

    role: str
    fid: int | None
    popen: subprocess.Popen[bytes]
    log_path: Path
    log: IO[bytes] = field(repr=False)
    generation: int = 1
    expected_exit: bool = False  # killed by a fault, or told it was lost: its exit is no failure
    host: Host | None = None  # None: this machine; else started over SSH on that host

    @property
    def where(self) -> str:
        """'on lab2 (10.0.0.2)' (started over SSH) or 'on this host'."""
        return "on this host" if self.host is None else f"on {self.host.name} ({self.host.address})"

    @property
    def name(self) -> str:
        base = self.role if self.fid is None else f"{self.role} {self.fid}"
        return base if self.generation == 1 else f"{base} #{self.generation}"

    def last_lines(self, n: int = 5) -> list[str]:
        try:
            lines = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return []
        return lines[-n:]


class Launcher:
    """Spawns ``python -m <role> ...`` children and reports each exit through ``on_exit``."""

    def __init__(
        self,
        log_dir: Path,
        on_exit: Callable[[Child, int], None],
        python: str = sys.executable,
    ) -> None:
        self.log_dir = log_dir
        self.on_exit = on_exit
        self.python = python
        self.children: list[Child] = []
        log_dir.mkdir(parents=True, exist_ok=True)

    def spawn(self, role: str, args: Sequence[str], fid: int | None = None, host: Host | None = None) -> Child:
        """Start ``python -m role args`` here, or on ``host`` over SSH (OpenSSH client).

        A local child asks for SIGKILL on its parent's death itself (``--die-with-parent``); the
        local ssh client of a remote child is started through a few lines of Python that ask for
        it before they exec ssh (PDEATHSIG_EXEC), so a killed orchestrator takes it too. The
        remote child is ``exec``ed by the remote shell under sshd with PR_SET_PDEATHSIG, so
        when the local ssh client ends (we stop it, or the orchestrator dies) the remote sshd
        session ends and the child is killed; it also watches the orchestrator's token."""
        generation = 1 + sum(1 for c in self.children if c.role == role and c.fid == fid)
        name = role if fid is None else f"{role}-{fid}"
        if generation > 1:
            name += f"-{generation}"
        log_path = self.log_dir / f"{name}.log"
        log = open(log_path, "ab")
        cmd = [self.python, "-m", role, *args, "--die-with-parent"]
        if host is not None and not host.local:
            remote = shlex.join([host.interpreter, "-m", role, *args, "--die-with-parent"])
            cmd = ["ssh", "-o", "BatchMode=yes", "-o", "ConnectTimeout=10", *host.ssh_options,
                   host.ssh_target, "--", f"exec {remote}"]
            cmd = [self.python, "-S", "-c", PDEATHSIG_EXEC, str(os.getpid()), *cmd]
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        env[PARENT_PID_VAR] = str(os.getpid())  # a child started as the orchestrator dies ends
        popen = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=env,
        )
        child = Child(role=role, fid=fid, popen=popen, log_path=log_path, log=log, generation=generation,
                      host=host if host is not None and not host.local else None)
        self.children.append(child)
        threading.Thread(target=self._wait, args=(child,), name=f"wait-{name}", daemon=True).start()
        return child

    def _wait(self, child: Child) -> None:
        code = child.popen.wait()
        self.on_exit(child, code)

    def alive(self) -> list[Child]:
        return [c for c in self.children if c.popen.poll() is None]

    def current(self, role: str, fid: int | None = None) -> Child | None:
        """The newest process of that role (and follower id)."""
        found = [c for c in self.children if c.role == role and c.fid == fid]
        return found[-1] if found else None

    def signal(self, child: Child, sig: int) -> None:
        _signal(child, sig)

    def stop_all(self, grace_s: float = 1.5) -> None:
        """SIGTERM every live child, wait up to grace_s, SIGKILL the rest, and reap them all."""
        for c in self.alive():
            _signal(c, signal.SIGCONT)  # a frozen child must run to handle SIGTERM
            _signal(c, signal.SIGTERM)
        end = time.monotonic() + grace_s
        for c in self.children:
            remaining = end - time.monotonic()
            try:
                c.popen.wait(timeout=max(remaining, 0.0))
            except subprocess.TimeoutExpired:
                pass
        for c in self.alive():
            _signal(c, signal.SIGKILL)
        for c in self.children:
            try:
                c.popen.wait(timeout=2.0)
            except subprocess.TimeoutExpired:  # pragma: no cover - a process stuck in the kernel
                print(f"formation: {c.name} (pid {c.popen.pid}) did not exit after SIGKILL", file=sys.stderr)
            c.log.close()

    def pids(self) -> list[int]:
        return [c.popen.pid for c in self.children]


def _signal(child: Child, sig: int) -> None:
    try:
        child.popen.send_signal(sig)
    except ProcessLookupError:
        pass
