"""The live viewer as the lab serves it: the rerun CLI on loopback behind one public port that checks access and
lets only the proxy's read methods through, and each train job's viewer link (:func:`job_viewer_url`)."""

from __future__ import annotations

from pathlib import Path
from types import TracebackType
from urllib.parse import quote

from app.gateway import Gateway, GatewayError, Route, Upstream
from app.http_heads import RequestHead
from app.security import AccessPolicy, Decision
from app.viewer.live import LiveViewer, RecordingError, free_loopback_port
from app.viewer.recordings import (
    JOB_RECORDING,
    PROXY_READS,
    RECORDING_KEY,
    RECORDINGS_PATH,
    RecordingFiles,
    ViewerPolicy,
)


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
