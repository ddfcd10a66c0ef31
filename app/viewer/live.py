"""The rerun CLI serving its gRPC proxy and web viewer on one address, stopped by its own PID."""

from __future__ import annotations

import contextlib
import ctypes
import importlib.util
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import IO
from urllib.parse import quote, urlsplit

import rerun as rr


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

def accepts_connections(url: str) -> bool:
    """Whether the host and port of ``url`` (a live viewer's gRPC URL) accept a TCP connection now (true when the URL
    names no port): a recording streams there only if so, and otherwise to its file alone."""
    parts = urlsplit(url)
    if parts.hostname is None or parts.port is None:
        return True
    return port_open(parts.hostname, parts.port, timeout_s=0.5)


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

def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])
