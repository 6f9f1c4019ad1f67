"""The ports a run listens on (transport/ports.py): a port handed out is held, so that another
run started at once on this host draws another, while its own listener still binds it."""

from __future__ import annotations

import socket

import pytest

from formation.transport import ports

pytestmark = pytest.mark.fast


def _plain_bind(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def test_a_port_handed_out_is_held_from_other_probes_but_not_from_its_listener() -> None:
    port = ports.free_tcp_port()
    assert not _plain_bind(port)  # another run's probe (no SO_REUSEADDR) finds it taken
    assert ports.port_is_free("127.0.0.1", port)  # only a listener counts as in use
    with socket.socket() as listener:  # its listener (Zenoh's sets SO_REUSEADDR): binds
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", port))
        listener.listen()
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            conn, _ = listener.accept()  # a connection reaches the listener, not the hold
            conn.close()
    others = {ports.free_tcp_port() for _ in range(50)}
    assert port not in others  # while held, never handed out again


def test_a_hold_is_released_once_it_expires(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(ports, "HOLD_S", 0.0)
    port = ports.free_tcp_port()
    ports.free_tcp_port()  # the next call releases the expired holds, the first among them
    assert _plain_bind(port)
