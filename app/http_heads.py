"""HTTP/1.x heads as the gateway (:mod:`app.gateway`) reads and writes them: strictly parsed requests, short
plain-text responses, an upstream response's head made to close its connection and its declared length."""

from __future__ import annotations

import dataclasses
import http
import re
from collections.abc import Iterable

from app.security import header

_TOKEN = re.compile(r"^[!#$%&'*+.^_`|~0-9A-Za-z-]+$")
HOP_BY_HOP = frozenset({"connection", "keep-alive", "proxy-connection", "te", "trailer", "transfer-encoding",
                        "upgrade", "proxy-authorization", "http2-settings"})
"""Request headers that concern one connection, not the request: never forwarded."""


@dataclasses.dataclass(frozen=True)
class RequestHead:
    """One parsed HTTP/1.x request line and its headers."""

    method: str
    target: str
    version: str
    headers: tuple[tuple[str, str], ...]

    @property
    def path(self) -> str:
        return self.target.partition("?")[0]

    def header(self, name: str) -> str | None:
        return header(self.headers, name)

    @property
    def upgrade(self) -> bool:
        """Whether it asks for a websocket (other upgrades, such as h2c, are dropped and served as plain HTTP)."""
        connection = {t.strip().lower() for t in (self.header("connection") or "").split(",")}
        return "upgrade" in connection and (self.header("upgrade") or "").strip().lower() == "websocket"


def parse_head(raw: bytes) -> RequestHead | None:
    """The request head ``raw`` (up to and including the blank line), or ``None`` when it is not strict HTTP/1.x.

    Strict: CRLF line ends only, no folded or nameless header lines, an origin-form target (``/...``).
    """
    lines = raw.decode("latin-1").removesuffix("\r\n\r\n").split("\r\n")
    parts = lines[0].split(" ")
    if len(parts) != 3:
        return None
    method, target, version = parts
    if version not in ("HTTP/1.1", "HTTP/1.0") or not _TOKEN.match(method) or not target.startswith("/"):
        return None
    headers: list[tuple[str, str]] = []
    for line in lines[1:]:
        name, sep, value = line.partition(":")
        if not sep or not _TOKEN.match(name) or "\r" in value or "\n" in value or "\0" in value:
            return None
        headers.append((name, value.strip(" \t")))
    if any(c in target for c in "\r\n\0 "):
        return None
    return RequestHead(method=method, target=target, version=version, headers=tuple(headers))


def response(status: int, reason: str = "", headers: Iterable[tuple[str, str]] = (), *, body: bool = True) -> bytes:
    text = (reason + "\n").encode() if reason and body else b""
    lines = [f"HTTP/1.1 {status} {http.HTTPStatus(status).phrase}", "Content-Type: text/plain; charset=utf-8",
             f"Content-Length: {len(text)}", "Connection: close", *(f"{k}: {v}" for k, v in headers)]
    return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + text


def closing(response: bytes) -> bytes:
    """A response head with its connection headers replaced by ``Connection: close``."""
    lines = response.decode("latin-1").removesuffix("\r\n\r\n").split("\r\n")
    kept = [line for line in lines[1:]
            if line.partition(":")[0].strip().lower() not in ("connection", "keep-alive", "proxy-connection")]
    return ("\r\n".join([lines[0], *kept, "Connection: close"]) + "\r\n\r\n").encode("latin-1")


def content_length(response: bytes) -> int | None:
    """The ``Content-Length`` of a response head, or ``None`` (chunked, or until the upstream closes)."""
    for line in response.decode("latin-1").split("\r\n")[1:]:
        name, _, value = line.partition(":")
        if name.strip().lower() == "transfer-encoding":
            return None
        if name.strip().lower() == "content-length" and value.strip().isdigit():
            return int(value.strip())
    return None
