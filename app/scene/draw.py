"""What a session draws: both trajectories' MuJoCo bodies and model ghosts, the drag gizmo, the search path.

Everything scene-specific is asked of the scene through its drag (:mod:`app.scene.drag`: a tower's force, an arm's
end-effector push, from ``env.view``): which bodies to draw (``env.rows``), where the drag starts and in which
plane, how an iterate is drawn, the camera. Colours are :mod:`app.palette`'s.
"""

from __future__ import annotations

import functools
import math
import threading
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import viser

from app.palette import (
    CHOSEN_RGB,
    GHOST_RGB,
    POST_PATH_RGB,
    PRE_RGB,
    USER_RGB,
    WINNER_RGB,
    curiosity_colours,
)
from app.scene.drag import ARROW_LENGTH, DragFrame, ForceFrame, bounded, camera_preset
from app.scene.drag import draggable as draggable  # re-exported: the panel and the lab ask which scenes show
from app.scene.drag import scene_envs as scene_envs
from app.scene.geometry import BodySet, Style, add_static
from mpcu.plan.planners import Plan
from mpcu.plan.probe import Trial
from mpcu.state import FloatArray

PRE_STYLE = Style(opacity=0.4, tint=PRE_RGB, tint_weight=0.75)
"""The pre-MPCu trajectory (the dragged action): grey and translucent."""
POST_STYLE = Style()
"""The post-MPCu trajectory (the planner's action): the scene's own colours."""
GHOST_STYLE = Style(opacity=0.6, tint=GHOST_RGB, tint_weight=1.0, wireframe=True)
"""The dynamics model's prediction over each trajectory: a translucent magenta wireframe."""
RESTART_RGB = (200, 200, 210)
"""The other restarts' paths (restarts on): faint."""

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
"""``(phase, world [3])`` with phase ``start``, ``update`` or ``end``: the dragged world vector (a force or a
push, newtons), feasible (:meth:`DragFrame.clamp`), or non-finite when the client sent a non-finite gizmo
position (the receiver refuses it)."""


def _segments(paths: FloatArray) -> FloatArray:
    """``[K * (T), 2, 3]`` line segments of polylines ``[K, T + 1, 3]``."""
    p = np.asarray(paths, dtype=float)
    return np.stack([p[:, :-1], p[:, 1:]], axis=2).reshape(-1, 2, 3)


class SceneDrawing:
    """A client's scene nodes. Node names are paths: ``/world``, ``/pre|post/mujoco|model/<body>``,
    ``/pre|post/path``, ``/pre|post/model_path``, and the drag's ``<prefix>/gizmo|dragged|iterates|chosen``
    (``/force``, plus ``tip_path|restarts|winner``; ``/push`` for an arm)."""

    def __init__(self, client: viser.ClientHandle, *, on_drag: DragCallback) -> None:
        self.client = client
        self.scene = client.scene
        self.on_drag = on_drag
        self.frame: DragFrame | None = None
        self.arrow_scale = ARROW_LENGTH / 30.0
        self.centre = np.zeros(3)
        """Where the dragged arrow starts (the frame's origin)."""
        self.bodies: dict[str, BodySet] = {}
        self.gizmo: viser.TransformControlsHandle | None = None
        self._trials: tuple[Trial, Trial] | None = None
        self._paths: dict[str, viser.LineSegmentsHandle] = {}
        self._dragging = False
        self._lock = threading.RLock()

    @property
    def prefix(self) -> str:
        return self.frame.prefix if self.frame is not None else "/force"

    @_serialised
    def build(self, frame: DragFrame, dragged: FloatArray, *, reset_camera: bool) -> None:
        """Draw the frame's scene from its ``MjModel`` (once per scene, model or layout change)."""
        probe, env = frame.probe, frame.env
        self.frame = frame
        self.arrow_scale = frame.arrow_scale
        self.centre = frame.origin.copy()
        self._trials = None
        # The gizmo moves in the scene's plane (every world axis but the plane's normal) or freely in 3-D.
        normal = np.abs(frame.normal) if frame.normal is not None else np.zeros(3)
        active = tuple(bool(n < 0.5) for n in normal)
        with self.client.atomic():
            self.scene.reset()
            self._paths = {}
            self.scene.set_up_direction("+z")
            add_static(self.scene, env.model)
            self.bodies = {
                "post/mujoco": BodySet(self.scene, env, "/post/mujoco", POST_STYLE),
                "pre/mujoco": BodySet(self.scene, env, "/pre/mujoco", PRE_STYLE, visible=False),
                "post/model": BodySet(self.scene, env, "/post/model", GHOST_STYLE, visible=False),
                "pre/model": BodySet(self.scene, env, "/pre/model", GHOST_STYLE, visible=False),
            }
            for bodies in self.bodies.values():
                bodies.set_state(probe.initial_states)
            self.gizmo = self.scene.add_transform_controls(
                f"{frame.prefix}/gizmo", scale=frame.gizmo_scale, disable_rotations=True,
                active_axes=active,  # type: ignore[arg-type]
                position=self.centre.copy(), depth_test=False)
            self.gizmo.on_update(self._on_gizmo)
        if reset_camera:
            camera = self.client.camera
            fov = camera.fov if 0.05 < camera.fov < 3.0 else math.radians(75.0)
            width, height = (camera.image_width, camera.image_height) if camera.image_height > 0 else (1440, 900)
            position, look_at = camera_preset(frame, dragged, fov=fov, width=width, height=height)
            camera.position = position
            camera.look_at = look_at
            camera.up_direction = (0.0, 0.0, 1.0)

    # -- the dragged action --------------------------------------------------------------------------
    def _world_at(self, tip: FloatArray) -> FloatArray:
        """The feasible world vector of a gizmo position: the arrow from the origin, in newtons (an arrow past its
        full length is the largest)."""
        assert self.frame is not None
        offset = bounded(np.asarray(tip, dtype=float) - self.centre, 10.0 * ARROW_LENGTH)
        return self.frame.clamp(offset / self.arrow_scale)

    async def _on_gizmo(self, event: viser.TransformControlsEvent) -> None:
        # Async on purpose: viser runs async callbacks on its event loop in arrival order (thread-pool callbacks
        # may run out of order, and an "update" handled after the "end" would supersede the release's plan).
        # Nothing here awaits or blocks for long: a lock held for a few message queues, then a posted request.
        self._dragging = event.phase != "end"
        if self.frame is None:
            return
        world = self._world_at(np.asarray(event.target.position))
        if np.all(np.isfinite(world)):  # a non-finite one is not drawn; the receiver refuses it
            with self._lock:
                self._draw_dragged(world)
        self.on_drag(event.phase, world)

    @_serialised
    def set_dragged(self, world: FloatArray) -> None:
        """Show the dragged vector's arrow; move the gizmo to its tip unless the user holds it."""
        if self.frame is None:
            return
        self._draw_dragged(world)
        if self.gizmo is not None and not self._dragging:
            self.gizmo.position = self.centre + np.asarray(world) * self.arrow_scale

    def _draw_dragged(self, world: FloatArray) -> None:
        self._arrows(f"{self.prefix}/dragged", np.asarray(world)[None], np.array([USER_RGB], np.uint8), radius=0.006)

    def _arrows(self, name: str, forces: FloatArray, colours: np.ndarray, *, radius: float) -> None:
        tips = self.centre + np.asarray(forces) * self.arrow_scale
        points = np.stack([np.tile(self.centre, (len(tips), 1)), tips], axis=1)
        self.scene.add_arrows(name, points, colours, shaft_radius=radius, head_radius=2.5 * radius,
                              head_length=6 * radius)

    # -- the search --------------------------------------------------------------------------------
    @_serialised
    def show_iterates(self, drawn: FloatArray, scores: FloatArray) -> None:
        """The search path, each iterate coloured by predicted curiosity (unscored ones grey): a force's arrows
        and the path of their tips; a push's end-effector paths (``drawn``: :meth:`DragFrame.drawn`)."""
        colours = curiosity_colours(scores)
        d = np.asarray(drawn, dtype=float)
        if d.ndim == 3:  # [K, T + 1, 3] end-effector paths
            per_segment = np.repeat(colours, d.shape[1] - 1, axis=0)
            self.scene.add_line_segments(f"{self.prefix}/iterates", _segments(d),
                                         np.repeat(per_segment[:, None], 2, axis=1), thickness=0.004)
            return
        self._arrows(f"{self.prefix}/iterates", d, colours, radius=0.004)
        tips = self.centre + d * self.arrow_scale
        if len(tips) > 1:
            segment_colours = np.stack([colours[:-1], colours[1:]], axis=1)
            self.scene.add_line_segments(f"{self.prefix}/tip_path", np.stack([tips[:-1], tips[1:]], axis=1),
                                         segment_colours, thickness=0.004)

    @_serialised
    def show_restarts(self, plan: Plan) -> None:
        """A force's other restarts, faint, and the winning restart's path when it is not yours (restarts on)."""
        frame = self.frame
        if not isinstance(frame, ForceFrame) or plan.all_iterates is None or plan.all_iterates.shape[1] < 2:
            for name in ("restarts", "winner"):
                self.scene.remove_by_name(f"{self.prefix}/{name}")
            return
        tips = self.centre + frame.to_world(plan.all_iterates[:, 1:].double().numpy()) * self.arrow_scale  # [K, R-1, 3]
        if tips.shape[0] >= 2:
            self.scene.add_line_segments(f"{self.prefix}/restarts", _segments(np.swapaxes(tips, 0, 1)),
                                         RESTART_RGB, thickness=0.0015)
        if plan.best_restart != 0 and tips.shape[0] >= 2:
            winner = tips[:, plan.best_restart - 1]
            self.scene.add_line_segments(f"{self.prefix}/winner", _segments(winner[None]), WINNER_RGB,
                                         thickness=0.004)
        else:
            self.scene.remove_by_name(f"{self.prefix}/winner")

    @_serialised
    def show_chosen(self, drawn: FloatArray) -> None:
        """MPCu's chosen action: a force's arrow, or the end-effector path the model predicts for a push."""
        d = np.asarray(drawn, dtype=float)
        if d.ndim == 2:
            self.scene.add_line_segments(f"{self.prefix}/chosen", _segments(d[None]), CHOSEN_RGB, thickness=0.008)
        else:
            self._arrows(f"{self.prefix}/chosen", d[None], np.array([CHOSEN_RGB], np.uint8), radius=0.009)

    # -- the trajectories ----------------------------------------------------------------------------
    @_serialised
    def show_trials(self, pre: Trial, post: Trial, *, frame: int) -> None:
        """Place both trajectories' bodies and ghosts at ``frame``; draw the paths when the trials are new."""
        if self._trials is None or self._trials[0] is not pre or self._trials[1] is not post:
            self._trials = (pre, post)
            for label, trial, colour in (("pre", pre, PRE_RGB), ("post", post, POST_PATH_RGB)):
                true, model = self._path_of(trial.true_states), self._path_of(trial.predicted_states)
                if true is None or model is None:
                    continue
                self._paths[label] = self._path(f"/{label}/path", true, colour, 0.004)
                self._paths[f"{label}/model"] = self._path(f"/{label}/model_path", model, GHOST_RGB, 0.0025)
        for label, trial in (("pre", pre), ("post", post)):
            i = min(frame, trial.true_states.shape[0] - 1)
            self.bodies[f"{label}/mujoco"].set_state(trial.true_states[i])
            self.bodies[f"{label}/model"].set_state(trial.predicted_states[i])

    def _path_of(self, states: FloatArray) -> FloatArray | None:
        return self.frame.path(states) if self.frame is not None else None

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
