"""An authenticating reverse proxy: one public port in front of a server bound to loopback (the scene, the viewer).

Viser and the rerun CLI have no access hook, so each listens on 127.0.0.1 on an internal port and a
:class:`Gateway` listens on the public one. Per connection it reads one request head (bounded in time and
size), asks the lab's :class:`~app.security.AccessPolicy` about its ``Host`` and credentials, asks its route
where the request goes, and then forwards it with ``Connection: close``, so one connection carries exactly
one checked request: no second request can follow unchecked. A websocket upgrade is spliced both ways once the
upstream answers 101. Request bodies must say their ``Content-Length`` (no chunked uploads: browsers never
send them, and framing them here would be a second HTTP parser to get right); exactly that many bytes go on.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import threading
from collections.abc import Callable, Iterable
from types import TracebackType

from app import http_heads as heads
from app.http_heads import RequestHead
from app.security import AccessPolicy, Decision, without_token

_CHUNK = 64 * 1024


class GatewayError(RuntimeError):
    """The gateway could not bind its port."""


@dataclasses.dataclass(frozen=True)
class Upstream:
    """Where a checked request goes: a server on this machine."""

    host: str
    port: int


Route = Callable[[RequestHead], "Upstream | Decision"]
"""Maps a request that passed the policy to its upstream, or to a refusal."""


def forward_to(upstream: Upstream, *, methods: Iterable[str] = ("GET", "HEAD")) -> Route:
    """A route sending every request with one of ``methods`` to ``upstream`` (others: 405)."""
    allowed = frozenset(m.upper() for m in methods)

    def route(head: RequestHead) -> Upstream | Decision:
        return upstream if head.method in allowed else Decision(405, f"{head.method} is not served here")

    return route


class Gateway:
    """An authenticating reverse proxy on one port, run by asyncio in its own thread; stoppable and bounded."""

    def __init__(
        self,
        policy: AccessPolicy,
        route: Route,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        port_tries: int = 1,
        name: str = "gateway",
        header_timeout_s: float = 10.0,
        body_timeout_s: float = 30.0,
        connect_timeout_s: float = 5.0,
        max_header_bytes: int = 32 * 1024,
        max_connections: int = 256,
        response_headers: Callable[[RequestHead], list[tuple[str, str]]] | None = None,
    ) -> None:
        """Describe the gateway; nothing listens until :meth:`start`.

        Args:
            policy: the lab's access rules, applied to every request.
            route: where a request that passed the policy goes (or a refusal).
            host: the public bind address.
            port: the public port (0: any free one).
            port_tries: when ``port`` is taken, try this many consecutive ports in all (1: fail at once).
            name: for the thread's name and messages.
            header_timeout_s: a client must send its whole request head within this (then 408).
            body_timeout_s: the longest pause inside a request body.
            connect_timeout_s: how long to wait for the upstream to accept (then 502).
            max_header_bytes: the largest request head (then 431).
            max_connections: connections served at once; more are answered 503 and closed.
            response_headers: headers to add to the final response to a forwarded (non-websocket) request, from
                its head (the 3-D scene's link cookie); ``None``: add none.
        """
        self.policy, self.route = policy, route
        self.host, self.requested_port, self.port_tries = host, port, max(1, port_tries)
        self.name = name
        self.header_timeout_s, self.body_timeout_s = header_timeout_s, body_timeout_s
        self.connect_timeout_s = connect_timeout_s
        self.max_header_bytes, self.max_connections = max_header_bytes, max_connections
        self.response_headers = response_headers
        self.log: collections.deque[tuple[str, str, int]] = collections.deque(maxlen=512)
        """The latest requests as (method, path, status): 0 when forwarded, else the refusal's status."""
        self.bytes_to_clients = 0
        """Bytes the upstreams sent back through this gateway."""
        self._port: int | None = None
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping: asyncio.Event | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._error: BaseException | None = None

    @property
    def port(self) -> int:
        """The bound port (after :meth:`start`)."""
        return self._port if self._port is not None else self.requested_port

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def connections(self) -> int:
        """Connections open right now."""
        return len(self._tasks)

    def start(self, *, timeout_s: float = 10.0) -> Gateway:
        """Bind and serve.

        Raises:
            GatewayError: no port of the ``port_tries`` from ``port`` could be bound.
        """
        if self._thread is not None:
            raise GatewayError(f"the {self.name} gateway was already started")
        ready = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(ready,), name=f"{self.name}-gateway", daemon=True)
        self._thread.start()
        if not ready.wait(timeout_s) or self._error is not None:
            error = self._error
            self.stop()
            raise GatewayError(f"the {self.name} gateway could not listen on {self.host}:{self.requested_port}: "
                               f"{error or 'timed out'}")
        return self

    def stop(self, *, timeout_s: float = 5.0) -> None:
        """Close the port and every connection through it (idempotent)."""
        thread, self._thread = self._thread, None
        loop, stopping = self._loop, self._stopping
        if loop is not None and stopping is not None:
            with contextlib.suppress(RuntimeError):  # the loop already ended
                loop.call_soon_threadsafe(stopping.set)
        if thread is not None:
            thread.join(timeout_s)

    def __enter__(self) -> Gateway:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    # ------------------------------------------------------------------------------------------ the event loop

    def _run(self, ready: threading.Event) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._main(ready))
        except BaseException as exc:  # report a failure to bind instead of dying silently
            self._error = exc
        finally:
            ready.set()
            loop.close()

    async def _main(self, ready: threading.Event) -> None:
        self._stopping = asyncio.Event()
        server: asyncio.Server | None = None
        error: OSError | None = None
        for attempt in range(self.port_tries):
            port = self.requested_port + attempt if self.requested_port else 0
            if port > 65535:
                break
            try:
                server = await asyncio.start_server(self._handle, self.host or None, port,
                                                    limit=self.max_header_bytes)
                break
            except OSError as exc:
                error = exc
        if server is None:
            self._error = error or OSError("no port left to try")
            return
        self._port = int(server.sockets[0].getsockname()[1])
        ready.set()
        await self._stopping.wait()
        server.close()
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        with contextlib.suppress(Exception):
            await asyncio.wait_for(server.wait_closed(), 2.0)

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)
        try:
            if len(self._tasks) > self.max_connections:
                await self._refuse(reader, writer, "?", "?", Decision(503, "too many connections"), linger_s=0.25)
                return
            await self._serve(reader, writer)
        except (ConnectionError, asyncio.IncompleteReadError, TimeoutError, asyncio.LimitOverrunError):
            pass
        except asyncio.CancelledError:
            pass  # stop() closes every connection; asyncio would log a cancelled handler as an error
        finally:
            self._tasks.discard(task)
            writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.wait_closed(), 1.0)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            raw = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), self.header_timeout_s)
        except asyncio.LimitOverrunError:
            return await self._refuse(reader, writer, "?", "?", Decision(431, "request head too large"))
        except asyncio.IncompleteReadError:
            return None  # the client went away
        except TimeoutError:
            return await self._refuse(reader, writer, "?", "?", Decision(408, "request head not received in time"))
        head = heads.parse_head(raw)
        if head is None:
            return await self._refuse(reader, writer, "?", "?", Decision(400, "malformed request (HTTP/1.1 only)"))
        lengths = {v.strip() for k, v in head.headers if k.lower() == "content-length"}
        hosts = [v for k, v in head.headers if k.lower() == "host"]
        if head.header("transfer-encoding") is not None:
            malformed: Decision | None = Decision(411, "send a Content-Length")
        elif len(lengths) > 1 or not all(v.isdigit() for v in lengths) or len(hosts) != 1:
            malformed = Decision(400, "malformed request headers")
        else:
            malformed = None
        if malformed is not None:
            return await self._refuse(reader, writer, head.method, head.path, malformed)
        decision = self.policy.check(head.method, head.target, head.headers, upgrade=head.upgrade)
        target = self.route(head) if decision.allowed else decision
        if isinstance(target, Decision):
            return await self._refuse(reader, writer, head.method, head.path, target, body=head.method != "HEAD")
        self.log.append((head.method, head.path, 0))
        try:
            up_reader, up_writer = await asyncio.wait_for(
                asyncio.open_connection(target.host, target.port, limit=self.max_header_bytes * 2),
                self.connect_timeout_s)
        except (OSError, TimeoutError):
            writer.write(heads.response(502, f"the {self.name} server is not answering"))
            return None
        try:
            await self._forward(head, lengths.pop() if lengths else "0", reader, writer, up_reader, up_writer)
        finally:
            up_writer.close()

    async def _refuse(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, method: str, path: str,
                      decision: Decision, *, body: bool = True, linger_s: float = 1.0) -> None:
        self.log.append((method, path, decision.status))
        writer.write(heads.response(decision.status, decision.reason, decision.headers, body=body))
        await writer.drain()
        # Read (and drop) what the client is still sending for a moment: closing with unread input makes the
        # kernel reset the connection, and the client would see the reset instead of the refusal.
        with contextlib.suppress(Exception):
            writer.write_eof()
            async with asyncio.timeout(linger_s):
                received = 0
                while received < 1024 * 1024 and (data := await reader.read(_CHUNK)):
                    received += len(data)

    async def _forward(self, head: RequestHead, length: str, reader: asyncio.StreamReader,
                       writer: asyncio.StreamWriter, up_reader: asyncio.StreamReader,
                       up_writer: asyncio.StreamWriter) -> None:
        named = {t.strip().lower() for t in (head.header("connection") or "").split(",")}
        headers = [(k, v) for k, v in self.policy.strip_credentials(head.headers)
                   if k.lower() not in heads.HOP_BY_HOP and k.lower() not in named]
        if head.upgrade:
            headers += [("Connection", "Upgrade"), ("Upgrade", "websocket")]
        else:
            headers.append(("Connection", "close"))
        lines = [f"{head.method} {without_token(head.target)} {head.version}", *(f"{k}: {v}" for k, v in headers)]
        up_writer.write(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1"))
        await up_writer.drain()
        if int(length) and not await self._copy(reader, up_writer, limit=int(length)):
            return  # the client stopped mid-body
        if head.upgrade:
            response = await asyncio.wait_for(up_reader.readuntil(b"\r\n\r\n"), self.header_timeout_s)
            if response.split(b" ", 2)[1:2] == [b"101"]:
                await self._send(writer, response)
                await self._first_of(self._copy(reader, up_writer), self._copy(up_reader, writer, count=True))
                return
            await self._send(writer, heads.closing(response))
            await self._first_of(self._copy(up_reader, writer, count=True), self._until_closed(reader))
            return
        # One request per connection: the response runs until the upstream closes, or the client does.
        await self._first_of(self._respond(head, up_reader, writer), self._until_closed(reader))

    async def _respond(self, head: RequestHead, up_reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """Pass the upstream's response on, its head saying ``Connection: close`` (no client reuses this one),
        and end it where its ``Content-Length`` says, should the upstream keep its side open."""
        while True:
            response = await up_reader.readuntil(b"\r\n\r\n")
            status = response[9:12]
            interim = status[:1] == b"1"  # "HTTP/1.1 1xx": 100 Continue and friends come before the answer
            if not interim and self.response_headers is not None and (extra := self.response_headers(head)):
                added = "".join(f"{k}: {v}\r\n" for k, v in extra).encode("latin-1")
                response = response[:-2] + added + b"\r\n"
            await self._send(writer, response if interim else heads.closing(response))
            if not interim:
                break
        if head.method == "HEAD" or status in (b"204", b"304"):
            return
        length = heads.content_length(response)
        await self._copy(up_reader, writer, limit=length, count=True, timed=False)

    async def _send(self, writer: asyncio.StreamWriter, data: bytes) -> None:
        writer.write(data)
        self.bytes_to_clients += len(data)
        await writer.drain()

    async def _copy(self, source: asyncio.StreamReader, sink: asyncio.StreamWriter, *, limit: int | None = None,
                    count: bool = False, timed: bool = True) -> bool:
        """Copy until EOF (or ``limit`` bytes); True when it got everything it wanted.

        ``timed``: with a ``limit``, no pause may last past ``body_timeout_s`` (a request body).
        """
        remaining = limit
        while remaining is None or remaining > 0:
            size = _CHUNK if remaining is None else min(_CHUNK, remaining)
            if remaining is None or not timed:
                data = await source.read(size)
            else:
                data = await asyncio.wait_for(source.read(size), self.body_timeout_s)
            if not data:
                return remaining is None
            sink.write(data)
            await sink.drain()
            if count:
                self.bytes_to_clients += len(data)
            if remaining is not None:
                remaining -= len(data)
        return True

    @staticmethod
    async def _until_closed(reader: asyncio.StreamReader) -> None:
        """Wait for the client to hang up (anything it sends after its one request is dropped)."""
        while await reader.read(_CHUNK):
            pass

    @staticmethod
    async def _first_of(*coroutines: collections.abc.Coroutine[object, object, object]) -> None:
        tasks = [asyncio.ensure_future(c) for c in coroutines]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
