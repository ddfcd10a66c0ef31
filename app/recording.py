"""Rerun recordings of training jobs (``.rrd`` file plus an optional live stream) and the local live viewer."""

from __future__ import annotations

import contextlib
import dataclasses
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

import mujoco
import numpy as np
import numpy.typing as npt
import rerun as rr
import rerun.blueprint as rrb

from app.viewer import RecordingError, port_open, rerun_cli
from mpcu.state import JOINT_Q, POS, RPY, quat_to_matrix, rpy_to_quat

if TYPE_CHECKING:
    from mpcu.envs import Env

__all__ = [
    "GeomShape",
    "RecordingError",
    "SceneShapes",
    "TrainRecorder",
    "metric_entity_path",
    "rpy_to_quaternion",
    "scene_shapes",
    "send_trajectory",
    "verify_rrd",
]

FloatArray = npt.NDArray[np.floating[Any]]

STEP_TIMELINE = "step"
"""Sequence timeline of the training metrics (optimiser steps)."""
TIME_TIMELINE = "time"
"""Duration timeline of the scenario trajectories, in seconds of simulated time."""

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


@dataclasses.dataclass(frozen=True, kw_only=True)
class GeomShape:
    """One MuJoCo geom as a recording draws it, in its body's frame."""

    name: str
    kind: str
    """``sphere``, ``ellipsoid``, ``box``, ``capsule``, ``cylinder``, ``plane`` (any other is drawn as a point)."""
    size: tuple[float, float, float]
    """MuJoCo's ``geom_size``: radius; half sizes; radius and half length along local z."""
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    """``(w, x, y, z)`` in the body's frame."""
    rgba: tuple[int, int, int, int]


@dataclasses.dataclass(frozen=True, kw_only=True)
class SceneShapes:
    """What a recording draws of a scene, asked of its rows and its MjModel once (:func:`scene_shapes`)."""

    row_names: tuple[str, ...]
    """``[N]`` each state row's name (the entity it is drawn under)."""
    bodies: tuple[tuple[int, tuple[GeomShape, ...]], ...]
    """``(row, geoms)`` of every body row, posed by its state (position and roll-pitch-yaw)."""
    joints: tuple[tuple[int, int], ...]
    """``(row, qpos address)`` of every joint row."""
    links: tuple[tuple[str, tuple[GeomShape, ...]], ...]
    """``(body, geoms)`` of the bodies no row poses (an arm's links), posed from the joint rows by kinematics."""
    world: tuple[GeomShape, ...]
    """The world body's geoms (floor, table, a fixed base), static."""
    size: float
    """The largest body row's size, metres (how far the floor reaches past what moves)."""
    model: mujoco.MjModel


_GEOM_KINDS = {int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere", int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): "ellipsoid",
               int(mujoco.mjtGeom.mjGEOM_BOX): "box", int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
               int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder", int(mujoco.mjtGeom.mjGEOM_PLANE): "plane"}


def _geoms(model: mujoco.MjModel, body: int) -> tuple[GeomShape, ...]:
    out = []
    for g in range(model.ngeom):
        if int(model.geom_bodyid[g]) != body:
            continue
        rgba = np.clip(np.round(np.asarray(model.geom_rgba[g], dtype=float) * 255), 0, 255).astype(int)
        out.append(GeomShape(
            name=mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}",
            kind=_GEOM_KINDS.get(int(model.geom_type[g]), "other"),
            size=tuple(float(v) for v in model.geom_size[g]),  # type: ignore[arg-type]
            pos=tuple(float(v) for v in model.geom_pos[g]),  # type: ignore[arg-type]
            quat=tuple(float(v) for v in model.geom_quat[g]),  # type: ignore[arg-type]
            rgba=(int(rgba[0]), int(rgba[1]), int(rgba[2]), int(rgba[3]))))
    return tuple(out)


_SHAPES: dict[int, tuple[Env, SceneShapes]] = {}
_SHAPES_LOCK = threading.Lock()


def scene_shapes(env: Env) -> SceneShapes:
    """The scene's drawing (built once per scene object): body rows with their geoms, joint rows and the links
    they pose, the world's geoms.

    Everything comes from ``env.rows`` (which row is a body, which a joint, and of which MuJoCo body) and
    ``env.model`` (each body's geoms and their sizes, the joints' qpos addresses).
    """
    with _SHAPES_LOCK:
        cached = _SHAPES.get(id(env))
        if cached is not None and cached[0] is env:
            return cached[1]
    shapes = _build_shapes(env)
    with _SHAPES_LOCK:
        _SHAPES[id(env)] = (env, shapes)
    return shapes


def _build_shapes(env: Env) -> SceneShapes:
    model = env.model
    body_id = {r.body: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, r.body) for r in env.rows}
    bodies = tuple((i, _geoms(model, body_id[r.body])) for i, r in enumerate(env.rows) if r.kind == "body")
    joints: list[tuple[int, int]] = []
    for i, r in enumerate(env.rows):
        if r.kind != "joint":
            continue
        b = body_id[r.body]
        # The row's joint: the one of that name, else the body's only joint.
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, r.name)
        if j < 0 or int(model.jnt_bodyid[j]) != b:
            if int(model.body_jntnum[b]) != 1:
                raise ValueError(f"joint row {r.name!r}: body {r.body!r} has {int(model.body_jntnum[b])} joints")
            j = int(model.body_jntadr[b])
        joints.append((i, int(model.jnt_qposadr[j])))
    posed = {body_id[r.body] for r in env.rows if r.kind == "body"}
    links = tuple((mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}", geoms)
                  for b in range(1, model.nbody) if b not in posed and (geoms := _geoms(model, b)))
    sizes = [r.size for r in env.rows if r.kind == "body"]
    return SceneShapes(row_names=tuple(r.name for r in env.rows), bodies=bodies, joints=tuple(joints),
                       links=links if joints else (), world=_geoms(model, 0), size=max(sizes, default=0.1),
                       model=model)


def _xyzw(wxyz: FloatArray) -> FloatArray:
    return np.roll(np.asarray(wxyz, dtype=float), -1, axis=-1)


def _shape(shape: GeomShape, alpha: int) -> Any:
    """A static rerun archetype of one geom in its body's frame (``None`` for a plane: see :func:`_log_world`)."""
    rgba = [(*shape.rgba[:3], round(shape.rgba[3] * alpha / 255))]
    pos, quat, (a, b, c) = np.asarray(shape.pos), _xyzw(np.asarray(shape.quat)), shape.size
    if shape.kind in ("sphere", "ellipsoid"):
        half = [a, a, a] if shape.kind == "sphere" else [a, b, c]
        return rr.Ellipsoids3D(centers=[pos], half_sizes=[half], quaternions=[quat], colors=rgba,
                               fill_mode=rr.components.FillMode.Solid)
    if shape.kind == "box":
        return rr.Boxes3D(centers=[pos], half_sizes=[[a, b, c]], quaternions=[quat], colors=rgba,
                          fill_mode=rr.components.FillMode.TransparentFillMajorWireframe)
    axis = quat_to_matrix(np.asarray(shape.quat, dtype=float))[:, 2]
    if shape.kind == "capsule":  # rerun's capsule starts at its translation and runs along +z
        return rr.Capsules3D(lengths=[2 * b], radii=[a], translations=[pos - b * axis], quaternions=[quat],
                             colors=rgba, fill_mode=rr.components.FillMode.Solid)
    if shape.kind == "cylinder":
        return rr.Cylinders3D(lengths=[2 * b], radii=[a], centers=[pos], quaternions=[quat], colors=rgba,
                              fill_mode=rr.components.FillMode.Solid)
    return rr.Points3D([pos], colors=rgba, radii=[max(a, 0.005)])


def _send_posed(stream: rr.RecordingStream, path: str, times: rr.TimeColumn, pos: FloatArray, wxyz: FloatArray,
                geoms: tuple[GeomShape, ...], alpha: int) -> None:
    """A body's pose over time at ``path`` and its geoms, static, under it."""
    stream.send_columns(path, indexes=[times],
                        columns=rr.Transform3D.columns(translation=pos, quaternion=_xyzw(wxyz)))
    for shape in geoms:
        if shape.kind != "plane":
            stream.log(f"{path}/{shape.name}", _shape(shape, alpha), static=True)


def _link_poses(shapes: SceneShapes, states: FloatArray) -> tuple[FloatArray, FloatArray]:
    """World positions ``[L, T+1, 3]`` and quaternions ``[L, T+1, 4]`` of the links, by MuJoCo's kinematics."""
    model = shapes.model
    data = mujoco.MjData(model)
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) for name, _ in shapes.links]
    n = states.shape[0]
    pos, quat = np.zeros((len(ids), n, 3)), np.zeros((len(ids), n, 4))
    for t in range(n):
        data.qpos[:] = model.qpos0
        for row, adr in shapes.joints:
            data.qpos[adr] = states[t, row, JOINT_Q]
        mujoco.mj_kinematics(model, data)
        pos[:, t] = data.xpos[ids]
        quat[:, t] = data.xquat[ids]
    return pos, quat


def send_trajectory(
    stream: rr.RecordingStream,
    root: str,
    states: FloatArray,
    *,
    shapes: SceneShapes,
    control_dt: float,
    world: bool = True,
    alpha: int = 255,
) -> None:
    """Send one trajectory under ``root`` over the ``time`` timeline.

    ``root/<row name>``: each body row's pose with its geoms (MuJoCo's shapes, sizes and colours) under it, and
    ``root/<row name>_path``; ``root/links/<body>``: an arm's links posed from its joint rows;
    ``root/joints/<row name>``: each joint's angle (rad); with ``world``, ``root/world/<geom>``: the world's
    geoms, a plane as a slab under everything the scenario visits.

    Args:
        states: object states ``[T+1, N, 13]`` (layout of ``mpcu/state.py``).
        shapes: the scene's drawing (:func:`scene_shapes`).
        alpha: opacity of every body's colour (a model's prediction is drawn translucent).

    Raises:
        ValueError: ``states`` has another number of rows than the scene.
    """
    if states.ndim != 3 or states.shape[1] != len(shapes.row_names):
        raise ValueError(f"states has {states.shape[1] if states.ndim == 3 else '?'} rows; the scene has "
                         f"{len(shapes.row_names)} rows ({', '.join(shapes.row_names)})")
    n_times = states.shape[0]
    times = rr.TimeColumn(TIME_TIMELINE, duration=np.arange(n_times, dtype=np.float64) * control_dt)
    moving = [states[:, i, POS] for i, _ in shapes.bodies]
    for (i, geoms), pos in zip(shapes.bodies, moving, strict=True):
        name = shapes.row_names[i]
        _send_posed(stream, f"{root}/{name}", times, pos, rpy_to_quat(states[:, i, RPY]), geoms, alpha)
        rgba = (*(geoms[0].rgba[:3] if geoms else (150, 150, 150)), alpha)
        stream.log(f"{root}/{name}_path", rr.LineStrips3D([pos], colors=[rgba], radii=[shapes.size / 20]),
                   static=True)
    if shapes.joints:
        for row, _ in shapes.joints:
            stream.send_columns(f"{root}/joints/{shapes.row_names[row]}", indexes=[times],
                                columns=rr.Scalars.columns(scalars=states[:, row, JOINT_Q]))
        link_pos, link_quat = _link_poses(shapes, states)
        for k, (body, geoms) in enumerate(shapes.links):
            _send_posed(stream, f"{root}/links/{body}", times, link_pos[k], link_quat[k], geoms, alpha)
        moving.extend(link_pos)
    if world:
        _log_world(stream, root, shapes, np.concatenate(moving) if moving else np.zeros((1, 3)))


def _log_world(stream: rr.RecordingStream, root: str, shapes: SceneShapes, positions: FloatArray) -> None:
    """The world's geoms: a plane becomes a thin slab under every position visited (``positions [P, 3]``)."""
    margin = 4 * shapes.size
    for shape in shapes.world:
        if shape.kind != "plane":
            stream.log(f"{root}/world/{shape.name}", _shape(shape, 255), static=True)
            continue
        low = positions[:, :2].min(axis=0) - margin
        high = positions[:, :2].max(axis=0) + margin
        thickness = 0.002
        centre = [(low[0] + high[0]) / 2, (low[1] + high[1]) / 2, shape.pos[2] - thickness / 2]
        half = [(high[0] - low[0]) / 2, (high[1] - low[1]) / 2, thickness / 2]
        stream.log(f"{root}/world/{shape.name}", rr.Boxes3D(centers=[centre], half_sizes=[half],
                                                           colors=[shape.rgba],
                                                           fill_mode=rr.components.FillMode.Solid), static=True)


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
