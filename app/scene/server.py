"""The lab's viser server: one per lab, one :class:`~app.scene.session.Session` per connected browser.

A link can open a given scene and model (the dashboard's job link, ``SCENE_URL?env=ENV&model=MODEL_ID``). Viser's
page opens its websocket without the page's query string, so the server reads the request from the websocket's
handshake instead: its own query (``ws://HOST/?env=...``, what the page connects to when opened with viser's
``?websocket=`` parameter), else the :data:`LINK_COOKIE` the gateway sets when it serves the page from such a link
(:func:`link_cookie`). Neither present: the first scene and its shipped model; either naming something unknown:
said in the panel, and the default shown.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import ctypes
import functools
import gc
import http.cookies
import threading
import urllib.parse
from collections.abc import Callable
from pathlib import Path

import torch
import viser

from app.scene.archive import SessionArchive
from app.scene.catalog import ModelCatalog
from app.scene.session import Session
from app.scene.streams import StreamReaper, release_streams
from app.settings import get_settings

LINK_COOKIE = "mpcu_scene"
"""The cookie that carries a scene link's ``env`` and ``model`` from the page load to its websocket."""
LINK_COOKIE_SECONDS = 60
"""How long that cookie lives: long enough for the page to connect, short enough not to steer a later visit."""
MAX_LINK_CHARS = 600
"""A longer link query or cookie is ignored unread."""
LIFECYCLE_WORKERS = 2
"""Threads that open and close sessions (a close exports the session's recording): a fixed number, however
many browsers come and go at once, where viser's own pool would grow a thread per simultaneous client."""


class SceneServer:
    """Serves the interactive 3-D scene (viser's client ships in its wheel: no CDN, works offline).

    It owns what outlives a session: the viser server, the threads that open and close sessions, and the
    :class:`StreamReaper` that frees each session's rerun streams; :meth:`stop` closes them all.
    """

    def __init__(self, catalog: ModelCatalog, *, host: str = "127.0.0.1", port: int = 8080,
                 live_url: str | None = None, sessions_dir: Path | None = None, sessions_keep: int | None = None,
                 sessions_max_bytes: int | None = None) -> None:
        """Args:
            catalog: the models the GUI offers.
            host: bind address.
            port: the port to bind; when it is taken viser tries the next ones (see :attr:`port`); 0 picks a free one.
            live_url: the lab's rerun gRPC proxy; each session's plans stream there.
            sessions_dir: where each session's ``.rrd`` is saved when its client disconnects.
            sessions_keep: recordings kept there, the oldest deleted first (default: the ``scene_sessions_keep``
                setting, ``MPCU_SCENE_SESSIONS_KEEP``; 0 saves none).
            sessions_max_bytes: their total size at most (default: ``MPCU_SCENE_SESSIONS_MAX_BYTES``).
        """
        self.catalog = catalog
        self.host, self.requested_port = host, port
        self.live_url = live_url
        self.sessions_dir = sessions_dir
        self.archive: SessionArchive | None = None
        if sessions_dir is not None:
            settings = get_settings()
            self.archive = SessionArchive(
                sessions_dir, keep=settings.scene_sessions_keep if sessions_keep is None else sessions_keep,
                max_bytes=settings.scene_sessions_max_bytes if sessions_max_bytes is None else sessions_max_bytes)
        self.sessions: dict[int, Session] = {}
        self._lock = threading.Lock()
        self._gone: set[int] = set()
        self._server: viser.ViserServer | None = None
        self._lifecycle: concurrent.futures.ThreadPoolExecutor | None = None
        self._reaper: StreamReaper | None = None

    @property
    def port(self) -> int:
        """The bound port (after :meth:`start`)."""
        return self._server.get_port() if self._server is not None else self.requested_port

    def start(self) -> SceneServer:
        # A plan is ~100 small tensor ops: one thread each beats a shared pool (and keeps the API responsive).
        torch.set_num_threads(1)
        self._reaper = StreamReaper(after=release_free_memory)
        self._lifecycle = concurrent.futures.ThreadPoolExecutor(max_workers=LIFECYCLE_WORKERS,
                                                                thread_name_prefix="scene-lifecycle")
        server = viser.ViserServer(host=self.host, port=self.requested_port, label="MPCu Lab", verbose=False)
        server.gui.configure_theme(titlebar_content=None, dark_mode=False)
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)
        self._server = server
        # What exists now (modules, models, the app) lives as long as the process: out of the collector's way,
        # so the collection after each closed session costs ~1 ms instead of ~55 ms of the GIL.
        gc.freeze()
        return self

    # Async on purpose: viser awaits these on its event loop, in order; the work goes to the fixed lifecycle pool.
    async def _on_connect(self, client: viser.ClientHandle) -> None:
        link = self._link_of(client)  # now, while viser holds the connection
        self._submit(functools.partial(self._connect, link=link), client)

    def _link_of(self, client: viser.ClientHandle) -> dict[str, str]:
        """The scene and model the client's websocket handshake asks for (:func:`link_params`).

        Viser keeps the handshake on its private websocket server (viser 1.1: ``_live_connections``); a viser
        without it gives no link, and the session opens on the defaults.
        """
        try:
            request = self._server._websock_server._live_connections[client.client_id].request  # type: ignore[union-attr]
        except (AttributeError, KeyError):
            return {}
        if request is None:
            return {}
        return link_params(request.path, request.headers.get("Cookie"))

    async def _on_disconnect(self, client: viser.ClientHandle) -> None:
        self._submit(self._disconnect, client)

    def _submit(self, work: Callable[[viser.ClientHandle], None], client: viser.ClientHandle) -> None:
        lifecycle = self._lifecycle
        if lifecycle is None:
            return
        with contextlib.suppress(RuntimeError):  # stopping: the pool takes no more work
            lifecycle.submit(work, client).add_done_callback(_report)

    def _connect(self, client: viser.ClientHandle, *, link: dict[str, str] | None = None) -> None:
        with self._lock:
            # Two lifecycle threads: a client can be gone before its session exists.
            if client.client_id in self._gone:
                self._gone.discard(client.client_id)
                return
        link = link or {}
        session = Session(client, catalog=self.catalog, live_url=self.live_url, archive=self.archive,
                          on_retired=self._reaper.retired if self._reaper is not None else release_streams,
                          env=link.get("env"), model=link.get("model"))
        with self._lock:
            gone = client.client_id in self._gone
            if gone:
                self._gone.discard(client.client_id)
            else:
                self.sessions[client.client_id] = session
        if gone:
            session.close()

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            session = self.sessions.pop(client.client_id, None)
            if session is None:
                self._gone.add(client.client_id)
        if session is not None:
            session.close()
            # Its memory is freed on the reaper's thread a moment later (release_free_memory): viser drops its
            # own references to the client only after this disconnect callback returns.
            if self._reaper is not None:
                self._reaper.retired()

    def stop(self) -> None:
        lifecycle, self._lifecycle = self._lifecycle, None
        if lifecycle is not None:  # no session opens or closes from here on
            lifecycle.shutdown(wait=True)
        with self._lock:
            sessions, self.sessions = list(self.sessions.values()), {}
            self._gone.clear()
        for session in sessions:
            with contextlib.suppress(Exception):
                session.close()
        if self._server is not None:
            self._server.stop()
            self._server = None
        if self._reaper is not None:
            self._reaper.close()
            self._reaper = None

    def __enter__(self) -> SceneServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def link_params(path: str | None, cookie: str | None) -> dict[str, str]:
    """``env`` and ``model`` a websocket handshake asks for: from its path's query, else from the
    :data:`LINK_COOKIE` in its ``Cookie`` header (values unchecked: the session checks them against the scenes
    and the catalog)."""
    query = (path or "").partition("?")[2]
    if not _link_fields(query) and cookie and len(cookie) <= 8 * MAX_LINK_CHARS:
        jar = http.cookies.SimpleCookie()
        with contextlib.suppress(http.cookies.CookieError):
            jar.load(cookie)
        morsel = jar.get(LINK_COOKIE)
        query = urllib.parse.unquote(morsel.value) if morsel is not None else ""
    return _link_fields(query)


def _link_fields(query: str) -> dict[str, str]:
    if not query or len(query) > MAX_LINK_CHARS:
        return {}
    fields = urllib.parse.parse_qs(query, keep_blank_values=False)
    return {k: fields[k][0] for k in ("env", "model") if fields.get(k)}


def link_cookie(target: str) -> str | None:
    """The ``Set-Cookie`` value for a scene page served from ``target`` (path and query, as the gateway reads it):
    the link's ``env`` and ``model`` for the websocket that follows (:func:`link_params`), or ``None`` when the
    link names neither. Scoped to the scene's host, ``Path=/``, ``SameSite=Strict``, :data:`LINK_COOKIE_SECONDS`."""
    fields = _link_fields(target.partition("?")[2])
    if not fields:
        return None
    value = urllib.parse.quote(urllib.parse.urlencode(fields), safe="")
    return f"{LINK_COOKIE}={value}; Path=/; Max-Age={LINK_COOKIE_SECONDS}; SameSite=Strict; HttpOnly"


def release_free_memory() -> None:
    """Hand the C heap's free pages back to the system (glibc's ``malloc_trim``; elsewhere nothing happens).

    A burst of sessions (their rollouts, tensors and recordings) grows glibc's per-thread arenas, and freed
    memory there stays resident until trimmed. Measured: 10 to 20 MB less RSS after ten sessions at once; what
    stays is allocator high-water (rerun's mimalloc, arrow's jemalloc) and code pages, not a per-session leak.
    """
    # A closed session's objects hold reference cycles (viser handles and their callbacks): without a full
    # collection they wait for Python's rare generation-2 pass, and RSS climbs ~0.4 MB a session until it runs
    # (scripts/soak_scene.py). The lab's long-lived objects were frozen at start (gc.freeze), so this pass only
    # walks what was made since.
    gc.collect()
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


@functools.cache
def _malloc_trim() -> Callable[[int], int] | None:
    try:
        libc = ctypes.CDLL(None)
        trim: Callable[[int], int] = libc.malloc_trim
    except (OSError, AttributeError):  # not glibc
        return None
    return trim


def _report(future: concurrent.futures.Future[None]) -> None:
    exc = future.exception()
    if exc is not None:  # one session's failure to open or close must not go unnoticed, nor stop the others
        print(f"mpcu scene: {type(exc).__name__}: {exc}")
