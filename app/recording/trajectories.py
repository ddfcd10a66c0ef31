"""How a scene's rows are drawn in rerun: shapes from the scene's MjModel, then trajectories of poses, in the
colours of :mod:`app.palette` (the viser scene's), and the legend of those colours.

Shared by the training recording (:mod:`app.recording.train`) and the 3-D scene's recorder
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

from app import palette
from app.palette import RGB, geom_rgba
from mpcu.state import JOINT_Q, POS, RPY, quat_to_matrix, rpy_to_quat

if TYPE_CHECKING:
    from mpcu.envs import Env

FloatArray = npt.NDArray[np.floating[Any]]

TIME_TIMELINE = "time"
"""Duration timeline of the scenario trajectories, in seconds of simulated time."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrajectoryStyle:
    """How one trajectory's bodies are coloured: their own colours, or one colour of the palette for a role."""

    tint: RGB | None = None
    """Every geom in this colour; ``None``: each geom's own (:func:`app.palette.geom_rgba`)."""
    alpha: int = 255
    """Opacity of every geom and path (0-255)."""
    path: RGB | None = None
    """The colour of each body's path; ``None``: the body's (or the tint)."""
    wireframe: bool = False
    """Draw the geoms as wireframes (the model's ghost)."""


OWN_STYLE = TrajectoryStyle()
"""Bodies in their own colours."""
POST_STYLE = TrajectoryStyle(path=palette.POST_PATH_RGB)
"""MuJoCo with MPCu's choice: bodies in their own colours, paths in the post-MPCu colour."""
PRE_STYLE = TrajectoryStyle(tint=palette.PRE_RGB, alpha=90)
"""MuJoCo with the starting action (pre-MPCu): grey, translucent."""
GHOST_STYLE = TrajectoryStyle(tint=palette.GHOST_RGB, alpha=140, wireframe=True)
"""The dynamics model's free-running prediction: a translucent magenta wireframe."""


def legend_markdown(entries: tuple[palette.LegendEntry, ...] = palette.LEGEND, *, title: str = "Colours") -> str:
    """The palette's legend as a markdown table (label, colour in hex, meaning), :data:`app.palette.LEGEND` order."""
    rows = [f"### {title}", "", "| | colour | meaning |", "|---|---|---|"]
    rows += [f"| **{e.label}** | `{palette.hex_colour(e.rgb)}` | {e.meaning} |" for e in entries]
    return "\n".join(rows)


def log_legend(stream: rr.RecordingStream, path: str = "legend",
               entries: tuple[palette.LegendEntry, ...] = palette.LEGEND) -> None:
    """Log :func:`legend_markdown` as a static markdown document at ``path`` (give it a ``TextDocumentView``)."""
    stream.log(path, rr.TextDocument(legend_markdown(entries), media_type=rr.MediaType.MARKDOWN), static=True)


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


def _shape(shape: GeomShape, style: TrajectoryStyle) -> Any:
    """A static rerun archetype of one geom in its body's frame (``None`` for a plane: see :func:`_log_world`)."""
    rgb = shape.rgba[:3] if style.tint is None else style.tint
    rgba = [(*rgb, round(shape.rgba[3] * style.alpha / 255))]
    modes = rr.components.FillMode
    solid = modes.MajorWireframe if style.wireframe else modes.Solid
    pos, quat, (a, b, c) = np.asarray(shape.pos), _xyzw(np.asarray(shape.quat)), shape.size
    if shape.kind in ("sphere", "ellipsoid"):
        half = [a, a, a] if shape.kind == "sphere" else [a, b, c]
        return rr.Ellipsoids3D(centers=[pos], half_sizes=[half], quaternions=[quat], colors=rgba, fill_mode=solid)
    if shape.kind == "box":
        return rr.Boxes3D(centers=[pos], half_sizes=[[a, b, c]], quaternions=[quat], colors=rgba,
                          fill_mode=modes.MajorWireframe if style.wireframe else modes.TransparentFillMajorWireframe)
    axis = quat_to_matrix(np.asarray(shape.quat, dtype=float))[:, 2]
    if shape.kind == "capsule":  # rerun's capsule starts at its translation and runs along +z
        return rr.Capsules3D(lengths=[2 * b], radii=[a], translations=[pos - b * axis], quaternions=[quat],
                             colors=rgba, fill_mode=solid)
    if shape.kind == "cylinder":
        return rr.Cylinders3D(lengths=[2 * b], radii=[a], centers=[pos], quaternions=[quat], colors=rgba,
                              fill_mode=solid)
    return rr.Points3D([pos], colors=rgba, radii=[max(a, 0.005)])


def _send_posed(stream: rr.RecordingStream, path: str, times: list[rr.TimeColumn], pos: FloatArray,
                wxyz: FloatArray, geoms: tuple[GeomShape, ...], style: TrajectoryStyle) -> None:
    """A body's pose over time at ``path`` and its geoms, static, under it."""
    stream.send_columns(path, indexes=times,
                        columns=rr.Transform3D.columns(translation=pos, quaternion=_xyzw(wxyz)))
    for shape in geoms:
        if shape.kind != "plane":
            stream.log(f"{path}/{shape.name}", _shape(shape, style), static=True)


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
    style: TrajectoryStyle | None = None,
    at: tuple[str, int] | None = None,
) -> None:
    """Send one trajectory under ``root`` over the ``time`` timeline.

    ``root/<row name>``: each body row's pose with its geoms (MuJoCo's shapes, sizes and colours) under it, and
    ``root/<row name>_path``; ``root/links/<body>``: an arm's links posed from its joint rows;
    ``root/joints/<row name>``: each joint's angle (rad); with ``world``, ``root/world/<geom>``: the world's
    geoms, a plane as a slab under everything the scenario visits.

    Args:
        states: object states ``[T+1, N, 13]`` (layout of ``mpcu/state.py``).
        shapes: the scene's drawing (:func:`scene_shapes`).
        alpha: opacity of every body's colour (a model's prediction is drawn translucent); ``style`` replaces it.
        style: the trajectory's colours (:data:`PRE_STYLE`, :data:`POST_STYLE`, :data:`GHOST_STYLE`); default:
            the bodies' own, at ``alpha``.
        at: ``(timeline, value)``: pose the bodies on that sequence timeline too, every frame at ``value``, so a
            view on it (a training recording's ``step``) shows where the trajectory ended, paths included.

    Raises:
        ValueError: ``states`` has another number of rows than the scene.
    """
    if states.ndim != 3 or states.shape[1] != len(shapes.row_names):
        raise ValueError(f"states has {states.shape[1] if states.ndim == 3 else '?'} rows; the scene has "
                         f"{len(shapes.row_names)} rows ({', '.join(shapes.row_names)})")
    n_times = states.shape[0]
    style = style or TrajectoryStyle(alpha=alpha)
    times = rr.TimeColumn(TIME_TIMELINE, duration=np.arange(n_times, dtype=np.float64) * control_dt)
    posed = [times] if at is None else [times, rr.TimeColumn(at[0], sequence=np.full(n_times, at[1]))]
    moving = [states[:, i, POS] for i, _ in shapes.bodies]
    for (i, geoms), pos in zip(shapes.bodies, moving, strict=True):
        name = shapes.row_names[i]
        _send_posed(stream, f"{root}/{name}", posed, pos, rpy_to_quat(states[:, i, RPY]), geoms, style)
        own = geoms[0].rgba[:3] if geoms else palette.PRE_RGB
        rgba = (*(style.path or style.tint or own), style.alpha)
        stream.log(f"{root}/{name}_path", rr.LineStrips3D([pos], colors=[rgba], radii=[shapes.size / 20]),
                   static=True)
    if shapes.joints:
        for row, _ in shapes.joints:
            stream.send_columns(f"{root}/joints/{shapes.row_names[row]}", indexes=[times],
                                columns=rr.Scalars.columns(scalars=states[:, row, JOINT_Q]))
        link_pos, link_quat = _link_poses(shapes, states)
        for k, (body, geoms) in enumerate(shapes.links):
            _send_posed(stream, f"{root}/links/{body}", posed, link_pos[k], link_quat[k], geoms, style)
        moving.extend(link_pos)
    if world:
        _log_world(stream, root, shapes, np.concatenate(moving) if moving else np.zeros((1, 3)))


def _log_world(stream: rr.RecordingStream, root: str, shapes: SceneShapes, positions: FloatArray) -> None:
    """The world's geoms: a plane becomes a thin slab under every position visited (``positions [P, 3]``)."""
    margin = 4 * shapes.size
    for shape in shapes.world:
        if shape.kind != "plane":
            stream.log(f"{root}/world/{shape.name}", _shape(shape, OWN_STYLE), static=True)
            continue
        low = positions[:, :2].min(axis=0) - margin
        high = positions[:, :2].max(axis=0) + margin
        thickness = 0.002
        centre = [(low[0] + high[0]) / 2, (low[1] + high[1]) / 2, shape.pos[2] - thickness / 2]
        half = [(high[0] - low[0]) / 2, (high[1] - low[1]) / 2, thickness / 2]
        stream.log(f"{root}/world/{shape.name}", rr.Boxes3D(centers=[centre], half_sizes=[half],
                                                           colors=[shape.rgba],
                                                           fill_mode=rr.components.FillMode.Solid), static=True)
