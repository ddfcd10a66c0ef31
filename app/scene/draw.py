"""What a session draws: both trajectories' MuJoCo bodies and model ghosts, the force gizmo, the search path.

Everything scene-specific is asked of the scene: which bodies to draw (``env.rows``), how the dragged arrow
maps to an action (``env.view.action_axes``), its bound (``env.action_space``), where it starts
(``Probe.actuated_position``), the gizmo's plane (``env.view.planar``, ``plane_normal``) and the camera
(``env.view.cameras``, framing the actuated body with the ``focus`` bodies).
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from typing import Any, TypeVar

import mujoco
import numpy as np
import torch
import viser

from app.palette import curiosity_colours
from app.scene.geometry import BodySet, Style, add_static
from mpcu.envs import ENV_NAMES, Env, make_env
from mpcu.evaluate import world_force
from mpcu.plan.planners import Plan
from mpcu.plan.probe import Probe, Trial
from mpcu.state import POS, FloatArray

ARROW_LENGTH = 0.5
"""Metres of arrow at the largest force (the action ball's radius, ``limit[0]``): length is proportional to force."""
PANEL_SHIFT = 0.14
"""The camera aims this fraction of its distance right of the framed point, so the scene sits left of centre,
clear of the GUI panel."""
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
"""``(phase, action [H, A])`` with phase ``start``, ``update`` or ``end``; the action is non-finite when the client
sent a non-finite gizmo position (the receiver refuses it), and otherwise feasible (projected onto the scene's
action space)."""


def draggable(env: Env) -> str | None:
    """Why the 3-D scene cannot show ``env`` yet, or ``None`` when it can: the scene says its drag is implemented
    (``view.interactive``) and the drag is a force arrow on its actuated body (a one-step action along its
    ``action_axes``, bounded by a ball)."""
    view, space = env.view, env.action_space
    if not view.interactive:
        return f"scene {env.name!r} has no drag interaction in the 3-D scene yet (train and evaluate it from the lab)"
    if view.initial_action != "force" or view.action_axes is None or space.shape != "ball" or space.horizon != 1:
        return f"scene {env.name!r}: the 3-D scene drags a one-step force; this scene's action is not one"
    return None


@functools.cache
def scene_envs() -> tuple[str, ...]:
    """The registered scenes the 3-D scene shows (:func:`draggable`), in registry order."""
    return tuple(name for name in ENV_NAMES if draggable(make_env(name)) is None)


def bounded(vector: FloatArray, big: float) -> FloatArray:
    """``vector`` shortened to ``big`` in its largest entry when it is longer, without overflow for huge finite
    values (what a projection then takes); returned unchanged (copied) when any entry is not finite.
    """
    v = np.array(vector, dtype=float)
    peak = float(np.max(np.abs(v))) if v.size else 0.0
    if not np.isfinite(peak) or peak <= big:
        return v
    return np.asarray(v / peak * big)


class ForceFrame:
    """The dragged force of a scene: actions ``[H=1, A]`` and world arrows ``[3]``, through the view's
    ``action_axes`` (world = action @ axes; action = the world vector projected onto the axes)."""

    def __init__(self, env: Env) -> None:
        why = draggable(env)
        if why is not None:
            raise ValueError(why)
        self.env = env
        self.space = env.action_space
        self.axes = np.asarray(env.view.action_axes, dtype=float)  # [A, 3]
        self._onto = np.linalg.pinv(self.axes)  # [3, A]: least squares onto the axes (exact for orthonormal ones)
        self.arrow_scale = ARROW_LENGTH / self.space.limit[0]
        """Metres of arrow per unit of force."""

    def to_world(self, action: FloatArray) -> FloatArray:
        """World forces ``[..., 3]`` of actions ``[..., H, A]`` (the core's ``world_force``)."""
        a = np.asarray(action, dtype=float)
        world = world_force(self.env, a.reshape(-1, *a.shape[-2:]))
        assert world is not None  # draggable() checked the view has action axes
        return np.asarray(world.reshape(*a.shape[:-2], 3))

    def to_action(self, world: FloatArray) -> FloatArray:
        """The action ``[H, A]`` of a world vector ``[3]`` (its components along the action axes), not clamped."""
        return np.asarray(np.asarray(world, dtype=float) @ self._onto)[None]

    def clamp(self, action: FloatArray) -> FloatArray:
        """``action [H, A]`` projected onto the scene's action space (huge finite values keep their direction)."""
        a = bounded(action, 10.0 * float(self.space.scale.max()))
        return np.asarray(self.space.project(torch.from_numpy(a[None]))[0].numpy())


def body_positions(env: Env, qpos: FloatArray, bodies: tuple[str, ...] | list[str]) -> FloatArray:
    """World positions ``[len(bodies), 3]`` of the named MuJoCo bodies at ``qpos [nq]`` (MuJoCo's kinematics)."""
    data = mujoco.MjData(env.model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(env.model, data)
    ids = [mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, b) for b in bodies]
    return np.asarray(data.xpos[ids], dtype=float).reshape(len(bodies), 3)


def framed_point(probe: Probe) -> FloatArray:
    """``[3]`` the centre of what the default camera frames: the actuated body and the view's ``focus`` bodies."""
    focus = body_positions(probe.env, probe.qpos[0], probe.env.view.focus)
    return np.asarray(np.vstack([probe.actuated_position[None], focus]).mean(axis=0))


def camera_preset(probe: Probe) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """``(position, look_at)`` of the scene's default camera (``view.cameras[0]``) framing :func:`framed_point`.

    The view is aimed :data:`PANEL_SHIFT` right of that point so the bodies sit left of centre, clear of the GUI.
    """
    camera = probe.env.view.cameras[0]
    direction = np.asarray(camera.direction, dtype=float)
    direction /= max(float(np.linalg.norm(direction)), 1e-12)
    right = np.cross(-direction, (0.0, 0.0, 1.0))
    right = right / np.linalg.norm(right) if np.linalg.norm(right) > 1e-6 else np.array([1.0, 0.0, 0.0])
    look_at = framed_point(probe) + right * PANEL_SHIFT * camera.distance
    position = look_at + direction * camera.distance
    return (float(position[0]), float(position[1]), float(position[2])), \
        (float(look_at[0]), float(look_at[1]), float(look_at[2]))


def actuated_row(env: Env) -> int | None:
    """The state row of the view's actuated body, when it is a body row (its path is drawn)."""
    return next((i for i, r in enumerate(env.rows) if r.kind == "body" and r.body == env.view.actuated_body), None)


class SceneDrawing:
    """A client's scene nodes. Node names are paths: ``/world``, ``/pre|post/mujoco|model/<body>``,
    ``/pre|post/path``, ``/force/gizmo|dragged|iterates|tip_path|restarts|chosen``."""

    def __init__(self, client: viser.ClientHandle, *, on_drag: DragCallback) -> None:
        self.client = client
        self.scene = client.scene
        self.on_drag = on_drag
        self.frame: ForceFrame | None = None
        self.arrow_scale = ARROW_LENGTH / 30.0
        self.centre = np.zeros(3)
        self.bodies: dict[str, BodySet] = {}
        self.gizmo: viser.TransformControlsHandle | None = None
        self._trials: tuple[Trial, Trial] | None = None
        self._paths: dict[str, viser.LineSegmentsHandle] = {}
        self._path_row: int | None = None
        self._dragging = False
        self._lock = threading.RLock()

    @_serialised
    def build(self, probe: Probe, frame: ForceFrame, *, reset_camera: bool) -> None:
        """Draw ``probe``'s scene from its ``MjModel`` (once per scene, model or layout change)."""
        env = probe.env
        self.frame = frame
        self.arrow_scale = frame.arrow_scale
        self.centre = np.asarray(probe.actuated_position, dtype=float).copy()
        self._path_row = actuated_row(env)
        self._trials = None
        view = env.view
        # The gizmo moves in the scene's plane (every world axis but the plane's normal) or freely in 3-D.
        normal = np.abs(np.asarray(view.plane_normal if view.planar and view.plane_normal else (0.0, 0.0, 0.0)))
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
                "/force/gizmo", scale=0.22, disable_rotations=True, active_axes=active,  # type: ignore[arg-type]
                position=self.centre.copy(), depth_test=False)
            self.gizmo.on_update(self._on_gizmo)
        if reset_camera:
            position, look_at = camera_preset(probe)
            self.client.camera.position = position
            self.client.camera.look_at = look_at
            self.client.camera.up_direction = (0.0, 0.0, 1.0)

    # -- the dragged force ---------------------------------------------------------------------------
    def _action_at(self, tip: FloatArray) -> FloatArray:
        """The action of a gizmo position: the arrow's world force along the action axes, projected onto the
        action space (an arrow past its full length is the largest force)."""
        assert self.frame is not None
        offset = bounded(np.asarray(tip, dtype=float) - self.centre, 10.0 * ARROW_LENGTH)
        return self.frame.clamp(self.frame.to_action(offset / self.arrow_scale))

    async def _on_gizmo(self, event: viser.TransformControlsEvent) -> None:
        # Async on purpose: viser runs async callbacks on its event loop in arrival order (thread-pool callbacks
        # may run out of order, and an "update" handled after the "end" would supersede the release's plan).
        # Nothing here awaits or blocks for long: a lock held for a few message queues, then a posted request.
        self._dragging = event.phase != "end"
        if self.frame is None:
            return
        action = self._action_at(np.asarray(event.target.position))
        if np.all(np.isfinite(action)):  # a non-finite one is not drawn; the receiver refuses it
            with self._lock:
                self._draw_dragged(self.frame.to_world(action))
        self.on_drag(event.phase, action)

    @_serialised
    def set_action(self, action: FloatArray) -> None:
        """Show the dragged action's arrow; move the gizmo to its tip unless the user holds it."""
        if self.frame is None:
            return
        world = self.frame.to_world(action)
        self._draw_dragged(world)
        if self.gizmo is not None and not self._dragging:
            self.gizmo.position = self.centre + world * self.arrow_scale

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
    def show_restarts(self, plan: Plan) -> None:
        """The tip paths of every other restart, faint (gradient only)."""
        if plan.all_iterates is None or plan.all_iterates.shape[1] < 2 or self.frame is None:
            return
        world = self.frame.to_world(plan.all_iterates[:, 1:].double().numpy())  # [K, R-1, 3]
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
        """Place both trajectories' bodies and ghosts at ``frame``; draw the actuated body's paths when they are new."""
        row = self._path_row
        if self._trials is None or self._trials[0] is not pre or self._trials[1] is not post:
            self._trials = (pre, post)
            for label, trial, colour in (("pre", pre, (150, 150, 150)), ("post", post, (230, 90, 40))):
                if row is None:
                    continue
                self._paths[label] = self._path(f"/{label}/path", trial.true_states[:, row, POS], colour, 0.004)
                self._paths[f"{label}/model"] = self._path(f"/{label}/model_path", trial.predicted_states[:, row, POS],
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
