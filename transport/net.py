"""The one shared place for Zenoh: flags, configuration, opening a session, joining a run.

Every process adds the same flags (:func:`add_zenoh_args`) and opens its session with
:func:`open_session`. Defaults follow docs/architecture.md ("Zenoh facts"): peer mode, multicast scouting off,
explicit endpoints, ``connect_scouted`` off so ``zenoh.open`` returns at once.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import random
import socket
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from formation.contract.errors import UserError

if TYPE_CHECKING:
    import zenoh

ENCODING = "application/msgpack"
# How a process with a join deadline retries an endpoint that does not answer yet (Zenoh's
# default: 1 s, then x2 up to 4 s). The world's listener comes up while the followers start.
CONNECT_RETRY = {"period_init_ms": 20, "period_max_ms": 100, "period_increase_factor": 1.5}
# Zenoh's convention: a config file named by this variable applies when no -c/--config is given
# (it reaches the children as --zenoh-config: docs/multi-host.md).
CONFIG_ENV = "ZENOH_CONFIG"


class JoinTimeout(Exception):
    """Some expected processes did not show up before the deadline (exit code 3)."""

    exit_code = 3


@dataclass(frozen=True)
class ZenohOptions:
    """How a process reaches the others. ``connect`` / ``listen`` are Zenoh endpoints."""

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    multicast: bool = False
    mode: str = "peer"
    lease_ms: int | None = None
    extra: tuple[tuple[str, str], ...] = field(default=())
    tls_dir: str | None = None  # ca.pem, <host>.pem, <host>-key.pem (formation certs)
    tls_host: str | None = None  # whose certificate this process presents
    auth_file: str | None = None  # user:password lines; the first is this process's own
    connect_timeout_s: float | None = (
        None  # give up connecting after this long (then a clear error)
    )
    gossip: bool = True  # Zenoh gossip scouting: peers learn of each other's listeners and link up

    def as_args(self) -> list[str]:
        """The command-line flags that reproduce these options in a child process."""
        out: list[str] = []
        for ep in self.connect:
            out += ["--connect", ep]
        for ep in self.listen:
            out += ["--listen", ep]
        if self.config_file:
            out += ["--zenoh-config", self.config_file]
        if self.multicast:
            out += ["--multicast"]
        if self.mode != "peer":
            out += ["--mode", self.mode]
        if self.lease_ms is not None:
            out += ["--lease-ms", str(self.lease_ms)]
        for key, value in self.extra:
            out += ["--zenoh-set", f"{key}={value}"]
        if self.tls_dir:
            out += ["--tls", self.tls_dir]
        if self.tls_host:
            out += ["--tls-host", self.tls_host]
        if self.auth_file:
            out += ["--auth", self.auth_file]
        if not self.gossip:
            out += ["--no-gossip"]
        return out

    def endpoints(self) -> str:
        eps = list(self.connect) or list(self.listen)
        return ", ".join(eps) if eps else "(no endpoint)"


def add_zenoh_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("zenoh")
    g.add_argument(
        "-e",
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="a Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    g.add_argument(
        "-l",
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="a Zenoh endpoint to listen on (repeatable)",
    )
    g.add_argument(
        "-c",
        "--config",
        "--zenoh-config",
        dest="zenoh_config",
        metavar="FILE",
        help=f"a Zenoh JSON5 config file (default: ${CONFIG_ENV}); the run's own keys apply on top "
        "(docs/multi-host.md)",
    )
    g.add_argument(
        "--multicast", action="store_true", help="turn multicast scouting on (off by default)"
    )
    g.add_argument(
        "--mode", choices=("peer", "client", "router"), default="peer", help="Zenoh mode"
    )
    g.add_argument(
        "--lease-ms",
        type=int,
        default=None,
        metavar="MS",
        help="Zenoh link lease (how fast a silent peer is declared gone)",
    )
    g.add_argument(
        "--zenoh-set",
        action="append",
        default=[],
        metavar="KEY=JSON5",
        help="set any Zenoh config key, e.g. transport/auth/usrpwd/user='\"alice\"'",
    )
    g.add_argument(
        "--cfg",
        dest="zenoh_cfg",
        action="append",
        default=[],
        metavar="KEY:JSON5",
        help="the same as --zenoh-set, in Zenoh's own spelling, e.g. --cfg 'transport/link/tx/lease:3000'",
    )
    g.add_argument(
        "--tls",
        metavar="DIR",
        default=None,
        help="use TLS with the certificates in DIR (made by 'formation certs DIR ...')",
    )
    g.add_argument(
        "--tls-host",
        metavar="NAME",
        default=None,
        help="with --tls: the host name whose certificate this process presents",
    )
    g.add_argument(
        "--auth",
        metavar="FILE",
        default=None,
        help="user/password authentication: a file of user:password lines "
        "(the first line is this process's own credentials)",
    )
    g.add_argument(
        "--no-gossip",
        dest="gossip",
        action="store_false",
        help="turn Zenoh gossip scouting off: link only to the --connect endpoints (and to "
        "whoever connects to this process), never to peers learnt from others; "
        "without --listen the process then opens no listener",
    )


def parse_zenoh_sets(
    items: list[str], sep: str = "=", flag: str = "--zenoh-set"
) -> list[tuple[str, str]]:
    """``--zenoh-set KEY=JSON5`` (or ``--cfg KEY:JSON5``) flags as (key, value) pairs, or one clear
    error. The key ends at the first separator (a value may hold more, e.g. an endpoint's port)."""
    extra = []
    for item in items:
        key, found, value = item.partition(sep)
        if not found or not key:
            raise UserError(f"{flag} {item!r}: expected KEY{sep}JSON5VALUE")
        extra.append((key, value))
    return extra


def options_from_args(args: argparse.Namespace, check_tls: bool = True) -> ZenohOptions:
    """The Zenoh options of the flags. ``check_tls``: check now that this process's certificate
    files exist (the orchestrator checks per host instead, once it knows its host's name)."""
    extra = parse_zenoh_sets(args.zenoh_set) + parse_zenoh_sets(
        getattr(args, "zenoh_cfg", []), ":", "--cfg"
    )
    config = args.zenoh_config or os.environ.get(CONFIG_ENV) or None
    if config and not Path(config).is_file():
        flag = "--zenoh-config" if args.zenoh_config else f"${CONFIG_ENV}"
        raise UserError(f"{flag} {config}: no such file")
    if args.tls and check_tls:
        check_tls_dir(args.tls, args.tls_host)
    if args.auth:
        read_credentials(args.auth)
    return ZenohOptions(
        connect=tuple(args.connect),
        listen=tuple(args.listen),
        config_file=config,
        multicast=args.multicast,
        mode=args.mode,
        lease_ms=args.lease_ms,
        extra=tuple(extra),
        tls_dir=args.tls,
        tls_host=args.tls_host,
        auth_file=args.auth,
        connect_timeout_s=getattr(args, "join_timeout", None),
        gossip=getattr(args, "gossip", True),
    )


def tls_files(tls_dir: str, host: str | None) -> dict[str, str]:
    """Host ``host``'s files in ``--tls DIR``: its bundle ``DIR/HOST/`` (what ``formation certs``
    writes, and what the orchestrator's host holds for every host), or ``DIR`` itself (a bundle
    copied to its host, or certificates side by side). ``host`` None: "local"."""
    name = host or "local"
    base = (
        Path(tls_dir) / name if (Path(tls_dir) / name / f"{name}.pem").is_file() else Path(tls_dir)
    )
    return {
        "ca": str(base / "ca.pem"),
        "cert": str(base / f"{name}.pem"),
        "key": str(base / f"{name}-key.pem"),
    }


def check_tls_dir(tls_dir: str, host: str | None) -> None:
    for what, path in tls_files(tls_dir, host).items():
        if not Path(path).is_file():
            raise UserError(
                f"--tls {tls_dir}: no {what} file {path} (make them with "
                f"'formation certs {tls_dir} --host {host or 'local'}=ADDRESS', and give --tls-host)"
            )


def read_credentials(path: str) -> tuple[str, str]:
    """The first user:password line of an --auth file."""
    try:
        lines = [ln.strip() for ln in Path(path).read_text().splitlines() if ln.strip()]
    except OSError as exc:
        raise UserError(f"--auth {path}: cannot read: {exc.strerror}") from None
    if not lines or ":" not in lines[0]:
        raise UserError(f"--auth {path}: expected user:password lines")
    user, _, password = lines[0].partition(":")
    if not user or not password:
        raise UserError(f"--auth {path}: line 1: expected user:password")
    return user, password


def build_config(opts: ZenohOptions) -> zenoh.Config:
    """A zenoh.Config from the options (a config file first, then the flags on top)."""
    import zenoh

    if opts.config_file:
        try:
            conf = zenoh.Config.from_file(opts.config_file)
        except Exception as exc:  # noqa: BLE001  zenoh raises ZError with the parser's text
            raise UserError(f"--zenoh-config {opts.config_file}: {exc}") from None
    else:
        conf = zenoh.Config()

    def put(key: str, value: str | list[str]) -> None:
        try:
            conf.insert_json5(key, value if isinstance(value, str) else json.dumps(value))
        except Exception as exc:  # noqa: BLE001  any refusal of zenoh's: one line naming the key
            raise UserError(f"zenoh config {key} = {value}: {exc}") from None

    put("mode", json.dumps(opts.mode))
    # Shared memory buys nothing for messages this small, and its pool costs every process
    # ~16 MB of RSS once a payload passes its threshold (the scenario reply does).
    put("transport/shared_memory/enabled", "false")
    if not opts.config_file or opts.multicast:
        put("scouting/multicast/enabled", "true" if opts.multicast else "false")
    if not opts.gossip:
        put("scouting/gossip/enabled", "false")
    if opts.connect:
        put("connect/endpoints", list(opts.connect))
    if opts.listen:
        put("listen/endpoints", list(opts.listen))
    elif not opts.gossip and not opts.config_file:
        # Without gossip nobody can learn of a listener on a random port: open none.
        put("listen/endpoints", [])
    if opts.mode == "peer":
        put("open/return_conditions/connect_scouted", "false")
    if opts.lease_ms is not None:
        put("transport/link/tx/lease", str(int(opts.lease_ms)))
    if opts.connect and opts.connect_timeout_s is not None:
        # Fail loudly when the endpoint cannot be reached, instead of waiting in silence.
        put("connect/exit_on_failure", "true")
        put("connect/timeout_ms", str(int(opts.connect_timeout_s * 1000)))
        # Retry an endpoint that is not up yet within ~0.1 s (Zenoh's default waits 1, 2, 4 s
        # between tries: a follower started just before the world's listener would lose seconds,
        # or give up; docs/architecture.md, start-up).
        put("connect/retry", json.dumps(CONNECT_RETRY))
    if opts.tls_dir:
        files = tls_files(opts.tls_dir, opts.tls_host)
        put("transport/link/tls/root_ca_certificate", json.dumps(files["ca"]))
        put("transport/link/tls/listen_certificate", json.dumps(files["cert"]))
        put("transport/link/tls/listen_private_key", json.dumps(files["key"]))
        put("transport/link/tls/connect_certificate", json.dumps(files["cert"]))
        put("transport/link/tls/connect_private_key", json.dumps(files["key"]))
        put("transport/link/tls/enable_mtls", "true")
        if not opts.listen:
            put("listen/endpoints", [])  # no plain-TCP listener next to the TLS links
    if opts.auth_file:
        user, password = read_credentials(opts.auth_file)
        put("transport/auth/usrpwd/user", json.dumps(user))
        put("transport/auth/usrpwd/password", json.dumps(password))
        put(
            "transport/auth/usrpwd/dictionary_file", json.dumps(str(Path(opts.auth_file).resolve()))
        )
    for key, value in opts.extra:
        put(key, value)
    return conf


def open_session(opts: ZenohOptions) -> SessionScope:
    """Open a Zenoh session, turning Zenoh's errors into one clear line naming the endpoint."""
    import zenoh

    conf = build_config(opts)
    # Zenoh's error is the same "Timeout!" for a listener that refused the session and for none
    # at all, so watch the endpoints with plain TCP connects while it tries (diagnose).
    watch = EndpointWatch(opts.connect) if opts.connect and opts.connect_timeout_s else None
    try:
        session = zenoh.open(conf)
    except Exception as exc:  # noqa: BLE001  any failure to open: one line naming the endpoint
        answered = watch.stop() if watch is not None else []
        raise ConnectFailed(diagnose(opts, str(exc), answered)) from None
    finally:
        if watch is not None:
            watch.stop()
    return SessionScope(session)


class SessionScope:
    """``with open_session(opts) as session``: closes the session at the end, and a close that
    times out (Zenoh gives up after a while with many peers leaving at once) is said in one
    line instead of replacing whatever ended the block."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session

    def __enter__(self) -> zenoh.Session:
        return self.session

    def __getattr__(self, name: str) -> Any:  # usable as the session itself, too
        return getattr(self.session, name)

    def __exit__(self, *exc_info: object) -> None:
        try:
            self.session.close()
        except Exception as exc:  # noqa: BLE001  zenoh.ZError: "close operation timed out!"
            import sys

            print(
                f"formation: closing the Zenoh session: {str(exc).split(' at /')[0]}",
                file=sys.stderr,
            )


class ConnectFailed(Exception):
    """A process could not reach (or was refused by) its endpoint: exit code 3, with why."""

    exit_code = 3


def tcp_answers(endpoint: str, timeout_s: float = 1.0) -> bool:
    """Whether something accepts a TCP connection at the endpoint's address and port."""
    rest = endpoint.partition("/")[2].partition("#")[0]
    host, _, port = rest.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            return True
    except (OSError, ValueError):
        return False


class EndpointWatch:
    """While a session opens: which endpoints accepted a TCP connection at some moment (probed
    after 0.2 s, then every 0.4, 0.8, 1 s ...; an endpoint that answered is not probed again).
    A refused session is told from silence by this, also when the listener is gone by the time
    Zenoh gives up (a run that ended meanwhile)."""

    def __init__(self, endpoints: Iterable[str]) -> None:
        self.pending = list(endpoints)
        self.answered: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="endpoint-watch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        interval = 0.2
        while self.pending and not self._stop.wait(interval):
            for ep in list(self.pending):
                if tcp_answers(ep):
                    self.pending.remove(ep)
                    self.answered.append(ep)
            interval = min(interval * 2, 1.0)

    def stop(self) -> list[str]:
        """Stop probing; the endpoints that answered."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        return list(self.answered)


def diagnose(opts: ZenohOptions, error: str, answered: Iterable[str] = ()) -> str:
    """Say which endpoint failed and the likely cause: a listener that could not be opened; an
    endpoint that accepted a TCP connection (while the session was being opened, ``answered``, or
    now) but gave no session refused it; one that never did is silent."""
    if "new TCP listener" in error or "Address already in use" in error:
        return f"cannot listen on {', '.join(opts.listen)}: {error.split(' at /')[0]}"
    if not opts.connect:
        return f"cannot open a Zenoh session listening on {opts.endpoints()}: {error.split(' at /')[0]}"
    earlier = set(answered)
    silent, refused = [], []
    for ep in opts.connect:
        now = tcp_answers(ep)
        if now or ep in earlier:
            refused.append((ep, ep.partition("/")[0], now))
        else:
            silent.append(ep)
    # An endpoint that does not answer is the cause; only when all answer was a session refused.
    if silent:
        causes = [
            f"nothing answers at {ep}: wrong address or port, a firewall, or the run's "
            "orchestrator (or world) is not listening there (yet)"
            for ep in silent
        ]
    else:
        causes = [
            f"{ep} {'answers' if now else 'answered'}, but the Zenoh session was "
            "refused: wrong credentials (--auth), a certificate the other side does not "
            f"trust (--tls), or a protocol mismatch ({proto})"
            + ("" if now else "; it answers no more (the run may have ended)")
            for ep, proto, now in refused
        ]
    waited = f" within {opts.connect_timeout_s:g} s" if opts.connect_timeout_s else ""
    return f"cannot connect{waited}: " + "; ".join(causes)


def refused_connections(endpoints: Iterable[str]) -> dict[str, int]:
    """Connections to these listen endpoints (of this host) that the listener closed lately, by
    the peer's address: the sockets in TIME_WAIT whose local port is an endpoint's, as Linux
    lists them (/proc/net/tcp, tcp6; they stay there ~60 s). A listener that refuses a session
    (a wrong password, a certificate of another CA) closes the connection itself, once per
    attempt of the peer; a session that ends normally is closed later, and a plain TCP probe
    (``EndpointWatch``) is closed by the prober. Empty where /proc is not there."""
    ports = set()
    for ep in endpoints:
        try:
            ports.add(int(ep.partition("#")[0].rpartition(":")[2]))
        except ValueError:
            pass
    found: dict[str, int] = {}
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            fields = row.split()
            if len(fields) < 4 or fields[3] != "06":  # 06: TIME_WAIT
                continue
            local, remote = fields[1], fields[2]
            if int(local.rpartition(":")[2], 16) in ports:
                peer = _hex_address(remote.rpartition(":")[0])
                found[peer] = found.get(peer, 0) + 1
    return found


def _hex_address(text: str) -> str:
    """/proc/net/tcp's address (little-endian 32-bit words in hex) as text."""
    import ipaddress

    raw = bytes.fromhex(text)
    words = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
    address = ipaddress.ip_address(words)
    mapped = getattr(address, "ipv4_mapped", None)
    return str(mapped or address)


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port to listen on (now or a moment later) that is free now.

    It is taken from below the kernel's ephemeral range (``ip_local_port_range``, 32768-60999 by
    default): the OS gives the local port of every outgoing connection from that range, so a
    port chosen there (``bind(0)``), free when chosen, can be taken by one of the run's own
    connections before the process that is to listen on it has started ("Address in use": seen
    at N = 50, where some 50 listeners and hundreds of connections start together). A random
    port of [10000, low), tested with a bind; the OS's own choice if 64 tries find none."""
    low = _ephemeral_low()
    rng = random.SystemRandom()
    for _ in range(64 if low > 10000 else 0):
        port = rng.randrange(10000, low)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
            return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _ephemeral_low() -> int:
    """The lowest port of the kernel's ephemeral range (32768 where it cannot be read)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


Item = tuple[str, str, bytes]  # (tag, key, payload): what a process's queue holds


class EventQueue:
    """The one queue that every subscriber callback of a process feeds; its loop waits on it
    (``transport/node.py``; the orchestrator and the bench's floor read it directly).

    Zenoh callbacks only push (tag, key, payload bytes) and return: no decoding and never a
    close or undeclare inside a callback (docs/architecture.md, Zenoh pitfall 4). ``get`` always has a deadline.
    """

    def __init__(self) -> None:
        self._q: queue.SimpleQueue[Item] = queue.SimpleQueue()

    def callback(self, tag: str) -> Callable[[zenoh.Sample], None]:
        q = self._q

        def on_sample(sample: zenoh.Sample) -> None:
            q.put((tag, str(sample.key_expr), sample.payload.to_bytes()))

        return on_sample

    def liveliness_callback(self, tag: str) -> Callable[[zenoh.Sample], None]:
        q = self._q

        def on_sample(sample: zenoh.Sample) -> None:
            kind = "put" if str(sample.kind).upper().endswith("PUT") else "delete"
            q.put((tag, str(sample.key_expr), kind.encode()))

        return on_sample

    def subscribe(self, session: zenoh.Session, key_expr: str, tag: str) -> zenoh.Subscriber:
        return session.declare_subscriber(key_expr, self.callback(tag))

    def subscribe_liveliness(
        self, session: zenoh.Session, key_expr: str, tag: str
    ) -> zenoh.Subscriber:
        return session.liveliness().declare_subscriber(
            key_expr, self.liveliness_callback(tag), history=True
        )

    def push(self, tag: str, key: str, payload: bytes) -> None:
        """For the process itself (e.g. a signal handler asking the loop to stop)."""
        self._q.put((tag, key, payload))

    def get(self, timeout: float | None) -> Item | None:
        """The next item within ``timeout`` seconds (None: until one comes), or None."""
        try:
            return self._q.get(timeout=None if timeout is None else max(timeout, 0.0))
        except queue.Empty:
            return None


def wait_for_tokens(
    events: EventQueue,
    present: set[str],
    expected: Iterable[str],
    deadline_s: float,
    what: str,
    endpoints: str,
    on_other: Callable[[Item], None] | None = None,
) -> None:
    """Wait until every expected liveliness key is in ``present`` (kept up to date from the
    queue's 'alive' items), or raise :class:`JoinTimeout` naming the missing ones. (The nodes
    wait with ``NodeLoop.wait_for_tokens``; this is the bare floor's and the orchestrator's.)"""
    expected = set(expected)
    end = time.monotonic() + deadline_s
    while not expected <= present:
        item = events.get(end - time.monotonic())
        if item is None:
            missing = sorted(expected - present)
            raise JoinTimeout(
                f"{what}: not joined after {deadline_s:g} s: {', '.join(short_key(k) for k in missing)} "
                f"(endpoints tried: {endpoints})"
            )
        track_liveliness(item, present, on_other)


class StopRequested(Exception):
    """SIGTERM or SIGINT reached a process; ``code`` is 143 or 130."""

    def __init__(self, code: int) -> None:
        self.code = code
        super().__init__(f"stopped by signal (exit {code})")


def track_liveliness(
    item: Item,
    present: set[str],
    on_other: Callable[[Item], None] | None = None,
) -> None:
    """Keep ``present`` up to date from a liveliness item; a stop request ends the wait."""
    tag, key, payload = item
    if tag == "stop":
        raise StopRequested(int(payload))
    if tag == "alive":
        if payload == b"put":
            present.add(key)
        else:
            present.discard(key)
    elif on_other is not None:
        on_other(item)


def short_key(key: str) -> str:
    """``agent/3`` from ``formation/<run>/alive/agent/3``."""
    marker = "/alive/"
    return key.split(marker, 1)[1] if marker in key else key


PARENT_PID_VAR = "FORMATION_PARENT_PID"  # set by the orchestrator for its children


def die_with_parent() -> None:
    """Ask Linux to SIGKILL this process when its parent dies (prctl PR_SET_PDEATHSIG).

    A child of ``formation run`` so never outlives the orchestrator, even a SIGKILLed one, and
    even while it is stopped (SIGSTOP): a stopped process runs no handler, so a SIGTERM would wait
    for a SIGCONT that never comes; SIGKILL needs none. (The orchestrator's own stop, on Ctrl-C,
    SIGTERM or the run's end, is graceful: it continues and SIGTERMs its children first.) A parent
    that died before this call (``FORMATION_PARENT_PID`` is not the parent any more) ends this
    process at once. Elsewhere (not Linux, or started by hand) this does nothing; the liveliness
    watch still works.
    """
    import ctypes
    import os
    import signal
    import sys

    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except OSError:
        return
    expected = os.environ.get(PARENT_PID_VAR, "")
    if expected.isdigit() and os.getppid() != int(expected):
        os._exit(1)  # the orchestrator died while this process started


# Runs the OpenSSH client of a remote child (a C program that cannot ask for a death signal
# itself): asks for SIGKILL on the parent's death, checks the parent is still there, and execs.
PDEATHSIG_EXEC = (
    "import ctypes,os,sys;ctypes.CDLL('libc.so.6').prctl(1,9,0,0,0);"
    "os.getppid()==int(sys.argv[1]) or os._exit(1);os.execvp(sys.argv[2],sys.argv[2:])"
)


def declare_token(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    return session.liveliness().declare_token(key)


def subscribe_liveliness(
    session: zenoh.Session, key_expr: str, events: EventQueue
) -> zenoh.Subscriber:
    return events.subscribe_liveliness(session, key_expr, "alive")


def declare_publisher(
    session: zenoh.Session, key: str, drop: bool = False, express: bool = False
) -> zenoh.Publisher:
    """A publisher with CongestionControl.BLOCK (nothing is dropped on the way), or with
    ``drop`` DROP: a link that does not drain drops the message instead of blocking the put (a
    follower's data for its neighbours: docs/architecture.md). ``express``: not batched, sent at
    once."""
    import zenoh

    cc = zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK
    return session.declare_publisher(key, congestion_control=cc, encoding=ENCODING, express=express)


def listen_endpoint(port: int, host: str = "127.0.0.1") -> str:
    return f"tcp/{host}:{port}"


def describe(opts: Sequence[str]) -> str:
    return ", ".join(opts)
