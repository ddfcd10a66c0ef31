"""Access rules of the lab alone (app/security.py) and the gateway's bounds against a toy upstream (app/gateway.py):
the token, the Host header, same-origin writes; one checked request per connection, slow, large and many
connections bounded, heads parsed strictly. Two real labs and real Chromium: tests/test_security.py."""

from __future__ import annotations

import dataclasses
import http.server
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from app.gateway import Gateway, Upstream, forward_to
from app.http_heads import parse_head
from app.security import COOKIE_NAME, AccessPolicy, without_token
from app.settings import Settings
from tests.servers import exchange

TOKEN = "s3cret-Token_0"


# ---------------------------------------------------------------------------------------------------------------
# The rules
# ---------------------------------------------------------------------------------------------------------------

def hdrs(host: str = "127.0.0.1:8000", **extra: str) -> list[tuple[str, str]]:
    return [("Host", host), *((k.replace("_", "-"), v) for k, v in extra.items())]


def test_host_header_must_name_the_lab() -> None:
    policy = AccessPolicy(None, ["localhost", "127.0.0.1", "::1", "lab.example", ".corp.example"])
    for host in ("127.0.0.1:8000", "localhost", "LOCALHOST.", "[::1]:9090", "lab.example:1", "a.corp.example",
                 "corp.example"):
        assert policy.check("GET", "/", hdrs(host)).allowed, host
    for host in ("evil.example", "127.0.0.1.evil.example", "lab.example.evil", "[::1", "", "a b", "evil@lab.example"):
        decision = policy.check("GET", "/", hdrs(host))
        assert decision.status == 403, host
    assert policy.check("GET", "/", []).status == 403  # no Host at all
    assert policy.check("GET", "/healthz", hdrs("evil.example"), any_host=True).allowed
    assert AccessPolicy(None, None).check("GET", "/", hdrs("anything.example")).allowed
    assert AccessPolicy(None, ["*"]).check("GET", "/", hdrs("anything.example")).allowed


def test_policy_from_settings_names_the_bound_and_public_hosts(tmp_path: Path) -> None:
    def hosts(**kw: Any) -> set[str] | None:
        allowed = AccessPolicy.from_settings(Settings(data_dir=tmp_path, **{"allowed_hosts": [], **kw})).allowed_hosts
        return None if allowed is None else set(allowed)

    assert hosts() == {"localhost", "127.0.0.1", "::1"}
    assert hosts(host="10.0.0.5", token="t") == {"localhost", "127.0.0.1", "::1", "10.0.0.5"}
    assert hosts(host="0.0.0.0", token="t") is None  # every interface, no name given: any host, token required
    assert hosts(host="0.0.0.0", allow_open=True) == {"localhost", "127.0.0.1", "::1"}  # a tokenless demo
    assert hosts(host="0.0.0.0", token="t", public_host="lab.example") == {"localhost", "127.0.0.1", "::1",
                                                                          "lab.example"}
    assert hosts(host="0.0.0.0", token="t", allowed_hosts=["a.example"]) == {"localhost", "127.0.0.1", "::1",
                                                                             "a.example"}
    listed = Settings.model_validate({"data_dir": tmp_path, "allowed_hosts": "a.example, b.example"})
    assert listed.allowed_hosts == ["a.example", "b.example"]


def test_credentials_header_cookie_or_url_token() -> None:
    policy = AccessPolicy(TOKEN, ["127.0.0.1"])
    assert policy.check("GET", "/api/jobs", hdrs()).status == 401
    assert policy.check("GET", "/api/jobs", hdrs(Authorization="Bearer wrong")).status == 401
    assert policy.check("GET", "/api/jobs", hdrs(Authorization=f"Bearer {TOKEN}")).allowed
    assert policy.check("GET", "/api/jobs", hdrs(Cookie=f"a=b; {policy.cookie_header}")).allowed
    assert policy.check("GET", "/api/jobs", hdrs(Cookie=f"{COOKIE_NAME}={TOKEN}")).status == 401  # a digest, not it
    assert policy.check("GET", "/", hdrs(), open_path=True).allowed
    # ?token= on a page load trades the token for the cookie and a clean URL; a wrong one is refused.
    moved = policy.check("GET", f"/?url=rerun%2Bhttp%3A%2F%2Fx&token={TOKEN}&b=", hdrs())
    assert moved.status == 303
    assert dict(moved.headers)["Location"] == "/?url=rerun%2Bhttp%3A%2F%2Fx&b="
    assert dict(moved.headers)["Set-Cookie"] == f"{policy.cookie_header}; HttpOnly; SameSite=Strict; Path=/"
    assert policy.check("GET", "/?token=nope", hdrs()).status == 401
    assert policy.check("GET", f"/?token={TOKEN}", hdrs(), upgrade=True).allowed  # a websocket cannot follow a 303
    assert without_token("/p?token=a&token=b") == "/p"


def test_writes_and_websockets_must_come_from_the_same_origin() -> None:
    for policy in (AccessPolicy(None, ["127.0.0.1"], trusted_origins=["http://ui.example"]),
                   AccessPolicy(TOKEN, ["127.0.0.1"], trusted_origins=["http://ui.example"])):
        auth = {"Cookie": policy.cookie_header or ""} if policy.token else {}
        for origin, allowed in (("http://127.0.0.1:8000", True), ("http://ui.example", True),
                                ("http://127.0.0.1:3000", False), ("http://evil.example", False), ("null", False)):
            assert policy.check("POST", "/api/jobs", hdrs(Origin=origin, **auth)).allowed is allowed, origin
            assert policy.check("GET", "/", hdrs(Origin=origin, **auth), upgrade=True).allowed is allowed, origin
        assert not policy.check("POST", "/x", hdrs(Referer="http://evil.example/page", **auth)).allowed
        assert policy.check("POST", "/x", hdrs(Referer="http://127.0.0.1:8000/", **auth)).allowed
        assert policy.check("GET", "/x", hdrs(Origin="http://evil.example", **auth)).allowed  # reads: SOP guards


# ---------------------------------------------------------------------------------------------------------------
# The gateway's bounds, against a toy upstream
# ---------------------------------------------------------------------------------------------------------------

@dataclasses.dataclass
class Echo:
    """A tiny HTTP/1.1 upstream on loopback that answers each request with its own head."""

    server: http.server.ThreadingHTTPServer
    heads: list[str]

    @property
    def upstream(self) -> Upstream:
        return Upstream("127.0.0.1", self.server.server_address[1])


@pytest.fixture
def echo() -> Iterator[Echo]:
    heads: list[str] = []

    class Handler(http.server.BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"  # keep-alive unless told to close: the gateway must tell it

        def do_GET(self) -> None:
            head = f"{self.requestline}\n{self.headers}"
            heads.append(head)
            body = head.encode()
            self.send_response(200)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Connection", "keep-alive")  # and it keeps its side open: the gateway ends it
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: Any) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield Echo(server, heads)
    finally:
        server.shutdown()
        server.server_close()


def test_gateway_forwards_one_checked_request_per_connection(echo: Echo) -> None:
    policy = AccessPolicy(TOKEN, ["127.0.0.1"])
    with Gateway(policy, forward_to(echo.upstream)) as gateway:
        cookie = f"other=1; {policy.cookie_header}"
        two = (f"GET /a?token={TOKEN} HTTP/1.1\r\nHost: 127.0.0.1\r\nCookie: {cookie}\r\n"
               f"Authorization: Bearer {TOKEN}\r\nConnection: keep-alive\r\n\r\n"
               "GET /b HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n").encode()
        answer = exchange(gateway.port, two.replace(f"?token={TOKEN}".encode(), b""))
        assert answer.startswith(b"HTTP/1.1 200") and b"\r\nConnection: close\r\n" in answer, answer
        assert b"keep-alive" not in answer.partition(b"\r\n\r\n")[0]
        assert [h.splitlines()[0] for h in echo.heads] == ["GET /a HTTP/1.1"]  # the pipelined /b never went on
        forwarded = echo.heads[0].lower()
        assert "connection: close" in forwarded and "authorization" not in forwarded
        assert "cookie: other=1" in forwarded and COOKIE_NAME not in forwarded
        assert exchange(gateway.port, b"GET /a HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n").startswith(b"HTTP/1.1 401")
        assert exchange(gateway.port, f"POST /a HTTP/1.1\r\nHost: 127.0.0.1\r\nCookie: {cookie}\r\n"
                        "Content-Length: 0\r\n\r\n".encode()).startswith(b"HTTP/1.1 405")
        assert len(echo.heads) == 1
        assert (("GET", "/a", 401) in gateway.log) and (("GET", "/a", 0) in gateway.log)


def test_gateway_bounds_slow_large_and_many_connections(echo: Echo) -> None:
    policy = AccessPolicy(None, ["127.0.0.1"])
    with Gateway(policy, forward_to(echo.upstream), header_timeout_s=0.5, max_header_bytes=8192,
                 max_connections=3) as gateway:
        started = time.monotonic()
        slow = exchange(gateway.port, b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # never ends its head
        assert slow.startswith(b"HTTP/1.1 408") and time.monotonic() - started < 4, slow
        big = b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Big: " + b"a" * 20_000 + b"\r\n\r\n"
        assert exchange(gateway.port, big).startswith(b"HTTP/1.1 431")
        assert exchange(gateway.port, b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n").startswith(b"HTTP/1.1 400")  # h2c
        chunked = b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n"
        assert exchange(gateway.port, chunked).startswith(b"HTTP/1.1 411")
        assert exchange(gateway.port, b"GET / HTTP/1.1\r\nHost: a\r\nHost: 127.0.0.1\r\n\r\n").startswith(
            b"HTTP/1.1 400")  # two Host headers: which one would the upstream believe?
        idle = [socket.create_connection(("127.0.0.1", gateway.port)) for _ in range(3)]
        try:
            deadline = time.monotonic() + 5
            while gateway.connections < 3 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert exchange(gateway.port, b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n").startswith(b"HTTP/1.1 503")
        finally:
            for sock in idle:
                sock.close()
        assert echo.heads == []
    assert not gateway.running
    with pytest.raises(ConnectionError):
        socket.create_connection(("127.0.0.1", gateway.port), timeout=1).close()


def test_request_heads_are_parsed_strictly() -> None:
    assert parse_head(b"GET /x?y=1 HTTP/1.1\r\nHost: a\r\n\r\n") is not None
    for bad in (b"GET /x HTTP/1.1\r\nHost: a\r\n folded\r\n\r\n", b"GET http://a/x HTTP/1.1\r\nHost: a\r\n\r\n",
                b"GET /x HTTP/1.1\r\nHost a\r\n\r\n", b"GET /x HTTP/1.1\r\nHost: a\nX: b\r\n\r\n", b"GET /x\r\n\r\n"):
        assert parse_head(bad) is None, bad
