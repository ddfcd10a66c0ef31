"""Viser geometry built once from a scene's ``MjModel``; afterwards only body poses are written.

Free bodies are posed from their state rows; an arm's links from its joint rows, through the scene's own
forward kinematics (:class:`mpcu.envs.base.PushScene`), so the model's predicted joint angles pose a ghost arm
as MuJoCo's pose the real one.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import mujoco
import numpy as np
import viser

from app.palette import geom_rgba
from mpcu.envs import Env
from mpcu.envs.base import PushScene
from mpcu.state import POS, RPY, FloatArray, rpy_to_quat

RGB = tuple[int, int, int]


@dataclasses.dataclass(frozen=True, kw_only=True)
class Style:
    """How one copy of the scene's bodies is drawn."""

    opacity: float | None = None
    """``None``: opaque."""
    tint: RGB | None = None
    """Blend every geom's colour towards this colour, by :attr:`tint_weight`."""
    tint_weight: float = 0.5
    """0: the geom's own colour; 1: the tint alone."""
    wireframe: bool = False


def _colour(rgba: np.ndarray, tint: RGB | None, weight: float = 0.5) -> RGB:
    """``rgba``: uint8, from :func:`app.palette.geom_rgba`."""
    rgb = np.asarray(rgba[:3], dtype=float)
    if tint is not None:
        rgb = (1.0 - weight) * rgb + weight * np.asarray(tint, dtype=float)
    r, g, b = (round(float(c)) for c in np.clip(rgb, 0, 255))
    return r, g, b


def add_static(scene: viser.SceneApi, model: mujoco.MjModel, *, extent: float = 3.0) -> None:
    """The world body's geoms under ``/world``: a plane becomes a finite slab plus a grid (``/world/floor``,
    ``/world/grid``), any other geom is drawn as it is (a fixed base, a table)."""
    for g in range(model.ngeom):
        if model.geom_bodyid[g] != 0:
            continue
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            z = float(model.geom_pos[g][2])
            scene.add_box("/world/floor", color=_colour(geom_rgba(model)[g], None),
                          dimensions=(2 * extent, 2 * extent, 0.002), position=(0.0, 0.0, z - 0.001),
                          cast_shadow=False)
            scene.add_grid("/world/grid", width=2 * extent, height=2 * extent, cell_size=0.1,
                           section_size=1.0, position=(0.0, 0.0, z + 0.0005), shadow_opacity=0.0)
        else:
            BodySet._add_geom(scene, model, g, "/world", Style())


class BodySet:
    """One drawn copy of the scene's bodies under ``root`` (``root/<MuJoCo body name>``), posed from states.

    Which row is a body, and which MuJoCo body it is, is the scene's ``rows``; each body's geoms come from
    its ``MjModel``. A joint row (an arm's) draws the link it moves, posed by the scene's forward kinematics.
    """

    def __init__(self, scene: viser.SceneApi, env: Env, root: str, style: Style, *, visible: bool = True) -> None:
        model = env.model
        self.root = root
        self.frames: list[viser.FrameHandle] = []
        self.names: list[str] = []
        self.rows: list[int] = []
        """State row of each body frame."""
        self.links: list[viser.FrameHandle] = []
        """An arm's link frames, in the order of the scene's ``arm_bodies``."""
        self.link_names: list[str] = []
        self._env = env if isinstance(env, PushScene) else None
        self._pose: FloatArray | None = None
        """``[bodies + links, 7]`` the poses last written (position, quaternion)."""
        self._children: list[Any] = []
        bodies = [(row.body, i) for i, row in enumerate(env.rows) if row.kind == "body"]
        arm = [(b, None) for b in self._env.arm_bodies] if self._env is not None else []
        for name, row in [*arm, *bodies]:
            body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
            frame = scene.add_frame(f"{root}/{name}", show_axes=False, visible=visible)
            if row is None:
                self.links.append(frame)
                self.link_names.append(name)
            else:
                self.frames.append(frame)
                self.names.append(name)
                self.rows.append(row)
            for g in range(model.ngeom):
                if model.geom_bodyid[g] == body:
                    self._children.append(self._add_geom(scene, model, g, f"{root}/{name}", style))

    @staticmethod
    def _add_geom(scene: viser.SceneApi, model: mujoco.MjModel, g: int, parent: str, style: Style) -> Any:
        gname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
        kind, size = mujoco.mjtGeom(int(model.geom_type[g])), np.asarray(model.geom_size[g], dtype=float)
        colour = _colour(geom_rgba(model)[g], style.tint, style.tint_weight)
        position = np.asarray(model.geom_pos[g], dtype=float)
        wxyz = np.asarray(model.geom_quat[g], dtype=float)
        if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            return scene.add_icosphere(f"{parent}/{gname}", radius=float(size[0]), color=colour, subdivisions=3,
                                       opacity=style.opacity, wireframe=style.wireframe,
                                       cast_shadow=style.opacity is None, position=position, wxyz=wxyz)
        if kind == mujoco.mjtGeom.mjGEOM_BOX:
            return scene.add_box(f"{parent}/{gname}", color=colour, dimensions=2 * size, opacity=style.opacity,
                                 wireframe=style.wireframe, cast_shadow=style.opacity is None, position=position,
                                 wxyz=wxyz)
        if kind in (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE):
            # MuJoCo's cylinder and capsule run along the geom's z axis, as viser's cylinder does; a capsule adds
            # a hemisphere (drawn as a sphere) at each end of its shaft.
            radius, half = float(size[0]), float(size[1])
            if kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
                return scene.add_cylinder(f"{parent}/{gname}", radius=radius, height=2 * half, color=colour,
                                          opacity=style.opacity, wireframe=style.wireframe,
                                          cast_shadow=style.opacity is None, position=position, wxyz=wxyz)
            frame = scene.add_frame(f"{parent}/{gname}", show_axes=False, position=position, wxyz=wxyz)
            scene.add_cylinder(f"{parent}/{gname}/shaft", radius=radius, height=2 * half, color=colour,
                               opacity=style.opacity, wireframe=style.wireframe, cast_shadow=style.opacity is None)
            for end, z in (("cap0", -half), ("cap1", half)):
                scene.add_icosphere(f"{parent}/{gname}/{end}", radius=radius, color=colour, subdivisions=2,
                                    opacity=style.opacity, wireframe=style.wireframe,
                                    cast_shadow=style.opacity is None, position=(0.0, 0.0, z))
            return frame
        raise ValueError(f"geom {gname!r}: type {int(kind)} is not drawn yet (spheres, boxes, cylinders and "
                         "capsules are)")

    def set_visible(self, visible: bool) -> None:
        for frame in (*self.links, *self.frames):
            frame.visible = visible

    def set_state(self, states: FloatArray) -> None:
        """Place every body from object states ``[N, 13]`` (a body row's position and roll-pitch-yaw; an arm's
        links from its joint rows' angles)."""
        rows = states[self.rows]
        positions, orientations = np.asarray(rows[:, POS], dtype=float), rpy_to_quat(rows[:, RPY])
        if self._env is not None and self.links:
            links, link_orientations, _ = self._env.forward_kinematics(np.asarray(states, dtype=float))
            positions, orientations = np.vstack([positions, links]), np.vstack([orientations, link_orientations])
        # Only the poses that changed are written: most bodies rest most of a trajectory, and every write is a
        # message (viser compares one property at a time, in Python).
        pose = np.hstack([positions, orientations])
        changed = np.ones(len(pose), bool) if self._pose is None else np.abs(pose - self._pose).max(axis=1) > 1e-9
        self._pose = pose
        for j in np.flatnonzero(changed):
            frame = self.frames[j] if j < len(self.frames) else self.links[j - len(self.frames)]
            frame.position = positions[j]
            frame.wxyz = orientations[j]
