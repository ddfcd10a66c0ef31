"""Rerun recordings of training jobs (``.rrd`` file plus an optional live stream) and the local live viewer."""

from __future__ import annotations

import contextlib
import logging
import re
import subprocess
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

import numpy as np
import numpy.typing as npt
import rerun as rr
import rerun.blueprint as rrb

from app.trajectories import scene_shapes, send_trajectory
from app.viewer import RecordingError, port_open, rerun_cli
from mpcu.state import rpy_to_quat

if TYPE_CHECKING:
    from mpcu.envs import Env

__all__ = [
    "RecordingError",
    "TrainRecorder",
    "metric_entity_path",
    "rpy_to_quaternion",
    "verify_rrd",
]

FloatArray = npt.NDArray[np.floating[Any]]

STEP_TIMELINE = "step"
"""Sequence timeline of the training metrics (optimiser steps)."""

_ENTITY_PART = re.compile(r"[^A-Za-z0-9_.\-]+")
_log = logging.getLogger(__name__)


def metric_entity_path(key: str) -> str:
    """Entity path of one progress metric.

    ``*_loss`` goes under ``loss/`` (``heldout_dynamics_loss`` -> ``loss/heldout_dynamics``), ``*_pose_error``
    under ``pose_error/``, ``lr`` stays ``lr`` and any other key lands under ``metrics/`` so it is still recorded.
    """
    name = _ENTITY_PART.sub("_", key).strip("_") or "unnamed"
    for suffix, group in (("_loss", "loss"), ("_pose_error", "pose_error")):
        if name.endswith(suffix) and len(name) > len(suffix):
            return f"{group}/{name.removesuffix(suffix)}"
    return "lr" if name == "lr" else f"metrics/{name}"


def rpy_to_quaternion(rpy: FloatArray) -> FloatArray:
    """Quaternions ``(x, y, z, w)`` (rerun's order) ``[..., 4]`` from roll, pitch, yaw ``[..., 3]``.

    The rotation is ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, the layout of ``mpcu/state.py``.
    """
    return np.roll(rpy_to_quat(rpy), -1, axis=-1)


def _blueprint(n_scenarios: int, *, joints: bool = False) -> rrb.Blueprint:
    """Default layout: metric plots on the left, one 3-D view per scenario (with a plot of its joint angles when
    the scene has joint rows) and the evaluation text on the right."""
    if n_scenarios > 0:
        def tab(k: int) -> rrb.Container | rrb.Spatial3DView:
            view = rrb.Spatial3DView(origin=f"scenarios/{k}", name=f"scenario {k}")
            if not joints:
                return view
            return rrb.Vertical(view, rrb.TimeSeriesView(origin=f"scenarios/{k}/joints", name="joint angles (rad)"),
                                row_shares=[3, 1], name=f"scenario {k}")

        scenes: rrb.Container | rrb.Spatial3DView = rrb.Tabs(*(tab(k) for k in range(n_scenarios)))
    else:
        scenes = rrb.Spatial3DView(origin="scenarios", name="scenarios")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin="loss", name="losses"),
                rrb.TimeSeriesView(origin="pose_error", name="pose error"),
                rrb.TimeSeriesView(origin="/", contents=["+ /lr", "+ /metrics/**"], name="learning rate"),
            ),
            rrb.Vertical(scenes, rrb.TextDocumentView(origin="evaluation", name="evaluation"), row_shares=[3, 1]),
        ),
        # Open on the `step` timeline, where the loss curves live; the time panel stays visible so
        # the `time` timeline (the 3-D trajectories) is one click away.
        rrb.TimePanel(timeline="step", state="expanded"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


class TrainRecorder:
    """One training job's rerun recording: written to an ``.rrd`` file and, optionally, streamed live.

    Metric reports are buffered and sent as columns (``rr.send_columns``), one chunk per metric per flush,
    at most ``flush_interval_s`` after the previous flush when reports keep arriving, and on :meth:`close`.
    The recorder owns an explicit :class:`rerun.RecordingStream`; it never touches rerun's global recording.
    """

    def __init__(
        self,
        path: Path,
        *,
        application_id: str = "mpcu-lab",
        recording_id: str,
        live_url: str | None = None,
        flush_interval_s: float = 2.0,
        close_timeout_s: float = 2.0,
    ) -> None:
        """Open the recording.

        Args:
            path: the ``.rrd`` file to write (overwritten; its folder must exist).
            application_id: rerun's application id, shared by every job of the lab.
            recording_id: this recording's id (the job id); a resumed job's attempts share it (the lab
                re-logs the resumed history into the new attempt's file).
            live_url: a rerun gRPC proxy URL (``rerun+http://127.0.0.1:9876/proxy``) to stream to as well. An
                unreachable server is not an error: a server that refuses connections now is skipped (see
                :attr:`live`), and one that goes away later costs :meth:`close` at most about ``close_timeout_s`` + 5 s
                (rerun's gRPC client waits that long for a last connection attempt); the file is written regardless.
            flush_interval_s: the longest wall time buffered metric reports wait while reports keep arriving.
            close_timeout_s: how long :meth:`close` waits for the live stream to drain.

        Raises:
            ValueError: ``live_url`` is not a ``rerun://``, ``rerun+http://`` or ``rerun+https://`` URL
                ending in ``/proxy``.
        """
        if live_url is not None:
            parts = urlsplit(live_url)
            if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or parts.path.rstrip("/") != "/proxy":
                raise ValueError(f"live_url must look like rerun+http://HOST:PORT/proxy, got {live_url!r}")
        self.path = Path(path)
        self.live_url = live_url
        self.flush_interval_s = flush_interval_s
        self.close_timeout_s = close_timeout_s
        self._lock = threading.Lock()
        self._closed = False
        self._steps: dict[str, list[int]] = {}
        self._values: dict[str, list[float]] = {}
        self._named: set[str] = set()
        self._last_step = 0
        self._last_flush = time.monotonic()
        self._stream = rr.RecordingStream(application_id, recording_id=recording_id)
        sinks: list[rr.FileSink | rr.GrpcSink] = [rr.FileSink(self.path)]
        self._live = live_url is not None and _accepts_connections(live_url)
        if live_url is not None and not self._live:
            _log.warning("rerun live server %s is unreachable; recording to %s only", live_url, self.path)
        if self._live and live_url is not None:
            sinks.append(rr.GrpcSink(live_url))
        self._stream.set_sinks(*sinks, default_blueprint=_blueprint(0))

    @property
    def live(self) -> bool:
        """Whether the recording also streams to ``live_url`` (false when the server was unreachable at start)."""
        return self._live

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._closed

    def log_metrics(self, step: int, metrics: Mapping[str, float]) -> None:
        """Buffer one progress report; flush the buffer if the last flush is ``flush_interval_s`` old.

        Args:
            step: the optimiser step of the report (timeline ``step``).
            metrics: figures by name (``dynamics_loss``, ``heldout_curiosity_loss``, ``lr``, ...); see
                :func:`metric_entity_path` for where each lands.
        """
        with self._lock:
            self._check_open()
            self._last_step = int(step)
            for key, value in metrics.items():
                path = metric_entity_path(key)
                self._steps.setdefault(path, []).append(int(step))
                self._values.setdefault(path, []).append(float(value))
                if path not in self._named:
                    self._named.add(path)
                    self._stream.log(path, rr.SeriesLines(names=key), static=True)
            due = time.monotonic() - self._last_flush >= self.flush_interval_s
        if due:
            self.flush()

    def flush(self) -> None:
        """Send every buffered metric report, one column chunk per metric (a no-op once closed)."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def log_evaluation(self, summary: Mapping[str, float | int | str], *, step: int | None = None) -> None:
        """Record an evaluation summary.

        Numbers become scalars ``evaluation/<key>`` at ``step`` (default: the last metric report's step); the whole
        summary, strings included, also becomes the markdown table ``evaluation/summary``.
        """
        rows = ["| metric | value |", "|---|---|"]
        with self._lock:
            self._check_open()
            at = self._last_step if step is None else int(step)
            for key, value in summary.items():
                shown = f"{value:.6g}" if isinstance(value, float) else str(value)
                rows.append(f"| {key} | {shown} |")
                if isinstance(value, int | float):
                    name = _ENTITY_PART.sub("_", key).strip("_") or "unnamed"
                    self._stream.send_columns(
                        f"evaluation/{name}",
                        indexes=[rr.TimeColumn(STEP_TIMELINE, sequence=[at])],
                        columns=rr.Scalars.columns(scalars=[float(value)]),
                    )
            self._stream.log(
                "evaluation/summary", rr.TextDocument("\n".join(rows), media_type=rr.MediaType.MARKDOWN), static=True
            )

    def log_trajectories(self, states: FloatArray, env: Env) -> None:
        """Record scenario trajectories of scene ``env`` in 3-D over the ``time`` timeline (simulated seconds).

        Per scenario ``k`` under ``scenarios/{k}`` as :func:`send_trajectory` draws them: every body row
        from the scene's MjModel geoms, the arm's links posed from its joint rows, the joint angles as
        plots, each body's path and the world's static geoms (the floor).

        Args:
            states: object states ``[K, T+1, N, 13]`` (layout of ``mpcu/state.py``; ``N`` the scene's rows).
            env: the scene the states are of.

        Raises:
            ValueError: the shapes disagree with each other or with the scene.
        """
        arr = np.asarray(states, dtype=np.float64)
        if arr.ndim != 4 or arr.shape[-1] != 13:
            raise ValueError(f"states must be [K, T+1, N, 13], got shape {arr.shape}")
        shapes = scene_shapes(env)
        with self._lock:
            self._check_open()
            for k in range(arr.shape[0]):
                send_trajectory(self._stream, f"scenarios/{k}", arr[k], shapes=shapes, control_dt=env.control_dt)
            self._stream.send_blueprint(_blueprint(arr.shape[0], joints=bool(shapes.joints)))

    def close(self) -> None:
        """Flush the buffer and close the sinks, leaving a complete ``.rrd`` (idempotent).

        A dead live server raises nothing here; the file is finished either way.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._flush_locked()
            finally:
                if self._live:
                    # A live server that went away makes this flush time out (it raises); the file is unaffected.
                    with contextlib.suppress(Exception):
                        self._stream.flush(timeout_sec=self.close_timeout_s)
                # Drops the sinks: the file sink writes its footer and closes the file before this returns.
                self._stream.disconnect()

    def __enter__(self) -> TrainRecorder:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"the recording {self.path} is closed")

    def _flush_locked(self) -> None:
        for path, steps in self._steps.items():
            if steps:
                self._stream.send_columns(
                    path,
                    indexes=[rr.TimeColumn(STEP_TIMELINE, sequence=steps)],
                    columns=rr.Scalars.columns(scalars=self._values[path]),
                )
        self._steps = {}
        self._values = {}
        self._last_flush = time.monotonic()


def verify_rrd(path: Path, *, timeout_s: float = 120.0) -> None:
    """Check that the installed rerun loads ``path`` completely (``rerun rrd verify``, footers included).

    Raises:
        RecordingError: the file is missing or fails verification; the message carries the CLI's output.
    """
    if not Path(path).is_file():
        raise RecordingError(f"no recording at {path}")
    done = subprocess.run(
        [str(rerun_cli()), "rrd", "verify", str(path)],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        stdin=subprocess.DEVNULL,
        check=False,
    )
    if done.returncode != 0:
        output = (done.stdout + done.stderr).strip()
        raise RecordingError(f"rerun rrd verify {path} failed (exit {done.returncode}): {output}")


def _accepts_connections(url: str) -> bool:
    """Whether the host and port of ``url`` accept a TCP connection now (true when the URL names no port)."""
    parts = urlsplit(url)
    if parts.hostname is None or parts.port is None:
        return True
    return port_open(parts.hostname, parts.port, timeout_s=0.5)
