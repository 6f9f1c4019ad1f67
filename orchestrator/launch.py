"""Starting and stopping the processes of a run: never fork after zenoh.open (a local child is
forked by the run's fork server, which never opens a session, or started with subprocess), every
child in its own session (a Ctrl-C reaches only the orchestrator, which stops them), every
child told to die with its parent, and nothing left behind.
"""

from __future__ import annotations

import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Protocol

from formation.contract.errors import RunFailed
from formation.contract.hosts import Host
from formation.orchestrator.forked import ForkServer, ForkServerDied, forking, log_tail
from formation.orchestrator.proc import proc_state
from formation.orchestrator.zygote import ROLES
from formation.transport.lifetime import PARENT_PID_VAR, PDEATHSIG_EXEC


class ChildProcess(Protocol):
    """What the launcher uses of a started process: a ``subprocess.Popen`` (an exec'd or remote
    child) or an ``orchestrator.forked.ForkedProcess`` (forked by the run's fork server)."""

    @property
    def pid(self) -> int: ...

    @property
    def returncode(self) -> int | None: ...

    def poll(self) -> int | None: ...

    def wait(self, timeout: float | None = None) -> int: ...

    def send_signal(self, sig: int) -> None: ...


@dataclass
class Child:
    """One started process: its role ('world', 'leader', 'agent'), follower id, and log file."""

    role: str
    fid: int | None
    popen: ChildProcess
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

    def state(self) -> str:
        """What it is doing, for a line that names it: '(pid 123, stopped by a signal)' from
        /proc for a local child (its ssh client's for a remote one), '(pid 123)' where /proc
        does not say."""
        what = proc_state(self.popen.pid)
        return f"(pid {self.popen.pid}{', ' + what if what else ''})"

    def last_lines(self, n: int = 5) -> list[str]:
        return log_tail(self.log_path, n)


class Launcher:
    """Spawns ``python -m <role> ...`` children and reports each exit through ``on_exit``.

    A local child of a role the fork server knows is forked by the run's one fork server
    (``orchestrator/zygote.py``), started at the first such spawn (from the thread that spawns
    it: PR_SET_PDEATHSIG follows that thread, the run's main thread); ``FORMATION_SPAWN=exec``
    starts every child with subprocess instead. The server's pid is ``zygote_pid``."""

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
        self.masters: dict[str, SshMaster] = {}  # host name -> its one SSH connection
        self.forks: ForkServer | None = None  # started at the first forked spawn
        self.fork = forking()
        log_dir.mkdir(parents=True, exist_ok=True)

    def prepare(self) -> None:
        """Start the fork server now, so that its imports overlap what the caller does before
        its first spawn (the orchestrator's own session); else the first forked spawn starts
        it. Call it from the thread that spawns (the death signal follows that thread)."""
        if self.fork and self.forks is None:
            self.forks = ForkServer(self.python, self.log_dir, self._child_env())

    def _child_env(self) -> dict[str, str]:
        """A local child's environment: this process's, unbuffered output, and its parent's pid
        (a child started as the orchestrator dies ends at once: ``die_with_parent``)."""
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        env[PARENT_PID_VAR] = str(os.getpid())
        return env

    @property
    def zygote_pid(self) -> int | None:
        return None if self.forks is None else self.forks.pid

    def open_masters(self, hosts: Iterable[Host | None], tag: str) -> None:
        """Start one SSH connection (ControlMaster) to each remote host, all at once; the
        remote children of a host then share it (``spawn`` waits for it). ``tag`` (the run id)
        names its control socket's directory."""
        for host in hosts:
            if (
                host is not None
                and not host.local
                and not host.manual  # its followers are started by hand: no ssh there
                and host.name not in self.masters
            ):
                self.masters[host.name] = SshMaster(host, self.python, self.log_dir, tag)

    def spawn(
        self, role: str, args: Sequence[str], fid: int | None = None, host: Host | None = None
    ) -> Child:
        """Start ``python -m formation.<role> args`` here, or on ``host`` over SSH (OpenSSH client).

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
        log = open(log_path, "ab")  # noqa: SIM115  (the child's stdout: closed when it is reaped)
        cmd = [self.python, "-m", f"formation.{role}", *args, "--die-with-parent"]
        remote = host is not None and not host.local
        env = self._child_env()
        popen: ChildProcess
        if self.fork and not remote and self.forks is None and role in ROLES:
            self.forks = ForkServer(self.python, self.log_dir, env)
        if self.forks is not None and not remote and self.forks.fits(role, env, cmd):
            comm = "fm-" + name.replace("orchestrator.bench.", "")
            try:
                popen = self.forks.spawn(
                    role, [*args, "--die-with-parent"], cmd, comm, log_path, env
                )
            except ForkServerDied as exc:  # its line, and its log's last lines: no traceback
                log.close()
                raise RunFailed(f"{name} could not be started: {exc}", 1) from None
        else:
            popen = self._popen(cmd, host, role, args, log, env)
        child = Child(
            role=role,
            fid=fid,
            popen=popen,
            log_path=log_path,
            log=log,
            generation=generation,
            host=host if remote else None,
        )
        self.children.append(child)
        threading.Thread(target=self._wait, args=(child,), name=f"wait-{name}", daemon=True).start()
        return child

    def _popen(
        self,
        cmd: list[str],
        host: Host | None,
        role: str,
        args: Sequence[str],
        log: IO[bytes],
        env: dict[str, str],
    ) -> subprocess.Popen[bytes]:
        """Start the child with subprocess: ``cmd`` here, or over SSH on a remote ``host``."""
        if host is not None and not host.local:
            remote = remote_command(host, role, args)
            master = self.masters.get(host.name)
            mux = master.client_options() if master is not None else []
            cmd = [
                "ssh",
                *SSH_OPTIONS,
                *mux,
                *host.ssh_options,
                host.ssh_target,
                "--",
                f"exec {remote}",
            ]
            cmd = [self.python, "-S", "-c", PDEATHSIG_EXEC, str(os.getpid()), *cmd]
        return subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=env,
        )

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
                print(
                    f"formation: {c.name} (pid {c.popen.pid}) did not exit after SIGKILL",
                    file=sys.stderr,
                )
            c.log.close()
        if self.forks is not None:  # after its children: it would take them with it
            self.forks.close()
        for master in self.masters.values():  # the children's connections, once they are gone
            master.close()

    def stopped_note(self) -> str:
        """'; agent 1 (pid 123) is stopped by a signal' for each local child /proc shows stopped:
        the likely cause of a start-up that did not complete (the others wait for it)."""
        notes = []
        for c in self.alive():
            what = proc_state(c.popen.pid) if c.host is None else None
            if what is not None and what.startswith("stopped"):
                notes.append(f"; {c.name} (pid {c.popen.pid}) is {what}")
        return "".join(notes)

    def settle(self) -> None:
        """Until every forked child has set itself up (its own command line and name in /proc,
        its own session and death signal), as every exec'd one has when ``spawn`` returns."""
        if self.forks is not None:
            self.forks.settle()

    def pids(self) -> list[int]:
        """Every child's pid (settled: :meth:`settle`)."""
        self.settle()
        return [c.popen.pid for c in self.children]


SSH_OPTIONS = ("-o", "BatchMode=yes", "-o", "ConnectTimeout=10")
MASTER_WAIT_S = 15.0  # how long a remote child's spawn waits for its host's connection


class SshMaster:
    """One SSH connection to a host that every remote child of the run on that host shares
    (``ssh -M -N``, OpenSSH's ControlMaster), instead of one connection per child.

    ``ControlPersist=no``: the connection is this process, a child of the orchestrator with the
    same death signal as the others (PDEATHSIG_EXEC), so it never outlives the run; the
    orchestrator closes it after its children (``Launcher.stop_all``). A child's own ssh is a
    multiplexing client (``ControlMaster=no``): killing it (a fault) ends only its session; when
    the connection is not up (it failed, or is still starting), the client connects by itself,
    and a failure is its own to report (docs/multi-host.md)."""

    def __init__(self, host: Host, python: str, log_dir: Path, tag: str) -> None:
        self.host = host
        safe = "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in tag)[:24]
        self.dir = Path(tempfile.mkdtemp(prefix=f"fssh-{safe}-"))
        self.path = self.dir / "%C"  # ssh's hash of the connection: short enough for a socket path
        self.log = open(log_dir / f"ssh-{host.name}.log", "ab")  # noqa: SIM115  (closed in close)
        cmd = [
            "ssh",
            "-M",
            "-N",
            "-o",
            "ControlPersist=no",
            "-o",
            f"ControlPath={self.path}",
            *SSH_OPTIONS,
            *host.ssh_options,
            host.ssh_target,
        ]
        env = dict(os.environ, **{PARENT_PID_VAR: str(os.getpid())})
        self.popen = subprocess.Popen(
            [python, "-S", "-c", PDEATHSIG_EXEC, str(os.getpid()), *cmd],
            stdin=subprocess.DEVNULL,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=env,
        )
        self.ready: bool | None = None  # None: not looked at yet

    def client_options(self) -> list[str]:
        """A child's ssh options: through this connection once it is up (waiting for it up to
        MASTER_WAIT_S), else none (the child's ssh connects by itself)."""
        if self.ready is None:
            end = time.monotonic() + MASTER_WAIT_S
            while (
                not any(self.dir.iterdir()) and self.popen.poll() is None and time.monotonic() < end
            ):
                time.sleep(
                    0.01
                )  # polls for the socket ssh creates once authenticated (nothing to wait on)
            self.ready = any(self.dir.iterdir()) and self.popen.poll() is None
        if not self.ready:
            return []
        return ["-o", "ControlMaster=no", "-o", f"ControlPath={self.path}"]

    def close(self) -> None:
        if self.popen.poll() is None:
            self.popen.terminate()
            try:
                self.popen.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(timeout=2.0)
        self.log.close()
        shutil.rmtree(self.dir, ignore_errors=True)


def remote_command(host: Host, role: str, args: Sequence[str]) -> str:
    """The remote shell's line for a child on ``host``: its interpreter first runs
    PDEATHSIG_EXEC (``python -S``: no site, no imports, a few ms) with ``$PPID``, the sshd
    session that forked the shell, then execs the process itself. The death signal so holds
    from the first milliseconds on, and a session that ended before (a run that failed while this
    process started: a version refused elsewhere, a missing file on another host) ends it at
    once, where ``--die-with-parent`` alone comes only after the imports, seconds later under load,
    and an orphan would run on with ppid 1 until its join deadline."""
    guard = shlex.join([host.interpreter, "-S", "-c", PDEATHSIG_EXEC])
    process = shlex.join([host.interpreter, "-m", f"formation.{role}", *args, "--die-with-parent"])
    return f'{guard} "$PPID" {process}'


def _signal(child: Child, sig: int) -> None:
    try:
        child.popen.send_signal(sig)
    except ProcessLookupError:
        pass
