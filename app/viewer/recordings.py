"""Each job's own recording beside the viewer: where it is served, the signed URL that opens it without the lab's
cookie (:class:`ViewerPolicy`), and the loopback server that answers it (:class:`RecordingFiles`)."""

from __future__ import annotations

import hashlib
import hmac
import http.server
import os
import re
import shutil
import threading
from pathlib import Path
from urllib.parse import parse_qs

from app.security import AccessPolicy, Decision, Headers

PROXY_READS = frozenset({
    "/rerun.sdk_comms.v1alpha1.MessageProxyService/ReadMessages",
    "/rerun.sdk_comms.v1alpha1.MessageProxyService/ReadTables",
})
"""The gRPC methods of rerun 0.41's message proxy that only read (``WriteMessages`` and ``WriteTable`` write)."""
JOB_RECORDING = "recording.rrd"
"""A train job's recording, in its folder (``jobs/<id>/recording.rrd``)."""
RECORDINGS_PATH = "/recordings/"
"""Where the viewer's port serves job recordings: ``/recordings/<job id>.rrd``."""
_RECORDING_TARGET = re.compile(r"^/recordings/([A-Za-z0-9][A-Za-z0-9_-]{0,63})\.rrd$")
RECORDING_KEY = "key"
"""The query parameter of a recording's URL that carries its signature (:class:`ViewerPolicy`)."""

class ViewerPolicy(AccessPolicy):
    """The lab's access rules for the viewer's port, plus one: a job recording's signed URL is its own credential.

    Rerun's web viewer fetches an ``.rrd`` with ``credentials: "omit"``, so the lab's cookie never reaches the
    recording it is told to open. Each job's link therefore names its file with ``?key=``: an HMAC of the job id
    under a key derived from the lab's token (stable across restarts). It opens that one file, read-only (``GET``,
    ``HEAD``), and only under a ``Host`` the lab answers to; every other request needs the cookie or the token as
    before. The key is handed out only in the API's job links, which need the token themselves.
    """

    def __init__(self, lab: AccessPolicy) -> None:
        super().__init__(lab.token, lab.allowed_hosts, trusted_origins=lab.trusted_origins)
        secret = f"mpcu-recording\0{lab.token}" if lab.token else os.urandom(32).hex()
        self._key = hashlib.sha256(secret.encode("utf-8", "surrogateescape")).digest()

    def signature(self, job_id: str) -> str:
        """The ``key`` that opens job ``job_id``'s recording."""
        return hmac.new(self._key, job_id.encode(), hashlib.sha256).hexdigest()[:32]

    def signed(self, target: str) -> bool:
        """Whether ``target`` is a recording's path with that recording's valid ``key``."""
        path, _, query = target.partition("?")
        match = _RECORDING_TARGET.match(path)
        keys = parse_qs(query).get(RECORDING_KEY, [])
        return match is not None and len(keys) == 1 and hmac.compare_digest(keys[0], self.signature(match[1]))

    def check(self, method: str, target: str, headers: Headers, *, upgrade: bool = False, open_path: bool = False,
              any_host: bool = False) -> Decision:
        signed = not upgrade and method.upper() in ("GET", "HEAD") and self.signed(target)
        return super().check(method, target, headers, upgrade=upgrade, open_path=open_path or signed,
                             any_host=any_host)

class RecordingFiles:
    """Job recordings over HTTP on 127.0.0.1: ``GET /recordings/<id>.rrd`` answers ``<folder>/<id>/recording.rrd``.

    It sits behind the viewer's gateway, which has checked the request's access, so the web viewer loads a job's
    file from its own origin with the lab's cookie (``?url=`` of a same-origin ``.rrd``: no CORS). Read-only, one
    fixed file name per job folder, and only for a ``Host`` the lab answers to (no DNS-rebinding page reads it on
    loopback); nothing is served until :attr:`folder` is set.
    """

    def __init__(self, policy: AccessPolicy, folder: Path | None = None) -> None:
        self.policy = policy
        self.folder = folder
        """The jobs folder (``None``: every request is a 404)."""
        self._server: http.server.ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        """The loopback port (after :meth:`start`)."""
        return int(self._server.server_address[1]) if self._server is not None else 0

    def path_of(self, target: str) -> Path | None:
        """The file a request target names, or ``None`` (not a recording's path, no folder, no such file)."""
        match = _RECORDING_TARGET.match(target.partition("?")[0])
        if match is None or self.folder is None:
            return None
        path = self.folder / match[1] / JOB_RECORDING
        return path if path.is_file() else None

    def start(self) -> RecordingFiles:
        files = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                self._answer(body=True)

            def do_HEAD(self) -> None:
                self._answer(body=False)

            def _answer(self, *, body: bool) -> None:
                if not files.policy.host_allowed(self.headers.get("Host")):
                    self.send_error(403, "this lab does not answer to that Host")
                    return
                path = files.path_of(self.path)
                if path is None:
                    self.send_error(404, "no such recording")
                    return
                with path.open("rb") as source:
                    size = os.fstat(source.fileno()).st_size
                    self.send_response(200)
                    self.send_header("Content-Type", "application/octet-stream")
                    self.send_header("Content-Length", str(size))
                    self.send_header("Cache-Control", "no-store")  # a resumed job writes its file again
                    self.end_headers()
                    if body:
                        shutil.copyfileobj(source, self.wfile, 64 * 1024)

            def log_message(self, format: str, *args: object) -> None:
                pass

        self._server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._server.daemon_threads = True
        self._thread = threading.Thread(target=self._server.serve_forever, name="rerun-recordings", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Close the port (idempotent)."""
        server, self._server = self._server, None
        if server is not None:
            server.shutdown()
            server.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
