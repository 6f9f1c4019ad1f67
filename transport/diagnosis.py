"""Why a connect failed, in one line: which endpoint, and the likely cause (nothing answers there,
or it answers but refused the session: credentials, a certificate, a protocol), and the sessions
this host's listeners refused lately (``refused_connections``). ``transport/session.py``'s
``open_session`` raises ``ConnectFailed`` with :func:`diagnose`'s line; docs/multi-host.md."""

from __future__ import annotations

import socket
import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from formation.transport.options import ZenohOptions


def holds_connection(endpoint: str) -> bool:
    """Whether this process holds an established TCP connection to the endpoint (its own
    sockets, /proc/self/fd, in /proc/self/net/tcp and tcp6): a session that Zenoh opened keeps
    one; one refused is closed by the other side at each attempt. True where /proc says
    nothing (no claim)."""
    import os

    rest = endpoint.partition("/")[2].partition("#")[0]
    host, _, port = rest.rpartition(":")
    try:
        fds = os.listdir("/proc/self/fd")
    except OSError:
        return True
    inodes = set()
    for fd in fds:
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:  # closed meanwhile (Zenoh's threads open and close sockets)
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    addresses = {host.strip("[]")}
    try:
        addresses |= {str(info[4][0]) for info in socket.getaddrinfo(host.strip("[]"), None)}
    except OSError:
        pass
    seen = False
    for table in ("/proc/self/net/tcp", "/proc/self/net/tcp6"):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        seen = True
        for row in rows:
            fields = row.split()
            if len(fields) < 10 or fields[3] != "01" or fields[9] not in inodes:  # ESTABLISHED
                continue
            address, _, hex_port = fields[2].rpartition(":")
            if int(hex_port, 16) == int(port) and _hex_address(address) in addresses:
                return True
    return not seen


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

    def __init__(
        self, endpoints: Iterable[str], on_refused: Callable[[list[str]], None] | None = None
    ) -> None:
        self.pending = list(endpoints)
        self.answered: list[str] = []
        self.on_refused = on_refused
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="endpoint-watch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        interval = 0.2
        since: dict[str, float] = {}  # endpoint -> when it first answered
        told = False
        while not self._stop.wait(interval):
            for ep in list(self.pending):
                if tcp_answers(ep):
                    self.pending.remove(ep)
                    self.answered.append(ep)
                    since[ep] = time.monotonic()
            interval = min(interval * 2, 1.0)
            if told or self.on_refused is None:
                if not self.pending:
                    return
                continue
            # An endpoint that answers TCP, and that this process holds no connection to
            # REFUSED_AFTER_S later, while Zenoh still tries (the watch runs until zenoh.open
            # returns): it refused the session. Said now: the run's own deadline may end this
            # process before it could say so at its end.
            due = [ep for ep, t in since.items() if time.monotonic() - t >= REFUSED_AFTER_S]
            refused = [ep for ep in due if not holds_connection(ep)]
            if refused:
                self.on_refused(refused)
                told = True

    def stop(self) -> list[str]:
        """Stop probing; the endpoints that answered."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        return list(self.answered)


REFUSED_AFTER_S = 3.0  # an endpoint answers TCP, and holds no connection of ours this long after


def credentials(opts: ZenohOptions) -> str:
    """What a hub may have refused, by what this process presents: its password (``--auth``),
    its certificate or its CA (``--tls``)."""
    kinds = []
    if opts.auth_file:
        kinds.append(
            f"its password (--auth {opts.auth_file}: its first line) is not in the hub's dictionary"
        )
    if opts.tls_dir:
        host = opts.tls_host or "local"
        kinds.append(
            f"its certificate (host {host}'s, --tls {opts.tls_dir}) is not of the hub's CA, or "
            "the hub's certificate is not of its CA (another 'formation certs')"
        )
    if not kinds:
        return (
            "the hub asks for credentials this process does not present (--auth or --tls on "
            "the run's side?), or a protocol mismatch"
        )
    return "; or ".join(kinds)


def say_refused(opts: ZenohOptions, prog: str = "formation") -> Callable[[list[str]], None]:
    """The line a process says at once when its endpoints answer but give it no session (an
    EndpointWatch's ``on_refused``): on stderr, which is its log in a run."""

    def say(answered: list[str]) -> None:
        if opts.connect_timeout_s is not None and opts.connect_timeout_s <= 2 * REFUSED_AFTER_S:
            return  # a deadline this short ends with its own line soon enough
        print(
            f"{prog}: {', '.join(answered)} answer{'s' if len(answered) == 1 else ''}, but gave "
            f"no Zenoh session within {REFUSED_AFTER_S:g} s: refused there, likely: "
            f"{credentials(opts)}; retrying until the join deadline",
            file=sys.stderr,
            flush=True,
        )

    return say


def diagnose(opts: ZenohOptions, error: str, answered: Iterable[str] = ()) -> str:
    """Say which endpoint failed and the likely cause: a listener that could not be opened; an
    endpoint that accepted a TCP connection (while the session was being opened, ``answered``, or
    now) but gave no session refused it; one that never did is silent."""
    if "new TCP listener" in error or "Address already in use" in error:
        return f"cannot listen on {', '.join(opts.listen)}: {error.split(' at /')[0]}"
    if not opts.connect:
        return (
            f"cannot open a Zenoh session listening on {opts.endpoints()}: "
            f"{error.split(' at /')[0]}"
        )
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


def refused_connection_ids(endpoints: Iterable[str]) -> set[tuple[str, str]]:
    """The connections to these listen endpoints (of this host) that the listener closed lately,
    each as its (local, remote) address pair: the sockets in TIME_WAIT whose local port is an
    endpoint's, as Linux lists them (/proc/net/tcp, tcp6; they stay there ~60 s). A listener that
    refuses a session (a wrong password, a certificate of another CA) closes the connection
    itself, once per attempt of the peer; a session that ends normally is closed later, and a
    plain TCP probe (``EndpointWatch``) is closed by the prober. Empty where /proc is not
    there."""
    ports = set()
    for ep in endpoints:
        try:
            ports.add(int(ep.partition("#")[0].rpartition(":")[2]))
        except ValueError:
            pass
    found: set[tuple[str, str]] = set()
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
                found.add((local, remote))
    return found


def refused_connections(
    endpoints: Iterable[str],
    exclude: set[tuple[str, str]] = frozenset(),  # type: ignore[assignment]
) -> dict[str, int]:
    """:func:`refused_connection_ids` by the peer's address (how many from each), less those in
    ``exclude`` (the ones there before: an earlier run's)."""
    found: dict[str, int] = {}
    for pair in refused_connection_ids(endpoints) - (exclude or set()):
        peer = _hex_address(pair[1].rpartition(":")[0])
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
