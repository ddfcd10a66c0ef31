"""The rerun web viewer: the rerun CLI serving its gRPC proxy and web viewer (:mod:`~app.viewer.live`), the lab's
guarded front (:mod:`~app.viewer.guarded`), and each train job's own recording served beside the viewer at a signed
URL (:mod:`~app.viewer.recordings`; :func:`job_viewer_url`)."""

from app.viewer.guarded import GuardedViewer, job_viewer_url, viewer_route
from app.viewer.live import LiveViewer, RecordingError, accepts_connections, free_loopback_port, port_open, rerun_cli
from app.viewer.recordings import (
    JOB_RECORDING,
    PROXY_READS,
    RECORDING_KEY,
    RECORDINGS_PATH,
    RecordingFiles,
    ViewerPolicy,
)

__all__ = ["JOB_RECORDING", "PROXY_READS", "RECORDINGS_PATH", "RECORDING_KEY", "GuardedViewer", "LiveViewer",
           "RecordingError", "RecordingFiles", "ViewerPolicy", "accepts_connections", "free_loopback_port",
           "job_viewer_url", "port_open", "rerun_cli", "viewer_route"]
