"""Why a connect failed, in one line: which endpoint, and the likely cause (nothing answers there,
or it answers but refused the session: credentials, a certificate, a protocol), and the sessions
this host's listeners refused lately (``refused_connections``). ``transport/session.py``'s
``open_session`` raises ``ConnectFailed`` with :func:`diagnose`'s line; docs/multi-host.md."""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from formation.transport.options import ZenohOptions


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
