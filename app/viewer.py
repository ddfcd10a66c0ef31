"""The rerun web viewer: the rerun CLI serving its gRPC proxy and web viewer, the lab's guarded front, and each
train job's own recording served beside the viewer (:func:`job_viewer_url`)."""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import hmac
import http.server
import importlib.util
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import IO
from urllib.parse import parse_qs, quote

import rerun as rr

from app.gateway import Gateway, GatewayError, RequestHead, Route, Upstream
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


class RecordingError(RuntimeError):
    """The rerun CLI is missing, a recording failed verification, or the live viewer failed to start."""


def rerun_cli() -> Path:
    """The ``rerun`` executable of the installed rerun-sdk.

    The native binary inside the ``rerun_cli`` package comes first: the ``rerun`` script next to
    ``sys.executable`` is a Python wrapper that runs that binary as a child, so stopping the wrapper by its
    PID would leave the real server running.

    Raises:
        RecordingError: neither is installed.
    """
    suffix = ".exe" if sys.platform.startswith("win") else ""
    candidates: list[Path] = []
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        candidates.append(Path(spec.origin).parent / f"rerun{suffix}")
    candidates.append(Path(sys.executable).parent / f"rerun{suffix}")
    for candidate in candidates:
        if candidate.is_file() and os.access(candidate, os.X_OK):
            return candidate
    tried = ", ".join(str(c) for c in candidates)
    raise RecordingError(f"the rerun CLI of rerun-sdk {rr.__version__} is missing (looked for {tried})")


def port_open(host: str, port: int, *, timeout_s: float = 0.25) -> bool:
    """Whether ``host:port`` accepts a TCP connection now."""
    with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=timeout_s):
        return True
    return False


class LiveViewer:
    """The rerun web viewer and its gRPC proxy, served by the rerun CLI on one address (127.0.0.1 by default).

    Training jobs stream to :attr:`grpc_url`; a browser opens :attr:`web_url`. The CLI runs with ``--serve-web``
    (no native window, no browser opened) and the bind address applies to both servers.
    """

    def __init__(
        self,
        *,
        grpc_port: int,
        web_port: int,
        host: str = "127.0.0.1",
        url_host: str | None = None,
        server_memory_limit: str = "512MiB",
        startup_timeout_s: float = 30.0,
        log_path: Path | None = None,
        die_with_parent: bool = False,
    ) -> None:
        """Describe the viewer; nothing starts until :meth:`start`.

        Args:
            grpc_port: port of the gRPC proxy that SDKs stream to and the web viewer reads from.
            web_port: port of the HTTP server of the web viewer.
            host: the one address both servers bind.
            url_host: the host name in :attr:`grpc_url` and :attr:`web_url` (default ``host``; give one when
                ``host`` binds every interface).
            server_memory_limit: how much log data the proxy buffers for late viewers (oldest dropped first).
            startup_timeout_s: how long :meth:`start` waits for both ports.
            log_path: where the CLI's output goes (appended); a temporary file when ``None``.
            die_with_parent: on Linux, ask the kernel to stop the CLI when the thread that started it ends
                (PR_SET_PDEATHSIG), so a server killed with SIGKILL leaves no viewer holding the ports. Only
                for a long-lived starting thread: a pool thread that exits would take the viewer with it.
        """
        self.grpc_port = grpc_port
        self.web_port = web_port
        self.host = host
        self.url_host = url_host or host
        self.server_memory_limit = server_memory_limit
        self.startup_timeout_s = startup_timeout_s
        self.log_path = log_path
        self.die_with_parent = die_with_parent
        self._process: subprocess.Popen[bytes] | None = None
        self._log: IO[bytes] | None = None
        self._log_file: Path | None = None
        self._log_is_temporary = False

    @property
    def grpc_url(self) -> str:
        """The proxy URL for :class:`TrainRecorder` (``live_url``) and ``rr.GrpcSink``."""
        return f"rerun+http://{self._url_host}:{self.grpc_port}/proxy"

    @property
    def web_url(self) -> str:
        """The web viewer page, told to open the live stream of :attr:`grpc_url`."""
        return f"http://{self._url_host}:{self.web_port}/?url={quote(self.grpc_url, safe='')}"

    @property
    def pid(self) -> int | None:
        """The CLI's process id while it runs."""
        return self._process.pid if self._process is not None else None

    @property
    def running(self) -> bool:
        """Whether the CLI process is alive."""
        return self._process is not None and self._process.poll() is None

    def command(self) -> list[str]:
        """The CLI command line :meth:`start` runs."""
        return [
            str(rerun_cli()),
            "--serve-web",
            "--bind", self.host,
            "--port", str(self.grpc_port),
            "--web-viewer-port", str(self.web_port),
            "--server-memory-limit", self.server_memory_limit,
            "--hide-welcome-screen",
        ]  # fmt: skip

    def start(self) -> LiveViewer:
        """Start the CLI and wait until both ports accept connections.

        Raises:
            RecordingError: a port is already taken, the CLI exited, or the ports did not open within
                ``startup_timeout_s``; the message carries the CLI's output.
        """
        if self._process is not None:
            raise RecordingError("this viewer was already started")
        for port in (self.grpc_port, self.web_port):
            if port_open(self.host, port):
                raise RecordingError(f"port {port} on {self.host} is already in use")
        if self.log_path is not None:
            self._log_file, self._log_is_temporary = Path(self.log_path), False
        else:
            handle, name = tempfile.mkstemp(prefix="rerun-viewer-", suffix=".log")
            os.close(handle)
            self._log_file, self._log_is_temporary = Path(name), True
        # O_APPEND: the CLI's writes always land at the end while this process reads the file separately.
        self._log = open(self._log_file, "ab")  # noqa: SIM115 - open for the life of the process
        self._process = subprocess.Popen(
            self.command(),
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=self._environment(),
            preexec_fn=_die_with_parent_hook() if self.die_with_parent and sys.platform == "linux" else None,
        )
        deadline = time.monotonic() + self.startup_timeout_s
        while True:
            if self._process.poll() is not None:
                output = self._output()
                code = self._process.returncode
                self._close_log()
                self._process = None
                raise RecordingError(f"the rerun viewer exited with status {code} before serving: {output}")
            if port_open(self.host, self.grpc_port) and port_open(self.host, self.web_port):
                return self
            if time.monotonic() > deadline:
                output = self._output()
                self.stop()
                raise RecordingError(
                    f"the rerun viewer did not open ports {self.grpc_port} and {self.web_port} on {self.host} "
                    f"within {self.startup_timeout_s:g} s: {output}"
                )
            time.sleep(0.05)

    def stop(self, *, timeout_s: float = 5.0) -> None:
        """Stop the CLI, by its own PID only: SIGTERM, then SIGKILL after ``timeout_s`` (idempotent)."""
        process, self._process = self._process, None
        if process is not None and process.poll() is None:
            process.terminate()
            try:
                process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        self._close_log()

    def output(self) -> str:
        """What the CLI has printed so far (its stdout and stderr)."""
        return self._output()

    def __enter__(self) -> LiveViewer:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    @property
    def _url_host(self) -> str:
        return f"[{self.url_host}]" if ":" in self.url_host else self.url_host

    def _environment(self) -> dict[str, str]:
        env = dict(os.environ)
        # rerun's usage analytics skip CI machines; this viewer must not reach the network either (the lab is
        # loopback-only), and this keeps the user's own analytics setting untouched.
        env.setdefault("CI", "1")
        return env

    def _output(self, limit: int = 4000) -> str:
        if self._log_file is None:
            return ""
        try:
            text = self._log_file.read_text(errors="replace").strip()
        except OSError:
            return ""
        return text[-limit:] if text else "(no output)"

    def _close_log(self) -> None:
        log, self._log = self._log, None
        if log is not None:
            log.close()
        if self._log_is_temporary and self._log_file is not None:
            self._log_file.unlink(missing_ok=True)
            self._log_file = None


def _die_with_parent_hook() -> Callable[[], None]:
    """A ``preexec_fn`` asking Linux to SIGTERM the child when the parent thread ends (PR_SET_PDEATHSIG).

    ``prctl`` is looked up here, before the fork, so the child only makes the one system call.
    """
    prctl = ctypes.CDLL(None, use_errno=True).prctl
    pr_set_pdeathsig = 1

    def hook() -> None:
        prctl(pr_set_pdeathsig, int(signal.SIGTERM))

    return hook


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


def viewer_route(*, web: Upstream, grpc: Upstream, files: Upstream | None = None) -> Route:
    """The public viewer port's route: page files to the web server, the proxy's read methods to the gRPC server,
    ``/recordings/...`` to the job recordings (``files``).

    gRPC-web calls are POSTs to ``/<package>.<Service>/<Method>`` with a ``application/grpc-web*`` body; only
    :data:`PROXY_READS` pass, so nobody outside the machine writes into the live stream.
    """

    def route(head: RequestHead) -> Upstream | Decision:
        if head.path.startswith(RECORDINGS_PATH):
            if files is None:
                return Decision(404, "no recordings are served here")
            return files if head.method in ("GET", "HEAD") else Decision(405, f"{head.method} is not served here")
        content_type = (head.header("content-type") or "").lower()
        if head.path.startswith(("/rerun.", "/grpc.")) or content_type.startswith("application/grpc"):
            if head.method == "POST" and head.path in PROXY_READS:
                return grpc
            return Decision(403, "the live stream is read-only from outside the lab's machine")
        if head.method in ("GET", "HEAD"):
            return web
        return Decision(405, f"{head.method} is not served here")

    return route


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class GuardedViewer:
    """The live viewer as the lab serves it: the rerun CLI on loopback, behind one public port that checks access.

    The CLI's web server and gRPC proxy listen on 127.0.0.1 only. One :class:`~app.gateway.Gateway` on the public
    port serves both, so the browser's gRPC-web calls are same-origin and carry the lab's cookie, and lets only the
    proxy's read methods through. Writers on this machine (train workers, the scene) stream to :attr:`grpc_url`.
    The same port serves each train job's finished recording (:class:`RecordingFiles`, under
    :class:`ViewerPolicy`), so :meth:`job_web_url` opens the viewer on that job's own ``.rrd``.
    """

    def __init__(self, policy: AccessPolicy, *, port: int, grpc_port: int, host: str = "127.0.0.1",
                 url_host: str | None = None, log_path: Path | None = None, die_with_parent: bool = False,
                 recordings_dir: Path | None = None) -> None:
        """Args:
            policy: the lab's access rules.
            port: the public port (web viewer, its read-only stream, the job recordings).
            grpc_port: the proxy's port on 127.0.0.1, for writers on this machine (0: a free one).
            host: the public bind address.
            url_host: the host name in :attr:`web_url` (default ``host``).
            log_path, die_with_parent: as for :class:`LiveViewer`.
            recordings_dir: the jobs folder whose recordings ``/recordings/<job id>.rrd`` serves (or later,
                :meth:`share_recordings`).
        """
        self.policy, self.port, self.host = ViewerPolicy(policy), port, host
        self.url_host = url_host or host
        self.live = LiveViewer(grpc_port=grpc_port, web_port=0, host="127.0.0.1", log_path=log_path,
                               die_with_parent=die_with_parent)
        self.files = RecordingFiles(policy, recordings_dir)
        self.gateway: Gateway | None = None

    @property
    def grpc_url(self) -> str:
        """The loopback proxy URL that writers on this machine stream to."""
        return self.live.grpc_url

    @property
    def web_url(self) -> str:
        """The public viewer page, told to read the live stream through the same port."""
        stream = f"rerun+http://{self._netloc}/proxy"
        return f"http://{self._netloc}/?url={quote(stream, safe='')}"

    def recording_url(self, job_id: str) -> str:
        """Where the public port serves job ``job_id``'s recording (same origin as the viewer), signed: the URL alone
        opens that file (:class:`ViewerPolicy`)."""
        name = quote(job_id, safe="")
        return f"http://{self._netloc}{RECORDINGS_PATH}{name}.rrd?{RECORDING_KEY}={self.policy.signature(job_id)}"

    def job_web_url(self, job_id: str) -> str:
        """The public viewer page, told to open job ``job_id``'s own recording."""
        return f"http://{self._netloc}/?url={quote(self.recording_url(job_id), safe='')}"

    def share_recordings(self, jobs_dir: Path) -> None:
        """Serve the recordings of ``jobs_dir`` (when no folder was given at construction)."""
        if self.files.folder is None:
            self.files.folder = jobs_dir

    @property
    def _netloc(self) -> str:
        host = f"[{self.url_host}]" if ":" in self.url_host else self.url_host
        return f"{host}:{self.port}"

    @property
    def running(self) -> bool:
        return self.live.running and self.gateway is not None and self.gateway.running

    def start(self) -> GuardedViewer:
        """Start the CLI on loopback, then the public gateway.

        Raises:
            RecordingError: the CLI did not start, or the public port is taken.
        """
        pick_grpc = self.live.grpc_port == 0
        for attempt in range(3):  # a picked free port can be taken before the CLI binds it: pick again
            self.live.web_port = free_loopback_port()
            if pick_grpc:
                self.live.grpc_port = free_loopback_port()
            try:
                self.live.start()
                break
            except RecordingError:
                if attempt == 2 or self.live.running:
                    raise
        self.files.start()
        route = viewer_route(web=Upstream("127.0.0.1", self.live.web_port),
                             grpc=Upstream("127.0.0.1", self.live.grpc_port),
                             files=Upstream("127.0.0.1", self.files.port))
        try:
            self.gateway = Gateway(self.policy, route, host=self.host, port=self.port, name="rerun viewer").start()
        except GatewayError as exc:
            self.files.stop()
            self.live.stop()
            raise RecordingError(str(exc)) from None
        return self

    def stop(self) -> None:
        """Stop the gateway, then the recordings and the CLI (idempotent)."""
        gateway, self.gateway = self.gateway, None
        if gateway is not None:
            gateway.stop()
        self.files.stop()
        self.live.stop()

    def __enter__(self) -> GuardedViewer:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


def job_viewer_url(viewer: GuardedViewer | None, *, job_id: str, active: bool, jobs_dir: Path) -> str | None:
    """The rerun viewer link of a train job (the API's ``links.rerun``).

    While the job is queued or running (``active``): the live stream, where its recording arrives as it trains.
    Once it is at rest: the viewer opened on that job's own ``.rrd`` (``jobs_dir/<id>/recording.rrd``, served by
    the viewer's port at a signed URL, :class:`ViewerPolicy`). ``None`` without a viewer, or for a job at rest that
    left no recording.
    """
    if viewer is None:
        return None
    if active:
        return viewer.web_url
    if not (jobs_dir / job_id / JOB_RECORDING).is_file():
        return None
    viewer.share_recordings(jobs_dir)
    return viewer.job_web_url(job_id)
