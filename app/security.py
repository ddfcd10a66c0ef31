"""The lab's access rules, one owner for every port: the ``Host`` header, the token, and same-origin checks.

Every surface asks :class:`AccessPolicy`: the API (through :class:`AccessMiddleware`), and the gateways in front
of the 3-D scene and the rerun viewer (:mod:`app.gateway`). The rules:

- **Host.** A request's ``Host`` (port ignored) must name this lab: the bind address, ``MPCU_PUBLIC_HOST``,
  ``localhost``, ``127.0.0.1``, ``[::1]`` or one of ``MPCU_ALLOWED_HOSTS``. A DNS-rebinding page reaches the lab
  under its own host name and is refused (403), with or without a token. Binding every interface with a token but
  neither a public host nor allowed hosts accepts any host name (the token guards everything).
- **Credentials** (with a token): ``Authorization: Bearer <token>``, or the cookie :data:`COOKIE_NAME`, or
  ``?token=<token>`` in the URL, which a page load answers with a 303 to the same URL without it plus the cookie.
  Cookies belong to a host name, not a port, so one visit to the dashboard with ``?token=`` opens the scene and the
  viewer ports of that host too. Comparisons are constant-time.
- **Same origin** (always): a request that changes something (not GET, HEAD or OPTIONS) or opens a websocket, and
  that names an ``Origin`` (or, lacking one, a ``Referer``), must come from the URL's own origin or one of
  ``MPCU_CORS_ORIGINS``. That stops cross-site forms and websockets (CSRF, CSWSH) in the tokenless loopback mode,
  and cookie-carrying requests from another port of the same host (SameSite counts ports as one site). Browsers
  always send ``Origin`` on those requests; a client without one is not a browser and proves itself with its token.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import json
from collections.abc import Callable, Iterable, MutableMapping, Sequence
from typing import TYPE_CHECKING, Any
from urllib.parse import unquote, urlsplit

if TYPE_CHECKING:
    from app.settings import Settings

COOKIE_NAME = "mpcu_token"
"""The cookie that carries the lab's credential after a ``?token=`` visit (HttpOnly, SameSite=Strict, Path=/)."""
TOKEN_PARAM = "token"
"""The query parameter a browser opens the lab with once (``/?token=...``)."""
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
WILDCARD_BINDS = ("0.0.0.0", "::", "")

Headers = Sequence[tuple[str, str]]
"""Request headers as (name, value) pairs, names in any case, in arrival order."""


@dataclasses.dataclass(frozen=True)
class Decision:
    """What to do with one request: pass it on (``status == 0``) or answer ``status`` with ``headers``."""

    status: int = 0
    reason: str = ""
    headers: tuple[tuple[str, str], ...] = ()

    @property
    def allowed(self) -> bool:
        return self.status == 0


ALLOW = Decision()


def header(headers: Headers, name: str) -> str | None:
    """The first value of header ``name`` (case-insensitive), or ``None``."""
    name = name.lower()
    return next((value for key, value in headers if key.lower() == name), None)


def host_name(host: str) -> str | None:
    """The host name of a ``Host`` header or URL netloc, lower case, port and trailing dot dropped.

    ``"[::1]:8000"`` gives ``"::1"``; a malformed value gives ``None``.
    """
    host = host.strip().lower()
    if host.startswith("["):
        end = host.find("]")
        rest = host[end + 1 :] if end > 0 else "?"
        if rest and not rest.startswith(":"):
            return None
        name = host[1:end]
    else:
        name = host.rsplit(":", 1)[0] if host.count(":") == 1 else host
    name = name.rstrip(".")
    if not name or any(c.isspace() or c in "/?#@\\" for c in name):
        return None
    return name


def _netloc(host: str, scheme: str | None) -> str:
    """``host[:port]`` lower case, with the scheme's default port dropped (80 for http, 443 for https)."""
    host = host.strip().lower()
    for default_scheme, port in (("http", ":80"), ("https", ":443")):
        if host.endswith(port) and scheme in (None, default_scheme):
            return host[: -len(port)]
    return host


def without_token(target: str) -> str:
    """``target`` (path and query) with every ``token=`` query parameter removed, the rest byte-for-byte."""
    path, _, query = target.partition("?")
    kept = [part for part in query.split("&") if part and unquote(part.split("=", 1)[0]) != TOKEN_PARAM]
    return f"{path}?{'&'.join(kept)}" if kept else path


def _query_token(target: str) -> str | None:
    query = target.partition("?")[2]
    for part in query.split("&"):
        name, _, value = part.partition("=")
        if unquote(name) == TOKEN_PARAM:
            return unquote(value.replace("+", " "))
    return None


def _cookie(headers: Headers, name: str) -> str | None:
    for key, value in headers:
        if key.lower() != "cookie":
            continue
        for pair in value.split(";"):
            k, _, v = pair.strip().partition("=")
            if k == name:
                return v.strip().strip('"')
    return None


def _equal(given: str, expected: str) -> bool:
    return hmac.compare_digest(given.encode("utf-8", "surrogateescape"), expected.encode("utf-8", "surrogateescape"))


class AccessPolicy:
    """Who may reach the lab: the allowed ``Host`` names, the token (if any), the origins trusted for writes."""

    def __init__(
        self, token: str | None, allowed_hosts: Iterable[str] | None, *, trusted_origins: Iterable[str] = ()
    ) -> None:
        """Args:
            token: the lab's secret; ``None`` or empty: no credentials needed (loopback mode).
            allowed_hosts: host names a request's ``Host`` may name (port ignored; ``.example.com`` allows its
                subdomains too); ``None`` or a ``"*"`` among them allows any.
            trusted_origins: origins (``scheme://host[:port]``) besides the request's own that may send writes
                and open websockets (the CORS origins).
        """
        self.token = token or None
        hosts = None if allowed_hosts is None else {h.strip().lower().rstrip(".") for h in allowed_hosts}
        if hosts is not None:
            hosts = {h[1:-1] if h.startswith("[") and h.endswith("]") else h for h in hosts if h}
        self.allowed_hosts: frozenset[str] | None = None if hosts is None or "*" in hosts else frozenset(hosts)
        self.trusted_origins = frozenset(o.rstrip("/").lower() for o in trusted_origins)
        # The cookie holds a digest of the token: any token fits a cookie value, and the cookie alone does not
        # reveal the Bearer secret (it is a credential all the same: HttpOnly keeps it from scripts).
        self.cookie_value = (hashlib.sha256(f"mpcu-cookie\0{self.token}".encode()).hexdigest()
                             if self.token else None)

    @classmethod
    def from_settings(cls, settings: Settings) -> AccessPolicy:
        """The policy of a lab configured by ``settings`` (see the module docstring for the host names)."""
        extra = list(settings.allowed_hosts)
        if settings.host in WILDCARD_BINDS and not settings.public_host and not extra and settings.token:
            # Every interface and no name to check against (a published container): the token guards it all.
            # Without a token (MPCU_ALLOW_OPEN, a local demo) only the loopback names pass: no DNS rebinding.
            return cls(settings.token, None, trusted_origins=settings.cors_origins)
        hosts = [*LOOPBACK_NAMES, *extra]
        if settings.host not in WILDCARD_BINDS:
            hosts.append(settings.host)
        if settings.public_host:
            hosts.append(settings.public_host)
        return cls(settings.token, hosts, trusted_origins=settings.cors_origins)

    @property
    def cookie_header(self) -> str | None:
        """``Cookie`` header value that authenticates a client (``None`` without a token)."""
        return f"{COOKIE_NAME}={self.cookie_value}" if self.cookie_value else None

    def host_allowed(self, host: str | None) -> bool:
        """Whether a ``Host`` header value names this lab."""
        if host is None:
            return False
        name = host_name(host)
        if name is None:
            return False
        if self.allowed_hosts is None:
            return True
        return name in self.allowed_hosts or any(
            h.startswith(".") and (name.endswith(h) or name == h[1:]) for h in self.allowed_hosts
        )

    def same_origin(self, headers: Headers) -> bool:
        """Whether the request's ``Origin`` (or ``Referer``) is its own origin or a trusted one; absent: True."""
        origin = header(headers, "origin")
        if origin is None:
            referer = header(headers, "referer")
            if referer is None:
                return True
            parts = urlsplit(referer)
            origin = f"{parts.scheme}://{parts.netloc}"
        origin = origin.strip().rstrip("/").lower()
        if origin in self.trusted_origins:
            return True
        parts = urlsplit(origin)
        host = header(headers, "host")
        if parts.scheme not in ("http", "https") or not parts.netloc or host is None:
            return False  # "null" (sandboxed frames, file://) and anything odd
        return _netloc(parts.netloc, parts.scheme) == _netloc(host, None)

    def check(
        self, method: str, target: str, headers: Headers, *, upgrade: bool = False, open_path: bool = False,
        any_host: bool = False,
    ) -> Decision:
        """Decide one request.

        Args:
            method: the HTTP method.
            target: path and query, as sent (``/api/jobs?x=1``).
            headers: the request's headers.
            upgrade: it asks for a websocket.
            open_path: the path needs no credentials (the dashboard's page and files, CORS preflights).
            any_host: skip the ``Host`` check (``/healthz``, for probes that name the container's address).

        Returns:
            :data:`ALLOW`, a 303 that trades ``?token=`` for the cookie, 401 (no or wrong credentials) or 403
            (a foreign ``Host`` or a cross-origin write).
        """
        if not any_host and not self.host_allowed(header(headers, "host")):
            return Decision(403, "this lab does not answer to that Host (see MPCU_ALLOWED_HOSTS)")
        if (upgrade or method.upper() not in SAFE_METHODS) and not self.same_origin(headers):
            return Decision(403, "cross-origin request refused")
        if self.token is None:
            return ALLOW
        in_query = _query_token(target)
        if in_query is not None:
            if not _equal(in_query, self.token):
                return Decision(401, "wrong token", (("WWW-Authenticate", "Bearer"),))
            if method.upper() in ("GET", "HEAD") and not upgrade:
                return Decision(303, "token accepted", (("Location", without_token(target)),
                                                         ("Set-Cookie", self.set_cookie()),
                                                         ("Cache-Control", "no-store")))
            return ALLOW
        authorization = header(headers, "authorization")
        if authorization is not None and authorization[:7].lower() == "bearer ":
            if _equal(authorization[7:].strip(), self.token):
                return ALLOW
            return Decision(401, "wrong bearer token", (("WWW-Authenticate", "Bearer"),))
        cookie = _cookie(headers, COOKIE_NAME)
        if cookie is not None and self.cookie_value is not None and _equal(cookie, self.cookie_value):
            return ALLOW
        if open_path:
            return ALLOW
        return Decision(401, "this lab needs its token: open it once as /?token=<token>, or send "
                             "Authorization: Bearer <token>", (("WWW-Authenticate", "Bearer"),))

    def set_cookie(self) -> str:
        """The ``Set-Cookie`` value a ``?token=`` visit answers with (a session cookie)."""
        return f"{COOKIE_NAME}={self.cookie_value}; HttpOnly; SameSite=Strict; Path=/"

    def strip_credentials(self, headers: Headers) -> list[tuple[str, str]]:
        """``headers`` without ``Authorization`` and without this lab's cookie (what a gateway forwards)."""
        kept: list[tuple[str, str]] = []
        for key, value in headers:
            lower = key.lower()
            if lower == "authorization":
                continue
            if lower == "cookie":
                pairs = [p for p in value.split(";") if p.strip().partition("=")[0] != COOKIE_NAME]
                if not any(p.strip() for p in pairs):
                    continue
                value = ";".join(pairs).strip()
            kept.append((key, value))
        return kept


def api_access(method: str, path: str) -> tuple[bool, bool]:
    """The API's open paths: ``(open_path, any_host)`` for :meth:`AccessPolicy.check`.

    ``/healthz`` (the container's HEALTHCHECK) answers every host without credentials and says nothing secret; the
    dashboard page and its files load without credentials (their API calls need them), and so do CORS preflights.
    """
    if path == "/healthz":
        return True, True
    return method.upper() == "OPTIONS" or path == "/" or path.startswith("/static/"), False


class AccessMiddleware:
    """ASGI middleware: every HTTP request and websocket through :meth:`AccessPolicy.check` (refusals as JSON)."""

    def __init__(self, app: Any, *, policy: Callable[[], AccessPolicy],
                 access: Callable[[str, str], tuple[bool, bool]] = api_access) -> None:
        """Args:
            app: the wrapped ASGI app.
            policy: the policy to apply (called per request; cache it in the caller).
            access: ``(method, path) -> (open_path, any_host)``.
        """
        self.app, self.policy, self.access = app, policy, access

    async def __call__(self, scope: MutableMapping[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        upgrade = scope["type"] == "websocket"
        method = "GET" if upgrade else str(scope["method"])
        raw_path = scope.get("raw_path") or scope["path"].encode()
        query = scope.get("query_string", b"")
        target = raw_path.decode("latin-1") + (f"?{query.decode('latin-1')}" if query else "")
        headers = [(k.decode("latin-1"), v.decode("latin-1")) for k, v in scope.get("headers", [])]
        open_path, any_host = self.access(method, scope["path"])
        decision = self.policy().check(method, target, headers, upgrade=upgrade, open_path=open_path,
                                       any_host=any_host)
        if query and b"token" in query:
            # Neither the app nor the server's access log (which prints this scope's query) sees the token.
            scope["query_string"] = without_token(f"/?{query.decode('latin-1')}")[2:].encode("latin-1")
        if decision.allowed:
            await self.app(scope, receive, send)
        elif upgrade:
            await send({"type": "websocket.close", "code": 1008})
        else:
            body = json.dumps({"detail": decision.reason}).encode()
            raw = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                   *((k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in decision.headers)]
            await send({"type": "http.response.start", "status": decision.status, "headers": raw})
            await send({"type": "http.response.body", "body": body if method != "HEAD" else b""})
