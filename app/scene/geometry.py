"""Viser geometry built once from a scene's ``MjModel``; afterwards only body poses are written."""

from __future__ import annotations

import dataclasses
from typing import Any

import mujoco
import numpy as np
import viser

from mpcu.state import FloatArray, rpy_to_quat

RGB = tuple[int, int, int]


@dataclasses.dataclass(frozen=True, kw_only=True)
class Style:
    """How one copy of the scene's bodies is drawn."""

    opacity: float | None = None
    """``None``: opaque."""
    tint: RGB | None = None
    """Blend every geom's colour halfway towards this colour."""
    wireframe: bool = False


def _colour(rgba: FloatArray, tint: RGB | None) -> RGB:
    rgb = np.asarray(rgba[:3], dtype=float) * 255.0
    if tint is not None:
        rgb = 0.5 * rgb + 0.5 * np.asarray(tint, dtype=float)
    r, g, b = (round(float(c)) for c in np.clip(rgb, 0, 255))
    return r, g, b


def add_static(scene: viser.SceneApi, model: mujoco.MjModel, *, extent: float = 3.0) -> None:
    """The world body's geoms (the floor) under ``/world``; planes become a finite slab plus a grid."""
    for g in range(model.ngeom):
        if model.geom_bodyid[g] != 0:
            continue
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            scene.add_box("/world/floor", color=_colour(model.geom_rgba[g], None),
                          dimensions=(2 * extent, 2 * extent, 0.002), position=(0.0, 0.0, -0.001),
                          cast_shadow=False)
            scene.add_grid("/world/grid", width=2 * extent, height=2 * extent, cell_size=0.1,
                           section_size=1.0, position=(0.0, 0.0, 0.0005), shadow_opacity=0.0)


class BodySet:
    """One drawn copy of the scene's moving bodies under ``root`` (``root/<body name>``).

    Object slot ``j`` of a state is MuJoCo body ``j + 1`` (the scenes list their objects in body order).
    """

    def __init__(self, scene: viser.SceneApi, model: mujoco.MjModel, root: str, style: Style,
                 *, visible: bool = True) -> None:
        self.root = root
        self.frames: list[viser.FrameHandle] = []
        self.names: list[str] = []
        self._children: list[Any] = []
        for body in range(1, model.nbody):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body) or f"body{body}"
            frame = scene.add_frame(f"{root}/{name}", show_axes=False, visible=visible)
            self.frames.append(frame)
            self.names.append(name)
            for g in range(model.ngeom):
                if model.geom_bodyid[g] == body:
                    self._children.append(self._add_geom(scene, model, g, f"{root}/{name}", style))

    @staticmethod
    def _add_geom(scene: viser.SceneApi, model: mujoco.MjModel, g: int, parent: str, style: Style) -> Any:
        gname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
        kind, size = model.geom_type[g], np.asarray(model.geom_size[g], dtype=float)
        colour = _colour(model.geom_rgba[g], style.tint)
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
        raise ValueError(f"geom {gname!r}: type {int(kind)} is not drawn yet (spheres and boxes are)")

    def set_visible(self, visible: bool) -> None:
        for frame in self.frames:
            frame.visible = visible

    def set_state(self, states: FloatArray) -> None:
        """Place every body from object states ``[N, 13]`` (position and roll-pitch-yaw)."""
        quats = rpy_to_quat(states[:, 6:9])
        for j, frame in enumerate(self.frames):
            frame.position = np.asarray(states[j, 0:3], dtype=float)
            frame.wxyz = np.asarray(quats[j], dtype=float)
