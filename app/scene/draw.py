"""What a session draws: both trajectories' MuJoCo bodies and model ghosts, the force gizmo, the search path."""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import viser

from app.scene.geometry import BodySet, Style, add_static
from app.scene.record import curiosity_colours
from mpcu.planners import Plan
from mpcu.probe import Probe, Trial
from mpcu.state import FloatArray

ARROW_LENGTH = 0.5
"""Metres of arrow at ``max_force``: arrow length is proportional to the force."""
PRE_STYLE = Style(opacity=0.5, tint=(150, 150, 150))
"""The pre-MPCu trajectory (the dragged force): greyed and translucent."""
POST_STYLE = Style()
"""The post-MPCu trajectory (the planner's force): the scene's own colours."""
GHOST_STYLE = Style(opacity=0.28, tint=(120, 220, 255))
"""The dynamics model's prediction over each trajectory: a translucent cyan ghost."""
CHOSEN_RGB = (30, 180, 60)
DRAGGED_RGB = (90, 90, 90)

_F = TypeVar("_F", bound=Callable[..., Any])


def _serialised(method: _F) -> _F:
    """Run under the drawing's lock: viser's event threads and the session's thread both draw, and two
    threads re-creating one node name at once leave a removed handle behind."""

    @functools.wraps(method)
    def locked(self: SceneDrawing, *args: Any, **kwargs: Any) -> Any:
        with self._lock:
            return method(self, *args, **kwargs)

    return locked  # type: ignore[return-value]


DragCallback = Callable[[str, FloatArray], None]
"""``(phase, world force)`` with phase ``start``, ``update`` or ``end``; the force is non-finite when the client
sent a non-finite gizmo position (the receiver refuses it), and otherwise at most ``max_force`` long."""


def limit_force(force: FloatArray, max_norm: float) -> FloatArray:
    """``force`` shortened to ``max_norm`` when it is longer, without overflow for huge finite values.

    Args:
        force: ``[3]`` (or ``[A]``); returned unchanged (copied) when any entry is not finite.
        max_norm: the longest allowed norm.
    """
    f = np.array(force, dtype=float)
    peak = float(np.max(np.abs(f))) if f.size else 0.0
    if not np.isfinite(peak) or peak == 0.0:
        return f
    unit = f / peak  # entries in [-1, 1]: the norm below cannot overflow
    norm = float(np.linalg.norm(unit))
    return f if peak * norm <= max_norm else np.asarray(unit / norm * max_norm)


def camera_preset(probe: Probe) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """``(position, look_at)``: a side view of the x-z plane for planar scenes, three-quarter otherwise.

    The view is aimed right of the ball and tower so they sit left of centre, clear of the GUI panel.
    """
    tower = probe.initial_states[1, 0:3]
    centre = (probe.ball_centre + tower) / 2
    x, y = float(centre[0]) + 0.3, float(centre[1])
    if probe.env.action_dim == 2:
        return (x, -1.9, 0.35), (x, 0.0, 0.16)
    return (x + 1.1, y - 1.3, 0.95), (x, y, 0.1)


class SceneDrawing:
    """A client's scene nodes. Node names are paths: ``/world``, ``/pre|post/mujoco|model/<body>``,
    ``/pre|post/path``, ``/force/gizmo|dragged|iterates|tip_path|restarts|chosen``."""

    def __init__(self, client: viser.ClientHandle, *, on_drag: DragCallback) -> None:
        self.client = client
        self.scene = client.scene
        self.on_drag = on_drag
        self.arrow_scale = ARROW_LENGTH / 30.0
        self.planar = True
        self.centre = np.zeros(3)
        self.bodies: dict[str, BodySet] = {}
        self.gizmo: viser.TransformControlsHandle | None = None
        self._trials: tuple[Trial, Trial] | None = None
        self._paths: dict[str, viser.LineSegmentsHandle] = {}
        self._dragging = False
        self._lock = threading.RLock()

    @_serialised
    def build(self, probe: Probe, *, reset_camera: bool) -> None:
        """Draw ``probe``'s scene from its ``MjModel`` (once per scene, model or layout change)."""
        model = probe.env.model
        self.arrow_scale = ARROW_LENGTH / probe.env.max_force
        self.planar = probe.env.action_dim == 2
        self.centre = np.asarray(probe.ball_centre, dtype=float).copy()
        self._trials = None
        with self.client.atomic():
            self.scene.reset()
            self._paths = {}
            self.scene.set_up_direction("+z")
            add_static(self.scene, model)
            self.bodies = {
                "post/mujoco": BodySet(self.scene, model, "/post/mujoco", POST_STYLE),
                "pre/mujoco": BodySet(self.scene, model, "/pre/mujoco", PRE_STYLE, visible=False),
                "post/model": BodySet(self.scene, model, "/post/model", GHOST_STYLE, visible=False),
                "pre/model": BodySet(self.scene, model, "/pre/model", GHOST_STYLE, visible=False),
            }
            for bodies in self.bodies.values():
                bodies.set_state(probe.initial_states)
            self.gizmo = self.scene.add_transform_controls(
                "/force/gizmo", scale=0.22, disable_rotations=True,
                active_axes=(True, False, True) if self.planar else (True, True, True),
                position=self.centre.copy(), depth_test=False)
            self.gizmo.on_update(self._on_gizmo)
        if reset_camera:
            position, look_at = camera_preset(probe)
            self.client.camera.position = position
            self.client.camera.look_at = look_at
            self.client.camera.up_direction = (0.0, 0.0, 1.0)

    # -- the dragged force ---------------------------------------------------------------------------
    def _force_at(self, tip: FloatArray) -> FloatArray:
        """The world force of a gizmo position, at most ``max_force`` (the arrow's full length) long."""
        offset = np.asarray(tip, dtype=float) - self.centre
        if self.planar:
            offset[1] = 0.0
        return np.asarray(limit_force(offset, ARROW_LENGTH) / self.arrow_scale)

    async def _on_gizmo(self, event: viser.TransformControlsEvent) -> None:
        # Async on purpose: viser runs async callbacks on its event loop in arrival order (thread-pool callbacks
        # may run out of order, and an "update" handled after the "end" would supersede the release's plan).
        # Nothing here awaits or blocks for long: a lock held for a few message queues, then a posted request.
        self._dragging = event.phase != "end"
        force = self._force_at(np.asarray(event.target.position))
        if np.all(np.isfinite(force)):  # a non-finite one is not drawn; the receiver refuses it
            with self._lock:
                self._draw_dragged(force)
        self.on_drag(event.phase, force)

    @_serialised
    def set_force(self, world: FloatArray) -> None:
        """Show the dragged force; move the gizmo to its tip unless the user holds it."""
        self._draw_dragged(world)
        if self.gizmo is not None and not self._dragging:
            self.gizmo.position = self.centre + np.asarray(world, dtype=float) * self.arrow_scale

    def _draw_dragged(self, world: FloatArray) -> None:
        self._arrows("/force/dragged", np.asarray(world)[None], np.array([DRAGGED_RGB], np.uint8), radius=0.006)

    def _arrows(self, name: str, forces: FloatArray, colours: np.ndarray, *, radius: float) -> None:
        tips = self.centre + np.asarray(forces) * self.arrow_scale
        points = np.stack([np.tile(self.centre, (len(tips), 1)), tips], axis=1)
        self.scene.add_arrows(name, points, colours, shaft_radius=radius, head_radius=2.5 * radius,
                              head_length=6 * radius)

    # -- the search --------------------------------------------------------------------------------
    @_serialised
    def show_iterates(self, forces: FloatArray, scores: FloatArray) -> None:
        """One arrow per iterate, coloured by predicted curiosity, and the path of their tips."""
        colours = curiosity_colours(scores)
        self._arrows("/force/iterates", forces, colours, radius=0.004)
        tips = self.centre + np.asarray(forces) * self.arrow_scale
        if len(tips) > 1:
            self.scene.add_line_segments("/force/tip_path", np.stack([tips[:-1], tips[1:]], axis=1),
                                         (240, 140, 20), thickness=0.004)

    @_serialised
    def show_restarts(self, plan: Plan, to_world: Callable[[FloatArray], FloatArray]) -> None:
        """The tip paths of every other restart, faint (gradient only); ``to_world`` maps actions ``[B, A]``
        to world forces ``[B, 3]`` (the scene's ``world_force``)."""
        if plan.all_iterates is None or plan.all_iterates.shape[1] < 2:
            return
        every = plan.all_iterates[:, 1:, 0].double().numpy()  # [K, R-1, A]
        world = to_world(every.reshape(-1, every.shape[-1])).reshape(*every.shape[:-1], 3)
        tips = self.centre + world * self.arrow_scale
        if tips.shape[0] < 2:
            return
        segments = np.stack([tips[:-1], tips[1:]], axis=2).reshape(-1, 2, 3)
        self.scene.add_line_segments("/force/restarts", segments, (200, 200, 210), thickness=0.0015)

    @_serialised
    def show_chosen(self, world: FloatArray) -> None:
        self._arrows("/force/chosen", np.asarray(world)[None], np.array([CHOSEN_RGB], np.uint8), radius=0.009)

    # -- the trajectories ----------------------------------------------------------------------------
    @_serialised
    def show_trials(self, pre: Trial, post: Trial, *, frame: int) -> None:
        """Place both trajectories' bodies and ghosts at ``frame``; draw their ball paths when they are new."""
        if self._trials is None or self._trials[0] is not pre or self._trials[1] is not post:
            self._trials = (pre, post)
            for label, trial, colour in (("pre", pre, (150, 150, 150)), ("post", post, (230, 90, 40))):
                self._paths[label] = self._path(f"/{label}/path", trial.true_states[:, 0, 0:3], colour, 0.004)
                self._paths[f"{label}/model"] = self._path(f"/{label}/model_path", trial.predicted_states[:, 0, 0:3],
                                                           (120, 220, 255), 0.0025)
        for label, trial in (("pre", pre), ("post", post)):
            i = min(frame, trial.true_states.shape[0] - 1)
            self.bodies[f"{label}/mujoco"].set_state(trial.true_states[i])
            self.bodies[f"{label}/model"].set_state(trial.predicted_states[i])

    def _path(self, name: str, points: FloatArray, colour: tuple[int, int, int],
              thickness: float) -> viser.LineSegmentsHandle:
        return self.scene.add_line_segments(name, np.stack([points[:-1], points[1:]], axis=1), colour,
                                            thickness=thickness)

    @_serialised
    def set_visibility(self, *, pre: bool, post: bool, ghosts: bool, have_trials: bool) -> None:
        self.bodies["post/mujoco"].set_visible(post or not have_trials)
        self.bodies["pre/mujoco"].set_visible(pre and have_trials)
        self.bodies["post/model"].set_visible(post and ghosts and have_trials)
        self.bodies["pre/model"].set_visible(pre and ghosts and have_trials)
        for key, handle in self._paths.items():
            label, _, sub = key.partition("/")
            shown = pre if label == "pre" else post
            handle.visible = shown and (ghosts or sub != "model")
