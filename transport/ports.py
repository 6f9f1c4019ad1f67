"""TCP ports to listen on: a free one (below the kernel's ephemeral range), whether a given one is
free, and the endpoint that listens on one. The one home of these (the run's plan,
``orchestrator/network.py``, the bench and the tests take their ports here)."""

from __future__ import annotations

import errno
import ipaddress
import random
import socket
import time
from pathlib import Path

# How long a port handed out stays held (below); a listener is up well within it.
HOLD_S = 60.0
_held: dict[tuple[str, int], tuple[socket.socket, float]] = {}


def _hold(host: str, port: int) -> None:
    """Keep ``port`` bound at ``host`` for :data:`HOLD_S`, with SO_REUSEADDR and not listening:
    another :func:`free_tcp_port` of this host (whose probe binds without SO_REUSEADDR) then
    skips it, while the listener it was chosen for (Zenoh's sets SO_REUSEADDR) binds and
    listens on it all the same (Linux lets two such sockets share a port while neither
    listens). Two runs started at once on one host (two test workers, a sweep's parallel jobs)
    otherwise drew the same port between one's probe and its listener ("Address already in
    use"). Expired holds are released at the next call."""
    now = time.monotonic()
    for key, (sock, until) in list(_held.items()):
        if until <= now:
            sock.close()
            del _held[key]
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError:  # taken between the probe and here: nothing to hold
        sock.close()
        return
    old = _held.pop((host, port), None)
    if old is not None:
        old[0].close()
    _held[(host, port)] = (sock, now + HOLD_S)


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port to listen on (now or a moment later) that is free now, held for the listener
    it is meant for (:func:`_hold`).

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
        _hold(host, port)
        return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port = int(s.getsockname()[1])
    _hold(host, port)
    return port


def _ephemeral_low() -> int:
    """The lowest port of the kernel's ephemeral range (32768 where it cannot be read)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_port_for(address: str) -> int:
    """A port free on this host, at that address if it is one of this host's, else anywhere."""
    try:
        return free_tcp_port(bind_address(address))
    except OSError:
        return free_tcp_port("0.0.0.0")


def port_is_free(host: str, port: int) -> bool:
    """Whether a listener can bind ``port`` at ``host`` now. Only a listener already there counts:
    a port in TIME_WAIT is free (Zenoh's listener reuses it), and an address not of this host is
    Zenoh's to refuse."""
    if port > 65535:
        return False
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as Zenoh's listener
        try:
            s.bind((host, port))
        except OSError as exc:
            return exc.errno != errno.EADDRINUSE
    return True


def bind_address(address: str) -> str:
    """An IPv4 address to probe a free port on (names and IPv6: the wildcard)."""
    try:
        return (
            address
            if isinstance(ipaddress.ip_address(address), ipaddress.IPv4Address)
            else "0.0.0.0"
        )
    except ValueError:
        return "0.0.0.0"


def listen_endpoint(port: int, host: str = "127.0.0.1") -> str:
    """``tcp/HOST:PORT``."""
    return f"tcp/{host}:{port}"
