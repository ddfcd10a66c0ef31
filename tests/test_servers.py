"""The test harness's real server (tests/servers.py): a port lost between finding it free and binding it."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests import servers


def test_a_start_that_loses_its_port_is_retried_on_fresh_ports(tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = int(taken.getsockname()[1])
        real = servers.free_port
        ports: Iterator[int] = iter([busy])
        # The first port the harness asks for is one another process holds, as when a port is taken between
        # free_port() and the server's bind; every later one is really free.
        monkeypatch.setattr(servers, "free_port", lambda: next(ports, None) or real())
        with servers.server(tmp_path) as (proc, client):
            assert client.get("/healthz").status_code == 200 and proc.poll() is None
            assert client.base_url.port != busy
        logs = {p.name: p.read_text() for p in tmp_path.glob("server-*.log")}
        assert servers.BIND_RACE in logs[f"server-{busy}.log"] and len(logs) == 2


def test_a_server_that_fails_otherwise_fails_the_test_with_its_log(tmp_path: Path) -> None:
    with pytest.raises(AssertionError, match="MPCU_PORT"), servers.server(tmp_path, MPCU_PORT="not-a-port"):
        pass
