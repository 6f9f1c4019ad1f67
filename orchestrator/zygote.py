"""The run's fork server ("zygote"): ``python -m formation.orchestrator.zygote --logs DIR``.

A Python child of a run pays its imports (zenoh, numpy, msgpack and the project: ~0.37 s of CPU
measured) before it does anything; at N = 50 that is most of the start-up's CPU on 2 cores. The
launcher (``orchestrator/forked.py``) so starts this one process per run instead: it imports the
roles' modules once (:data:`ROLES`, by name: the orchestrator layer starts them, it does not call
them), warms the build and platform fingerprints every process sends when it joins, and then
forks one child per request read from its stdin. It never opens a Zenoh session: a child forked
after ``zenoh.open`` hangs in its own (docs/architecture.md, Zenoh pitfall 2); after
``import zenoh`` alone the child's ``zenoh.open`` works (measured, repeatedly).

A request is one JSON line: ``role``, ``argv`` (the role's flags), ``cmdline`` (what the child's
``/proc/<pid>/cmdline`` shows: the ``python -m formation.<role> ...`` an exec'd child would have),
``comm`` (its ``ps -o comm`` name, ``fm-agent-7``), ``log`` (its stdout and stderr), ``cwd`` and
``env`` (its whole environment). The reply is ``{"pid": P}`` right after the fork (or
``{"error": LINE}``), then ``{"ready": P}`` once the child is set up (its own session, its death
signal, its output, its name: what a ``subprocess.Popen`` has when it returns), and at its end
``{"exit": P, "code": C}``, C as ``Popen.returncode`` gives it (a signal: minus its number).
Replies go to stdout. The server ends when its stdin closes (the launcher's close, or the
launcher's death), and its children die with it (PR_SET_PDEATHSIG), as it dies with the
orchestrator.

The command line: ``--room`` is filler that the server gives back at once (``/proc`` then shows
NULs there); it is the room a forked child writes its own command line into, so that ``ps`` and
tools that read ``/proc/<pid>/cmdline`` (tests find a follower by its ``--id``) see each child as
the ``python -m formation.<role>`` it runs.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import importlib
import importlib.util
import json
import os
import selectors
import signal
import sys
import threading
import traceback
from collections.abc import Sequence
from typing import Any, NoReturn

# role (``python -m formation.<role>``) -> the module whose ``main(argv)`` that command runs
ROLES = {
    "agent": "formation.agent.process",
    "world": "formation.world.process",
    "leader": "formation.leader.process",
    "recorder": "formation.recorder.process",
    "orchestrator.bench.floor": "formation.orchestrator.bench.floor",
}
MODULE = "formation.orchestrator.zygote"
ROOM = 16384  # bytes of command line a child can show (its flags: ~1 KB at N = 50)
PR_SET_PDEATHSIG = 1
PR_SET_NAME = 15
READY = b"r"


def main(argv: Sequence[str] | None = None) -> NoReturn:
    p = argparse.ArgumentParser(prog=f"python -m {MODULE}", description=__doc__)
    p.add_argument("--logs", required=True, help="the run's log directory (names the run)")
    p.add_argument("--room", default="", help="filler: the children's command-line room")
    p.add_argument("--die-with-parent", action="store_true")
    args = p.parse_args(argv)
    title = CommandLine()
    title.write([sys.executable, "-m", MODULE, "--logs", args.logs])  # the filler given back
    if args.die_with_parent:
        from formation.transport.lifetime import die_with_parent

        die_with_parent()
    requests = os.dup(0)
    reports = os.dup(1)
    null = os.open(os.devnull, os.O_RDWR)
    os.dup2(null, 0)
    os.dup2(2, 1)  # a stray print goes to the server's log, never into the replies
    os.close(null)
    mains = {role: load(module) for role, module in ROLES.items()}
    argv0 = {role: main_path(role) for role in ROLES}
    warm()
    gc.freeze()  # the imports live as long as the children: their collector skips them (no
    # copy-on-write of every object by the first full collection of each child)
    Server(requests, reports, mains, argv0, title).serve()


def load(module: str) -> Any:
    """The role module's ``main``."""
    return importlib.import_module(module).main


def main_path(role: str) -> str:
    """``sys.argv[0]`` of ``python -m formation.<role>``: the file it runs."""
    spec = importlib.util.find_spec(f"formation.{role}")
    if spec is not None and spec.submodule_search_locations is not None:
        spec = importlib.util.find_spec(f"formation.{role}.__main__")
    return spec.origin if spec is not None and spec.origin else role


def warm() -> None:
    """What every process computes once when it joins, computed once here for all: its build
    (the sources' hash: the sources this server imported, which its children run) and its
    platform (contract/version.py, contract/fingerprint.py)."""
    from formation.contract.fingerprint import platform_info
    from formation.contract.version import build_info

    build_info()
    platform_info()


class CommandLine:
    """This process's ``/proc/self/cmdline``: the argv area the kernel gave it, rewritten in
    place (the area's address from ``/proc/self/stat``, fields 48 and 49)."""

    def __init__(self) -> None:
        stat = open("/proc/self/stat", "rb").read()  # noqa: SIM115, PTH123  (read at once)
        fields = stat[stat.rfind(b")") + 2 :].split()  # fields from the 3rd on
        self.start, self.end = int(fields[45]), int(fields[46])

    def write(self, argv: Sequence[str]) -> bool:
        """Show ``argv``; False (nothing changed) when it does not fit."""
        data = b"\0".join(os.fsencode(a) for a in argv) + b"\0"
        room = self.end - self.start
        if len(data) > room:
            return False
        ctypes.memmove(self.start, data + b"\0" * (room - len(data)), room)
        return True


class Server:
    """The loop: requests on ``requests``, SIGCHLD on a wake-up pipe; replies on ``reports``."""

    def __init__(
        self,
        requests: int,
        reports: int,
        mains: dict[str, Any],
        argv0: dict[str, str],
        title: CommandLine,
    ) -> None:
        self.requests = requests
        self.reports = reports
        self.mains = mains
        self.argv0 = argv0
        self.title = title
        self.pending = b""
        self.sel = selectors.DefaultSelector()
        self.setting_up: dict[int, int] = {}  # set-up pipe -> its child, until it says READY
        self.wake_r, self.wake_w = os.pipe()
        os.set_blocking(self.wake_r, False)
        os.set_blocking(self.wake_w, False)

    def serve(self) -> NoReturn:
        signal.signal(signal.SIGCHLD, lambda signum, frame: None)
        signal.set_wakeup_fd(self.wake_w, warn_on_full_buffer=False)
        self.sel.register(self.requests, selectors.EVENT_READ)
        self.sel.register(self.wake_r, selectors.EVENT_READ)
        while True:
            for key, _ in self.sel.select():
                if key.fd == self.wake_r:
                    while True:
                        try:
                            if not os.read(self.wake_r, 512):
                                break
                        except BlockingIOError:
                            break
                elif key.fd != self.requests:
                    self.set_up(key.fd)
                else:
                    data = os.read(self.requests, 1 << 16)
                    if not data:  # the launcher closed its end, or died: at once, without
                        os._exit(0)  # the interpreter's teardown (the launcher waits for it)
                    self.pending += data
                    while b"\n" in self.pending:
                        line, self.pending = self.pending.split(b"\n", 1)
                        self.fork(json.loads(line))
                self.reap()

    def report(self, message: dict[str, Any]) -> None:
        data = (json.dumps(message) + "\n").encode()
        while data:
            data = data[os.write(self.reports, data) :]

    def set_up(self, fd: int, died: bool = False) -> None:
        """A child's set-up pipe said READY, or closed (it died): report it set up. (An event
        of a pipe already closed, or of a new one on the same fd, reads nothing yet: ignored.)"""
        if fd not in self.setting_up:
            return
        if not died:
            try:
                os.read(fd, 1)
            except BlockingIOError:
                return
        pid = self.setting_up.pop(fd)
        self.sel.unregister(fd)
        os.close(fd)
        self.report({"ready": pid})

    def reap(self) -> None:
        while True:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            # died setting up: "ready" (a state it was in) before "exit"
            for fd in [fd for fd, p in self.setting_up.items() if p == pid]:
                self.set_up(fd, died=True)
            self.report({"exit": pid, "code": os.waitstatus_to_exitcode(status)})

    def fork(self, request: dict[str, Any]) -> None:
        """Fork the child of ``request`` and report its pid at once (``ready`` follows once it
        is set up: it says so on a pipe of its own, read by the loop, so that forks do not wait
        for the children to be scheduled), or the line of a fork that failed."""
        ready_r, ready_w = os.pipe()
        me = os.getpid()
        try:
            pid = os.fork()
        except OSError as exc:
            os.close(ready_r)
            os.close(ready_w)
            self.report({"error": f"fork failed: {exc}"})
            return
        if pid == 0:  # the child: never returns
            os.close(ready_r)
            self.child(request, ready_w, me)
        os.close(ready_w)
        os.set_blocking(ready_r, False)
        self.setting_up[ready_r] = pid
        self.sel.register(ready_r, selectors.EVENT_READ)
        self.report({"pid": pid})

    def child(self, request: dict[str, Any], ready: int, server: int) -> None:
        try:
            os.setsid()
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
            if os.getppid() != server:  # the server died before the death signal was asked for
                os._exit(1)
            signal.set_wakeup_fd(-1)
            signal.signal(signal.SIGCHLD, signal.SIG_DFL)
            self.sel.close()
            for fd in (self.requests, self.reports, self.wake_r, self.wake_w, *self.setting_up):
                os.close(fd)
            log = os.open(request["log"], os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            os.dup2(log, 1)
            os.dup2(log, 2)
            os.close(log)
            os.chdir(request["cwd"])
            from formation.transport.lifetime import PARENT_PID_VAR

            os.environ.clear()
            os.environ.update(request["env"])
            os.environ[PARENT_PID_VAR] = str(server)  # its parent: this server (die_with_parent)
            self.title.write(request["cmdline"])
            libc.prctl(PR_SET_NAME, os.fsencode(request["comm"])[:15], 0, 0, 0)
            role = request["role"]
            sys.argv = [self.argv0[role], *request["argv"]]
            os.write(ready, READY)
            os.close(ready)
        except BaseException:  # noqa: BLE001  the set-up failed: its log says why
            traceback.print_exc()
            os._exit(1)
        os._exit(run_role(self.mains[role], request["argv"]))


def run_role(main: Any, argv: list[str]) -> int:
    """``main(argv)`` as the interpreter would run ``python -m``: an exception's traceback in
    the log and exit code 1, ``SystemExit``'s code, KeyboardInterrupt's death by SIGINT; then
    the non-daemon threads joined, the atexit functions and the output flushed."""
    interrupted = False
    try:
        code = exit_code(main(argv))
    except SystemExit as exc:
        code = exit_code(exc.code)
    except KeyboardInterrupt:
        traceback.print_exc()
        code, interrupted = 130, True
    except BaseException:  # noqa: BLE001  as an unhandled exception ends the interpreter
        traceback.print_exc()
        code = 1
    shutdown = getattr(threading, "_shutdown", None)
    if shutdown is not None:
        shutdown()
    import atexit

    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    if interrupted:
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGINT)
    return code


def exit_code(value: object) -> int:
    """The exit code of ``sys.exit(value)``."""
    if value is None:
        return 0
    if isinstance(value, int):
        return value & 0xFF
    print(value, file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
