"""The launcher's side of the run's fork server (``orchestrator/zygote.py``): it starts the server,
asks it for children, and gives each a :class:`ForkedProcess`, the part of ``subprocess.Popen``
the launcher uses (pid, poll, wait, returncode, send_signal), fed by the server's exit reports.
docs/architecture.md, "Start-up and shutdown".
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

from formation.orchestrator.proc import running
from formation.orchestrator.zygote import MODULE, ROLES, ROOM

SPAWN_VAR = "FORMATION_SPAWN"  # "exec": every child started as `python -m`, no fork server
START_TIMEOUT_S = 120.0  # the server's imports under load, then one fork: a bound, not a wait


def forking() -> bool:
    """Whether this process's runs fork their local children (``FORMATION_SPAWN`` is not
    ``exec``)."""
    return os.environ.get(SPAWN_VAR, "fork").strip().lower() != "exec"


class ForkedProcess:
    """A child forked by the fork server. It is not this process's child: its exit comes as the
    server's report (``returncode`` as ``Popen`` gives it: minus the signal's number), and a
    signal goes to it only while no exit was reported (the server reports an exit once it has
    reaped the pid, so the pid is not another process's while it is signalled here, but for
    the instant between the two). ``ready``: it has set itself up (its own session, death
    signal, output, command line and name), or it died."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.args: list[str] = []
        self.log_path = Path()
        self.returncode: int | None = None
        self.ready = threading.Event()
        self._done = threading.Event()

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if not self._done.wait(timeout):
            raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:
            os.kill(self.pid, sig)

    def exited(self, code: int) -> None:
        self.returncode = code
        self.ready.set()
        self._done.set()


class ForkServerDied(RuntimeError):
    """The fork server is gone: no child can be started through it any more."""


class ForkServer:
    """One fork server, started with ``env`` (the first child's environment: the server's
    interpreter reads its PYTHON* variables once, so a child whose differ is exec'd instead:
    :meth:`fits`). Its log is ``log_dir/zygote.log`` (removed at the close when empty); its
    command line names ``log_dir``."""

    def __init__(self, python: str, log_dir: Path, env: dict[str, str]) -> None:
        self.env = env
        self.log_path = log_dir / "zygote.log"
        self.log = open(self.log_path, "ab")  # noqa: SIM115  (closed in close)
        self.popen = subprocess.Popen(
            [
                python,
                "-m",
                MODULE,
                "--logs",
                str(log_dir),
                "--die-with-parent",
                "--room",
                "." * ROOM,
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self.log,
            start_new_session=True,
            env=env,
        )
        assert self.popen.stdin is not None and self.popen.stdout is not None
        self.requests: IO[bytes] = self.popen.stdin
        self.children: dict[int, ForkedProcess] = {}
        self.replies: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        self.lock = threading.Lock()  # one request at a time: its reply is the next one
        self.closing = False
        self.died: str | None = None  # how the server ended, when it ended on its own
        self.reader = threading.Thread(
            target=self._read, args=(self.popen.stdout,), name="zygote-reports", daemon=True
        )
        self.reader.start()

    @property
    def pid(self) -> int:
        return self.popen.pid

    def fits(self, role: str, env: dict[str, str], cmdline: Sequence[str]) -> bool:
        """Whether this child can be forked: its role's module is loaded in the server, the
        interpreter's variables are the server's, and its command line fits the server's room."""
        python_vars = {k: v for k, v in env.items() if k.startswith("PYTHON")}
        mine = {k: v for k, v in self.env.items() if k.startswith("PYTHON")}
        size = sum(len(os.fsencode(a)) + 1 for a in cmdline)
        return role in ROLES and python_vars == mine and size <= ROOM

    def spawn(
        self,
        role: str,
        argv: Sequence[str],
        cmdline: Sequence[str],
        comm: str,
        log_path: Path,
        env: dict[str, str],
    ) -> ForkedProcess:
        """Fork ``role`` with ``argv``: its handle once the server has forked it (it sets itself
        up meanwhile: :meth:`settle`)."""
        request = {
            "role": role,
            "argv": list(argv),
            "cmdline": list(cmdline),
            "comm": comm,
            "log": str(log_path),
            "cwd": os.getcwd(),
            "env": env,
        }
        with self.lock:
            if self.died is not None:
                raise ForkServerDied(self.died)
            try:
                self.requests.write((json.dumps(request) + "\n").encode())
                self.requests.flush()
            except (BrokenPipeError, ValueError):
                pass  # it died: the reader says how, below
            try:
                kind, value = self.replies.get(timeout=START_TIMEOUT_S)
            except queue.Empty:
                raise ForkServerDied(
                    f"the run's fork server (pid {self.pid}) did not fork {role} within "
                    f"{START_TIMEOUT_S:g} s ({self.log_path})"
                ) from None
        if kind == "error":
            raise ForkServerDied(value)
        handle: ForkedProcess = value
        handle.args = list(cmdline)
        handle.log_path = log_path
        return handle

    def settle(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Wait until every child forked so far has set itself up (or died): then each shows
        its own command line and name in /proc. The forks themselves do not wait for it."""
        end = time.monotonic() + timeout_s
        for child in list(self.children.values()):
            child.ready.wait(max(end - time.monotonic(), 0.0))

    def _read(self, stream: IO[bytes]) -> None:
        for line in stream:
            message = json.loads(line)
            if "pid" in message:
                handle = ForkedProcess(message["pid"])
                self.children[handle.pid] = handle  # before its exit can be read
                self.replies.put(("pid", handle))
            elif "ready" in message:
                child = self.children.get(message["ready"])
                if child is not None:
                    child.ready.set()
            elif "exit" in message:
                child = self.children.get(message["exit"])
                if child is not None:
                    child.exited(int(message["code"]))
            else:
                self.replies.put(("error", str(message.get("error"))))
        code = self.popen.wait()
        if self.closing:
            return
        how = f"was killed by signal {-code}" if code < 0 else f"exited with code {code}"
        self.died = f"the run's fork server (zygote, pid {self.pid}) {how}"
        said = self.last_lines()
        if said and not live_children(self.children):  # it failed before it forked anyone
            self.died += f": {' | '.join(said)}"
        self.replies.put(("error", self.died))
        live = live_children(self.children)
        end = time.monotonic() + 2.0
        for child in live:  # they die with it (their death signal): seen gone, then reported
            while running(child.pid) and time.monotonic() < end:
                time.sleep(0.005)  # nothing to wait on: they are not this process's children
            try:
                with open(child.log_path, "a") as log:
                    log.write(f"formation: {self.died}; this process died with it (SIGKILL)\n")
            except OSError:
                pass
            child.exited(-int(signal.SIGKILL))

    def last_lines(self, n: int = 3) -> list[str]:
        """The server's last lines (its log: an import that failed, say)."""
        return log_tail(self.log_path, n)

    def close(self) -> None:
        """End the server (its stdin closed: it exits; any child left dies with it)."""
        self.closing = True
        try:
            self.requests.close()
        except OSError:
            pass
        try:
            self.popen.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait(timeout=2.0)
        self.reader.join(timeout=2.0)
        self.log.close()
        try:
            if self.log_path.stat().st_size == 0:  # kept only when the server said something
                self.log_path.unlink()
        except OSError:
            pass


def live_children(children: dict[int, ForkedProcess]) -> list[ForkedProcess]:
    return [c for c in children.values() if c.returncode is None]


def log_tail(path: Path, n: int) -> list[str]:
    """The last ``n`` lines of a process's log (none when it cannot be read)."""
    try:
        lines = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return []
    return lines[-n:]
