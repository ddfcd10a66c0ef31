"""One palette for every view of the lab: the viser scene, the rerun recordings and the dashboard's legend.

Bodies keep the colour their ``MjModel`` gives them, except that bodies which would share one colour (a tower's
boxes) get distinct shades of it, so a viewer can tell them apart in both viewers. The semantic colours (your
force, MPCu's choice, the curiosity ramp, pre / post / the model's ghost) avoid pure red, green and blue: those
are the gizmo's axis handles.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from mpcu.state import FloatArray

RGB = tuple[int, int, int]

USER_RGB: RGB = (70, 70, 70)
"""Your force (the dragged action, restart 0 of the ascent)."""
CHOSEN_RGB: RGB = (0, 185, 185)
"""MPCu's chosen action."""
PRE_RGB: RGB = (165, 165, 165)
"""The pre-MPCu trajectory in MuJoCo (your force): grey, translucent."""
GHOST_RGB: RGB = (205, 70, 215)
"""The dynamics model's free-running prediction: a translucent magenta wireframe."""
POST_PATH_RGB: RGB = (235, 120, 20)
"""The post-MPCu trajectory's path (its bodies keep their own colours)."""
WINNER_RGB: RGB = (0, 140, 140)
"""The winning restart's ascent, when restarts are on and it is not yours."""
RAMP_STOPS: tuple[RGB, ...] = ((13, 8, 135), (126, 3, 168), (204, 71, 120), (248, 149, 64), (240, 249, 33))
"""The curiosity ramp, least to most curious (plasma: dark violet, magenta, orange, yellow)."""


@dataclasses.dataclass(frozen=True)
class LegendEntry:
    label: str
    rgb: RGB
    meaning: str


LEGEND: tuple[LegendEntry, ...] = (
    LegendEntry("your force", USER_RGB, "the action you dragged; the ascent starts here"),
    LegendEntry("MPCu's choice", CHOSEN_RGB, "the action the gradient ascent ended at"),
    LegendEntry("iterates", RAMP_STOPS[-1], "each ascent step, violet (least curious) to yellow (most)"),
    LegendEntry("pre-MPCu", PRE_RGB, "MuJoCo with your force (grey, translucent)"),
    LegendEntry("post-MPCu", POST_PATH_RGB, "MuJoCo with MPCu's choice (bodies in their own colours)"),
    LegendEntry("model's ghost", GHOST_RGB, "the dynamics model's prediction (magenta wireframe)"),
)
"""What each colour means, in the order a legend lists it."""


def hex_colour(rgb: RGB) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def curiosity_colours(scores: FloatArray) -> np.ndarray:
    """``[K, 3]`` uint8 colours along :data:`RAMP_STOPS`, least curious to most (non-finite scores grey)."""
    s = np.asarray(scores, dtype=float)
    finite = np.isfinite(s)
    if not finite.any():
        return np.tile(np.array([128, 128, 128], np.uint8), (len(s), 1))
    lo, hi = float(s[finite].min()), float(s[finite].max())
    t = np.where(finite, (s - lo) / (hi - lo) if hi > lo else 1.0, 0.0)
    stops = np.asarray(RAMP_STOPS, dtype=float)
    x = t * (len(stops) - 1)
    i = np.clip(np.floor(x).astype(int), 0, len(stops) - 2)
    f = (x - i)[:, None]
    rgb = stops[i] * (1 - f) + stops[i + 1] * f
    rgb[~finite] = 128.0
    return np.asarray(np.round(rgb), dtype=np.uint8)


def geom_rgba(model: mujoco.MjModel) -> np.ndarray:
    """``[ngeom, 4]`` uint8: every geom's colour as both viewers draw it.

    The ``MjModel``'s colour, except that movable bodies whose geoms share one colour get distinct shades of it,
    darkest for the lowest body (a tower's boxes from the bottom up: dark, mid, light). The world's geoms and
    bodies with a colour of their own are unchanged.
    """
    rgba: np.ndarray = np.clip(np.round(np.asarray(model.geom_rgba, dtype=float) * 255), 0, 255).astype(np.uint8)
    groups: dict[tuple[int, ...], list[int]] = {}
    for g in range(model.ngeom):
        if int(model.geom_bodyid[g]) != 0:
            groups.setdefault(tuple(int(v) for v in rgba[g]), []).append(g)
    for geoms in groups.values():
        bodies = sorted({int(model.geom_bodyid[g]) for g in geoms})
        if len(bodies) < 2:
            continue
        for g in geoms:
            k = bodies.index(int(model.geom_bodyid[g]))
            shade = -0.35 + 0.7 * k / (len(bodies) - 1)  # -0.35 (darker) .. +0.35 (towards white)
            base = rgba[g, :3].astype(float)
            mixed = base * (1 + shade) if shade < 0 else base + (255 - base) * shade
            rgba[g, :3] = np.clip(np.round(mixed), 0, 255).astype(np.uint8)
    return rgba
