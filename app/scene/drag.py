"""What a drag means in each scene, from its view hints: a tower's force arrow (:class:`ForceFrame`) or an arm's
end-effector push (:class:`PushFrame`), how each becomes an action and how its search path is drawn, the drag a layout
starts with (:func:`default_drag`), and the camera that frames the bodies and the drag (:func:`camera_preset`).

A force is ``initial_action="force"``: an arrow on the actuated body's centre along ``view.action_axes``, bounded by
the action space. A push is ``initial_action="torques"``: a world force at the end effector that the scene maps to
its initial torque sequence (:meth:`~mpcu.envs.base.PushScene.push_to_torques`); each iterate of the ascent over the
torque sequence is drawn as the end-effector path the dynamics model predicts for it (:meth:`Probe.predict` and the
scene's forward kinematics: the model's joint rows, not a MuJoCo rollout per iterate).
"""

from __future__ import annotations

import functools
import math

import mujoco
import numpy as np
import torch

from mpcu.envs import ENV_NAMES, Env, make_env
from mpcu.envs.base import PushScene
from mpcu.evaluate import world_force
from mpcu.plan.probe import Probe
from mpcu.state import POS, FloatArray

ARROW_LENGTH = 0.5
"""Metres of arrow at the largest force (the action ball's radius, ``limit[0]``): length is proportional to force."""
PUSH_ARROW_LENGTH = 0.25
"""Metres of arrow at an arm's largest end-effector push (``max_push``)."""
PANEL_WIDTH_PX = 400
"""Pixels of the view's right side the GUI panel covers (viser's ``control_width="large"`` plus its margin): the
camera frames the scene in the rest."""
FILL = 0.85
"""The framed bodies and the dragged arrow span up to this fraction of the free part of the view (its width left of
the panel, or its height, whichever binds)."""
MIN_CAMERA_DISTANCE = 0.3
"""Metres: the camera never comes closer to the framed point than this."""
DEFAULT_PUSH = 0.4
"""The starting force (or end-effector push), as a fraction of the largest: straight away from the focus bodies
along the floor (a miss, for MPCu to improve on)."""

def draggable(env: Env) -> str | None:
    """Why the 3-D scene cannot show ``env``, or ``None`` when it can: the scene says its drag is implemented
    (``view.interactive``) and the drag is one the scene draws: a one-step force along its ``action_axes``,
    bounded by a ball (``initial_action="force"``), or an end-effector push the scene maps to torques
    (``initial_action="torques"``, a :class:`~mpcu.envs.base.PushScene`)."""
    view, space = env.view, env.action_space
    if not view.interactive:
        return f"scene {env.name!r} has no drag interaction in the 3-D scene yet (train and evaluate it from the lab)"
    if view.initial_action == "force":
        if view.action_axes is None or space.shape != "ball" or space.horizon != 1:
            return f"scene {env.name!r}: the 3-D scene drags a one-step force; this scene's action is not one"
        return None
    if not isinstance(env, PushScene):
        return f"scene {env.name!r}: its drag is an end-effector push, but it does not map pushes to torques"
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


class DragFrame:
    """What a drag means in one scene and layout: a world vector ``[3]`` (newtons) at :attr:`origin`, drawn as an
    arrow of :attr:`arrow_scale` metres per newton, becoming an action ``[H, A]``; and how an action's search path
    is drawn (:meth:`drawn`)."""

    prefix = "/force"
    """Scene node names of the drag: ``<prefix>/gizmo|dragged|iterates|chosen``."""
    gizmo_scale = 0.22
    """Metres of the gizmo's handles."""

    def __init__(self, probe: Probe, limit: float, arrow_length: float) -> None:
        self.probe = probe
        self.env = probe.env
        self.space = probe.env.action_space
        self.limit = limit
        """The longest dragged vector, newtons."""
        self.arrow_scale = arrow_length / limit
        """Metres of arrow per newton."""
        view = self.env.view
        normal = view.plane_normal if view.planar and view.plane_normal else None
        self.normal = None if normal is None else np.asarray(normal, dtype=float) / np.linalg.norm(normal)
        """The plane the drag stays in (its normal), or ``None`` for a free 3-D drag."""
        self.origin = np.zeros(3)
        """``[3]`` where the arrow starts, at t = 0."""

    def clamp(self, world: FloatArray) -> FloatArray:
        """``world [3]`` made feasible (in the plane, at most :attr:`limit` long); non-finite stays non-finite."""
        raise NotImplementedError

    def action_of(self, world: FloatArray) -> FloatArray:
        """The action ``[H, A]`` of a feasible world vector ``[3]``."""
        raise NotImplementedError

    def drawn(self, actions: FloatArray) -> FloatArray:
        """How actions ``[K, H, A]`` are drawn: world forces ``[K, 3]`` (a force) or end-effector paths
        ``[K, T + 1, 3]`` the dynamics model predicts (a push)."""
        raise NotImplementedError

    def path(self, states: FloatArray) -> FloatArray | None:
        """``[T + 1, 3]`` the drawn path of a trajectory's states ``[T + 1, N, F]`` (the actuated body's centre, the
        end effector's point), or ``None`` when there is none to draw."""
        raise NotImplementedError

    def framed(self, dragged: FloatArray) -> FloatArray:
        """``[P, 3]`` points the default camera keeps in view: every drawn body's geoms, the arrow of the dragged
        world vector ``[3]`` and the gizmo's handles at its tip (to grab)."""
        env, probe = self.env, self.probe
        data = mujoco.MjData(env.model)
        data.qpos[:] = probe.qpos[0]
        mujoco.mj_kinematics(env.model, data)
        names = {env.view.actuated_body, *env.view.focus, *(r.body for r in env.rows)}
        ids = {mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, b) for b in names}
        corners = np.array([[s * (i == a) for i in range(3)] for a in range(3) for s in (-1.0, 1.0)])  # [6, 3]
        tip = self.origin + np.asarray(dragged, dtype=float) * self.arrow_scale
        active = [i for i in range(3) if self.normal is None or abs(self.normal[i]) < 0.5]
        points = [self.origin[None], tip[None], tip + self.gizmo_scale * np.eye(3)[active]]
        for g in range(env.model.ngeom):
            if int(env.model.geom_bodyid[g]) in ids:
                points.append(data.geom_xpos[g] + corners * float(env.model.geom_rbound[g]))
        return np.vstack(points)


class ForceFrame(DragFrame):
    """The dragged force of a tower: actions ``[H=1, A]`` and world arrows ``[3]``, through the view's
    ``action_axes`` (world = action @ axes; action = the world vector projected onto the axes)."""

    prefix = "/force"

    def __init__(self, probe: Probe) -> None:
        why = draggable(probe.env)
        if why is not None or probe.env.view.initial_action != "force":
            raise ValueError(why or f"scene {probe.env.name!r} is not dragged by a force")
        super().__init__(probe, probe.env.action_space.limit[0], ARROW_LENGTH)
        self.axes = np.asarray(self.env.view.action_axes, dtype=float)  # [A, 3]
        self._onto = np.linalg.pinv(self.axes)  # [3, A]: least squares onto the axes (exact for orthonormal ones)
        self.origin = np.asarray(probe.actuated_position, dtype=float).copy()

    def to_world(self, action: FloatArray) -> FloatArray:
        """World forces ``[..., 3]`` of actions ``[..., H, A]`` (the core's ``world_force``)."""
        a = np.asarray(action, dtype=float)
        world = world_force(self.env, a.reshape(-1, *a.shape[-2:]))
        assert world is not None  # draggable() checked the view has action axes
        return np.asarray(world.reshape(*a.shape[:-2], 3))

    def _project(self, world: FloatArray) -> FloatArray:
        """The action ``[H, A]`` of a world vector: its components along the axes, projected onto the space."""
        a = bounded(np.asarray(np.asarray(world, dtype=float) @ self._onto)[None], 10.0 * self.limit)
        return np.asarray(self.space.project(torch.from_numpy(a[None]))[0].numpy())

    def clamp(self, world: FloatArray) -> FloatArray:
        return self.to_world(self._project(world))

    def action_of(self, world: FloatArray) -> FloatArray:
        return self._project(world)

    def drawn(self, actions: FloatArray) -> FloatArray:
        return self.to_world(actions)

    def path(self, states: FloatArray) -> FloatArray | None:
        row = actuated_row(self.env)
        return None if row is None else np.asarray(states[:, row, POS])


class PushFrame(DragFrame):
    """The dragged end-effector push of an arm: a world force ``[3]`` at the end effector's point, which the scene
    maps to the initial torque sequence (:meth:`~mpcu.envs.base.PushScene.push_to_torques`)."""

    prefix = "/push"
    gizmo_scale = 0.15

    def __init__(self, probe: Probe) -> None:
        env = probe.env
        why = draggable(env)
        if why is not None or not isinstance(env, PushScene):
            raise ValueError(why or f"scene {env.name!r} is not dragged by a push")
        self.push_scene: PushScene = env
        super().__init__(probe, env.max_push, PUSH_ARROW_LENGTH)
        self.origin = np.asarray(env.forward_kinematics(probe.initial_states)[2], dtype=float)

    def clamp(self, world: FloatArray) -> FloatArray:
        w = bounded(world, 10.0 * self.limit)
        if self.normal is not None:
            w = w - (w @ self.normal) * self.normal
        norm = float(np.linalg.norm(w))
        return np.asarray(w * (self.limit / norm) if np.isfinite(norm) and norm > self.limit else w)

    def action_of(self, world: FloatArray) -> FloatArray:
        return np.asarray(self.push_scene.push_to_torques(self.probe.layout, np.asarray(world)[None])[0])

    def drawn(self, actions: FloatArray) -> FloatArray:
        return np.asarray(self.push_scene.forward_kinematics(self.probe.predict(actions))[2])

    def path(self, states: FloatArray) -> FloatArray | None:
        return np.asarray(self.push_scene.forward_kinematics(states)[2])

    def framed(self, dragged: FloatArray) -> FloatArray:
        """As for every drag, plus the arm's whole reach around its first joint (a push may swing it anywhere there
        during playback): four points on the circle of the stretched arm's length, level with that joint."""
        straight = np.zeros((1, *self.probe.initial_states.shape))  # every joint at 0: the arm stretched out
        positions, _, tip = self.push_scene.forward_kinematics(straight)
        base = positions[0, 0]
        reach = float(np.linalg.norm(tip[0] - base))
        ring = base + reach * np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]])
        return np.vstack([super().framed(dragged), ring])


def make_frame(probe: Probe) -> DragFrame:
    """The drag of ``probe``'s scene, from its view hints (``initial_action``).

    Raises:
        ValueError: the 3-D scene cannot show the scene (:func:`draggable` says why).
    """
    return ForceFrame(probe) if probe.env.view.initial_action == "force" else PushFrame(probe)


def body_positions(env: Env, qpos: FloatArray, bodies: tuple[str, ...] | list[str]) -> FloatArray:
    """World positions ``[len(bodies), 3]`` of the named MuJoCo bodies at ``qpos [nq]`` (MuJoCo's kinematics)."""
    data = mujoco.MjData(env.model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(env.model, data)
    ids = [mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, b) for b in bodies]
    return np.asarray(data.xpos[ids], dtype=float).reshape(len(bodies), 3)


def default_drag(frame: DragFrame) -> FloatArray:
    """:data:`DEFAULT_PUSH` of the largest force (push) along the floor, straight away from the view's focus
    bodies: a miss, for MPCu to improve on."""
    probe = frame.probe
    focus = body_positions(probe.env, probe.qpos[0], probe.env.view.focus).mean(axis=0)
    away = frame.origin - focus
    away[2] = 0.0
    away /= max(float(np.linalg.norm(away)), 1e-9)
    return frame.clamp(away * DEFAULT_PUSH * frame.limit)


def camera_preset(frame: DragFrame, dragged: FloatArray, *, fov: float, width: int, height: int,
                  ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """``(position, look_at)`` of the default camera: along the scene's default camera direction
    (``view.cameras[0]``), as near as keeps every point of :meth:`DragFrame.framed` (the bodies, the dragged arrow,
    the gizmo) within :data:`FILL` of the part of the view the GUI panel leaves free (:data:`PANEL_WIDTH_PX` on the
    right),
    centred there; never farther than the hint's distance.

    Args:
        frame: the scene's drag.
        dragged: ``[3]`` the dragged world vector (its arrow is framed too).
        fov: the client's vertical field of view, radians.
        width: the client's image width, pixels.
        height: its height, pixels.
    """
    camera = frame.env.view.cameras[0]
    direction = np.asarray(camera.direction, dtype=float)
    direction /= max(float(np.linalg.norm(direction)), 1e-12)
    right = np.cross(-direction, (0.0, 0.0, 1.0))
    right = right / np.linalg.norm(right) if np.linalg.norm(right) > 1e-6 else np.array([1.0, 0.0, 0.0])
    up = np.cross(right, -direction)
    points = frame.framed(dragged)
    focal = (height / 2) / math.tan(fov / 2)  # pixels
    free = max(width - PANEL_WIDTH_PX, 0.5 * width)  # pixels of width left of the panel
    aim = (free - width) / 2 / focal  # the free part's centre, as a tangent off the view's axis (left: negative)
    room_h, room_v = FILL * free / 2 / focal, FILL * math.tan(fov / 2)

    centre = (points.min(axis=0) + points.max(axis=0)) / 2

    def fitted(distance: float) -> tuple[FloatArray, float]:
        """The camera position from ``distance`` whose view has the points' projection in the middle of the free
        part, and how far out the farthest point then lies (1: at the edge of :data:`FILL` of the free part)."""
        base = centre + direction * distance
        rel = points - base
        depth = rel @ -direction  # a sideways move keeps every depth
        if (depth <= 0.05 * distance).any():
            return base, math.inf
        # Sideways by s, a point's tangent is (offset - s) / depth: centre the extremes, one axis at a time.
        shift = [_centred(rel @ right - aim * depth, depth), _centred(rel @ up, depth)]
        x = (rel @ right - shift[0]) / depth - aim
        y = (rel @ up - shift[1]) / depth
        extent = max(float(np.abs(x).max()) / room_h, float(np.abs(y).max()) / room_v)
        return base + right * shift[0] + up * shift[1], extent

    # Nearer is bigger: the nearest distance at which everything fits, by bisection.
    near, far = MIN_CAMERA_DISTANCE, float(camera.distance)
    if fitted(near)[1] > 1.0:
        for _ in range(40):
            middle = (near + far) / 2
            near, far = (middle, far) if fitted(middle)[1] > 1.0 else (near, middle)
    distance = far if fitted(near)[1] > 1.0 else near
    position = fitted(distance)[0]
    look_at = position - direction * distance
    return (float(position[0]), float(position[1]), float(position[2])), \
        (float(look_at[0]), float(look_at[1]), float(look_at[2]))


def _centred(offsets: FloatArray, depths: FloatArray) -> float:
    """The sideways move ``s`` after which the tangents ``(offsets - s) / depths`` are centred on 0 (their largest
    and smallest sum to 0): that sum falls as ``s`` grows, so bisection finds it."""
    low, high = float(offsets.min()) - 1.0, float(offsets.max()) + 1.0
    for _ in range(60):
        s = (low + high) / 2
        t = (offsets - s) / depths
        low, high = (s, high) if t.max() + t.min() > 0 else (low, s)
    return (low + high) / 2


def actuated_row(env: Env) -> int | None:
    """The state row of the view's actuated body, when it is a body row (its path is drawn)."""
    return next((i for i, r in enumerate(env.rows) if r.kind == "body" and r.body == env.view.actuated_body), None)
