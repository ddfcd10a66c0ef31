"""How a scene's rows are drawn in rerun: shapes from the scene's MjModel, then trajectories of poses.

Shared by the training recording (:mod:`app.recording`) and the 3-D scene's recorder
(:mod:`app.scene.record`).
"""

from __future__ import annotations

import dataclasses
import threading
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
import numpy.typing as npt
import rerun as rr

from app.palette import geom_rgba
from mpcu.state import JOINT_Q, POS, RPY, quat_to_matrix, rpy_to_quat

if TYPE_CHECKING:
    from mpcu.envs import Env

FloatArray = npt.NDArray[np.floating[Any]]

TIME_TIMELINE = "time"
"""Duration timeline of the scenario trajectories, in seconds of simulated time."""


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
    colours = geom_rgba(model)
    for g in range(model.ngeom):
        if int(model.geom_bodyid[g]) != body:
            continue
        rgba = colours[g]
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
