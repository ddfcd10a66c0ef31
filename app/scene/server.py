"""The lab's viser server: one per lab, one :class:`~app.scene.session.Session` per connected browser."""

from __future__ import annotations

import contextlib
import threading
from pathlib import Path

import torch
import viser

from app.scene.catalog import ModelCatalog
from app.scene.session import Session


class SceneServer:
    """Serves the interactive 3-D scene (viser's client ships in its wheel: no CDN, works offline)."""

    def __init__(self, catalog: ModelCatalog, *, host: str = "127.0.0.1", port: int = 8080,
                 live_url: str | None = None, sessions_dir: Path | None = None) -> None:
        """Args:
            catalog: the models the GUI offers.
            host: bind address.
            port: the port to bind; when it is taken viser tries the next ones (see :attr:`port`); 0 picks a free one.
            live_url: the lab's rerun gRPC proxy; each session's plans stream there.
            sessions_dir: where each session's ``.rrd`` is saved when its client disconnects.
        """
        self.catalog = catalog
        self.host, self.requested_port = host, port
        self.live_url = live_url
        self.sessions_dir = sessions_dir
        self.sessions: dict[int, Session] = {}
        self._lock = threading.Lock()
        self._gone: set[int] = set()
        self._server: viser.ViserServer | None = None

    @property
    def port(self) -> int:
        """The bound port (after :meth:`start`)."""
        return self._server.get_port() if self._server is not None else self.requested_port

    def start(self) -> SceneServer:
        # A plan is ~100 small tensor ops: one thread each beats a shared pool (and keeps the API responsive).
        torch.set_num_threads(1)
        server = viser.ViserServer(host=self.host, port=self.requested_port, label="MPCu Lab", verbose=False)
        server.gui.configure_theme(titlebar_content=None, dark_mode=False)
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)
        self._server = server
        return self

    def _connect(self, client: viser.ClientHandle) -> None:
        session = Session(client, catalog=self.catalog, live_url=self.live_url, sessions_dir=self.sessions_dir)
        with self._lock:
            # Viser runs both callbacks on its thread pool: a client can be gone before its session exists.
            gone = client.client_id in self._gone
            if not gone:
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

    def stop(self) -> None:
        with self._lock:
            sessions, self.sessions = list(self.sessions.values()), {}
        for session in sessions:
            with contextlib.suppress(Exception):
                session.close()
        if self._server is not None:
            self._server.stop()
            self._server = None

    def __enter__(self) -> SceneServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
