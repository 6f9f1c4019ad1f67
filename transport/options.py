"""A process's Zenoh options: the flags every process adds, and the zenoh.Config they make.

Every process adds the same flags (:func:`add_zenoh_args`), reads them into a
:class:`ZenohOptions` (:func:`options_from_args`) and opens its session with them
(``transport/session.py``: ``open_session``, which builds the config with :func:`build_config`).
Defaults follow docs/architecture.md ("Zenoh facts"): peer mode, multicast scouting off, explicit
endpoints, ``connect_scouted`` off so ``zenoh.open`` returns at once.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from formation.contract.errors import UserError
from formation.transport.tls import check_tls_dir, tls_files

if TYPE_CHECKING:
    import zenoh

# How a process with a join deadline retries an endpoint that does not answer yet (Zenoh's
# default: 1 s, then x2 up to 4 s). The world's listener comes up while the followers start.
CONNECT_RETRY = {"period_init_ms": 20, "period_max_ms": 100, "period_increase_factor": 1.5}
# Zenoh's convention: a config file named by this variable applies when no -c/--config is given
# (it reaches the children as --zenoh-config: docs/multi-host.md).
# Zenoh's runtimes (the zenoh-runtime crate's app, acc, tx, rx and net: its defaults are one
# worker thread each, two for rx) by role (docs/architecture.md, "Zenoh's threads"). A follower
# hands every runtime over to app (FOLLOWER_RUNTIME): one Zenoh worker thread in all, which
# receives its inbox and its neighbours' data and sends its out and data, and a third fewer
# context switches a tick at N = 50 (docs/benchmarks.md). The world, the leader, the recorder
# and the orchestrator keep Zenoh's own counts: with one worker thread in each runtime
# (ONE_WORKER_EACH) a process stalls every send when one link is blocked, and with a frozen
# recorder and record.on_stall = "continue" the world stopped beating and was declared frozen
# (tests/test_freeze.py). A user's own ZENOH_RUNTIME wins, for every process (``()``: Zenoh's
# defaults everywhere); `formation bench --json` says which values ran.
RUNTIME_ENV = "ZENOH_RUNTIME"
ONE_WORKER_EACH = (
    "(app: (worker_threads: 1), acc: (worker_threads: 1), tx: (worker_threads: 1), "
    "rx: (worker_threads: 1), net: (worker_threads: 1))"
)
FOLLOWER_RUNTIME = (
    "(acc: (handover: app), tx: (handover: app), rx: (handover: app), net: (handover: app))"
)
ROLE_RUNTIMES = {"agent": FOLLOWER_RUNTIME}  # role -> ZENOH_RUNTIME (absent: Zenoh's own)


def use_role_runtime(role: str) -> str | None:
    """Before the process opens its first session (Zenoh reads ZENOH_RUNTIME once, then): the
    role's Zenoh runtime settings, unless the environment has its own. Returns what is in
    effect (None: Zenoh's defaults)."""
    own = os.environ.get(RUNTIME_ENV)
    if own is not None:
        return own
    value = ROLE_RUNTIMES.get(role)
    if value is not None:
        os.environ[RUNTIME_ENV] = value
    return value


CONFIG_ENV = "ZENOH_CONFIG"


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
        help="the same as --zenoh-set, in Zenoh's own spelling, e.g. "
        "--cfg 'transport/link/tx/lease:3000'",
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
        # A blocking put to a peer that takes nothing (a host cut off: no FIN) waits at most the
        # lease, then Zenoh closes that link (its default waits 5 s): the world goes on, within
        # the lease, and applies on_agent_loss to the followers whose tokens went with it.
        put(
            "transport/link/tx/queue/congestion_control/block/wait_before_close",
            str(int(opts.lease_ms) * 1000),
        )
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
