"""The privileged heuristic: scripted actions aimed at the objects with the scene's true geometry.

Every planner claim ("MPCu finds interactions") is judged against this baseline. It is *privileged*:
it uses what no learned planner sees, and no learning at all:

* the true object positions (MuJoCo's resting state of the layout) and which bodies are the targets;
* the true kinematics of the actuated body (link lengths, joint axes and ranges, the end effector's
  point: ``arm2d``'s ``fingertip`` site, the far end of ``arm3d``'s hand), for inverse kinematics;
* the true dynamics, in closed loop: the arm's torques come from a PD law on the *simulated* joint
  state, each control step, in the scene's own MuJoCo model (the learned planners only imagine a
  rollout through a learned dynamics model, open loop).

What it does, per layout:

* towers (``tower2d``, ``tower3d``): a full-norm push along the ball-to-tower direction, level with
  the floor, written in the scene's action axes (``env.view.action_axes``): the towers' "one full push
  straight at the tower".
* arms (``arm2d``, ``arm3d``): pick the target object (by default the one whose centre is nearest the
  end effector), place a goal point half the object's size beyond its centre along the horizontal
  approach direction (so the hand pushes *through* it), solve inverse kinematics for it (analytic
  two-link IK in ``arm2d``, the elbow solution nearest the current pose; damped least squares on
  ``mj_jac`` in ``arm3d``, also seeded with the base yaw turned to face the goal, either way round),
  then drive the joints there with a clipped PD law for the ``H`` control steps; the torques applied
  are the action ``[H, A]``. In ``arm3d`` a hand coming down steeply onto the object would press it
  into the table, so a scenario of at least :data:`DETOUR_SECONDS` first aims at a point beside the
  object at its centre's height (a shorter one cannot afford the detour and goes straight).

Short horizons reach less: the arm needs time to get there. Replaying the recorded torques in
:class:`mpcu.sim.Simulator` reproduces the controller's own trajectory exactly (same model, same
steps). Deterministic: no randomness anywhere; the same layout gives the same action.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import numpy.typing as npt

from mpcu.envs._arm import ArmEnv, end_effector_point
from mpcu.envs.base import Env, Layout
from mpcu.envs.tower import TowerEnv
from mpcu.state import FloatArray

IntArray = npt.NDArray[np.intp]

OVERSHOOT = 0.5
"""The goal point lies this many object sizes (row size: diameter, edge) beyond the object's centre."""
SATURATION = 0.25
"""Joint-angle error, radians, at which the PD law's proportional term reaches the joint's torque limit."""
DERIVATIVE = 0.05
"""Seconds of the joint's velocity subtracted from its angle error (the PD law's damping term)."""
APPROACH = 1.5
"""A steep approach first goes to this many object sizes short of the centre (see :func:`_waypoints`)."""
DETOUR_SECONDS = 0.75
"""Scenarios at least this long (seconds) detour a steep approach via that point; shorter ones go straight."""
SWITCH = 0.5
"""The PD law moves on to the next waypoint within this many object sizes of the current one."""
STEEP = 0.5
"""An approach is steep when the end effector is higher above the centre than this times its horizontal
distance to it (0.5: steeper than about 63 degrees)."""
IK_ITERATIONS = 200
"""Damped least-squares iterations at most."""
IK_DAMPING = 0.02
"""Damped least-squares damping, metres (``lambda`` in ``J^T (J J^T + lambda^2 I)^-1``)."""
IK_STEP = 0.2
"""Largest joint update of one damped least-squares iteration, radians (norm)."""
IK_TOLERANCE = 1e-4
"""Damped least squares stops when the end effector is this close to the goal, metres."""


def aim_actions(env: Env, layout: Layout, *, target: str | None = None) -> FloatArray:
    """Feasible actions that drive the actuated body through an object, from the scene's true geometry.

    See the module docstring for the heuristic and its privilege.

    Args:
        env: a registered scene (``tower2d``, ``tower3d``, ``arm2d``, ``arm3d``, at any horizon).
        layout: ``B`` layouts of ``env``.
        target: the object to aim at, a layout field (``tower``; ``sphere``, ``tower``, ``cylinder``);
            ``None``: the tower in a tower scene, the object nearest the end effector in an arm scene.

    Returns:
        ``[B, H, A]`` float64 actions inside ``env.action_space``'s bounds.

    Raises:
        ValueError: ``target`` is not one of the scene's objects.
        TypeError: ``env`` is neither a tower nor an arm scene.
    """
    if isinstance(env, TowerEnv):
        if target not in (None, "tower"):
            raise ValueError(f"{env.name} has one object to aim at, 'tower', not {target!r}")
        return _push_at_tower(env, layout)
    if isinstance(env, ArmEnv):
        if target is not None and target not in env.fields:
            raise ValueError(f"{env.name} has no object {target!r}; choose one of {', '.join(env.fields)}")
        return _drive_arm(env, layout, target)
    raise TypeError(f"no privileged heuristic for scene {env.name!r} ({type(env).__name__})")



BLUR = 0.15
"""The share of a random action added to each aim in :func:`varied_aims`."""


def varied_aims(env: Env, layout: Layout, noise: FloatArray, rng: np.random.Generator) -> FloatArray:
    """Interaction-rich actions that vary: the aimed test set's (:mod:`mpcu.learn.testsets`) and the ``privileged``
    exploration strategy's (:mod:`mpcu.explore.strategies`).

    Each layout aims (:func:`aim_actions`) at one of the scene's objects drawn from ``rng`` (a tower scene has
    one); a push is scaled by ``U(0.6, 1)`` (a torque sequence is a closed-loop path whose scaling would stop it
    short); :data:`BLUR` of that layout's random action ``noise [B, H, A]`` is added; the sum is projected back
    onto the action space.

    Returns:
        ``[B, H, A]`` float64 actions inside ``env.action_space``'s bounds.
    """
    import torch

    n = len(layout)
    fields = list(getattr(env, "fields", {})) or [None]
    choice = rng.integers(len(fields), size=n)
    aimed = np.zeros_like(noise, dtype=float)
    for k, field in enumerate(fields):
        idx = np.flatnonzero(choice == k)
        if idx.size:
            aimed[idx] = aim_actions(env, layout.take(idx), target=field)
    space = env.action_space
    scale = rng.uniform(0.6, 1.0, size=(n, 1, 1)) if space.shape == "ball" else np.ones((n, 1, 1))
    blurred = torch.from_numpy(aimed * scale + BLUR * np.asarray(noise, dtype=float))
    return np.asarray(space.project(blurred).numpy(), dtype=float)

# -- towers ---------------------------------------------------------------------------------
def _push_at_tower(env: TowerEnv, layout: Layout) -> FloatArray:
    """``[B, 1, A]``: the largest force, horizontal, from the ball's centre towards the tower's axis."""
    axes = np.asarray(env.view.action_axes, dtype=float)  # [A, 3]
    offset = layout["tower"] - layout["ball"]  # [B, 1] (x) or [B, 2] (x, y)
    world = np.zeros((len(layout), 3))
    world[:, : offset.shape[1]] = offset
    force = world @ axes.T  # the action axes are orthonormal: the components along them
    norm = np.linalg.norm(force, axis=-1, keepdims=True)
    radius = env.action_space.limit[0]
    return np.asarray((force * (radius / np.maximum(norm, 1e-12)))[:, None, :], dtype=float)


# -- arms -----------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, kw_only=True)
class _Arm:
    """What the heuristic reads off an arm's compiled model (once per call)."""

    joints: tuple[int, ...]
    """``[A]`` joint id of each actuator."""
    qpos: IntArray
    """``[A]`` qpos address of each actuated joint (actuator order)."""
    dof: IntArray
    """``[A]`` dof address of each actuated joint."""
    low: FloatArray
    """``[A]`` joint range lower bounds, radians."""
    high: FloatArray
    """``[A]`` joint range upper bounds, radians."""
    torque: FloatArray
    """``[A]`` torque limits, N m."""
    body: int
    """The end effector's body id (the scene's actuated body)."""
    point: FloatArray
    """``[3]`` the end effector's point in that body's frame."""


def _arm_facts(env: ArmEnv) -> _Arm:
    m = env.model
    joints = [int(m.actuator_trnid[i, 0]) for i in range(m.nu)]
    body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, env.view.actuated_body)
    low, high = np.asarray(env.joint_ranges, dtype=float).T
    return _Arm(joints=tuple(joints), qpos=np.asarray([m.jnt_qposadr[j] for j in joints], dtype=np.intp),
                dof=np.asarray([m.jnt_dofadr[j] for j in joints], dtype=np.intp), low=low, high=high,
                torque=np.asarray(env.torque_limits, dtype=float), body=body, point=end_effector_point(m, body))



def _end_effector(data: mujoco.MjData, arm: _Arm) -> FloatArray:
    return np.asarray(data.xpos[arm.body] + data.xmat[arm.body].reshape(3, 3) @ arm.point)


def _drive_arm(env: ArmEnv, layout: Layout, target: str | None) -> FloatArray:
    """``[B, H, A]``: per layout, IK to waypoints through the target object, then PD torques simulated in MuJoCo."""
    m, arm, space = env.model, _arm_facts(env), env.action_space
    qpos, qvel = env.initial_qpos_qvel(layout)
    sizes = {f: max(r.size for r in env.rows if r.body in bodies) for f, bodies in env.fields.items()}
    body_ids = {f: [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in bodies]
                for f, bodies in env.fields.items()}
    analytic = _two_link(env, arm)
    data = mujoco.MjData(m)
    out = np.zeros((len(layout), space.horizon, space.dim))
    for i in range(len(layout)):
        mujoco.mj_resetData(m, data)
        data.qpos[:], data.qvel[:] = qpos[i], qvel[i]
        mujoco.mj_kinematics(m, data)
        tip = _end_effector(data, arm)
        base = np.array(data.xanchor[arm.joints[0]])
        centres = {f: np.asarray(data.xpos[ids].mean(0)) for f, ids in body_ids.items()}
        field = target or min(centres, key=lambda f: float(np.linalg.norm(centres[f] - tip)))
        points = _waypoints(centres[field], tip, base, sizes[field], detour=env.horizon >= DETOUR_SECONDS)
        goals, q = [], np.array(qpos[i, arm.qpos])
        for point in points:  # each waypoint's pose is solved from the previous one's: the nearest of each
            q = analytic.solve(point, q) if analytic else _dls(m, data, arm, point, q)
            goals.append(q)
        out[i] = _pd_rollout(env, data, arm, qpos[i], qvel[i], points, goals, switch=SWITCH * sizes[field])
    return np.clip(out, -arm.torque, arm.torque)


def _waypoints(centre: FloatArray, tip: FloatArray, base: FloatArray, size: float, *,
               detour: bool) -> list[FloatArray]:
    """Points ``[3]`` for the end effector, last: ``OVERSHOOT`` sizes beyond ``centre``, horizontally.

    The push runs along the horizontal direction from the end effector to the centre (outward from
    the base axis when the end effector is over the object). An end effector coming down on the object
    steeply (see :data:`STEEP`) tends to press it into the table, so with ``detour`` it first goes to a
    point ``APPROACH`` sizes short of the centre, at the centre's height (the detour costs time: a short
    horizon goes straight).
    """
    across = centre[:2] - tip[:2]
    distance = float(np.linalg.norm(across))
    if distance < size / 2:
        across = centre[:2] - base[:2]
    direction = np.zeros(3)
    direction[:2] = across / max(float(np.linalg.norm(across)), 1e-9)
    through = centre + OVERSHOOT * size * direction
    if detour and tip[2] - centre[2] > STEEP * distance:
        return [centre - APPROACH * size * direction, through]
    return [through]


def _pd_rollout(env: ArmEnv, data: mujoco.MjData, arm: _Arm, qpos: FloatArray, qvel: FloatArray,
                points: list[FloatArray], goals: list[FloatArray], *, switch: float) -> FloatArray:
    """``[H, A]`` clipped PD torques toward ``goals`` (joint angles of ``points``), each from the simulated state.

    The law aims at one waypoint's pose until the end effector is within ``switch`` metres of that
    waypoint, then at the next; it holds the last.
    """
    m = env.model
    mujoco.mj_resetData(m, data)
    data.qpos[:], data.qvel[:] = qpos, qvel
    torques = np.zeros((env.action_space.horizon, m.nu))
    k_goal = 0
    for k in range(env.action_space.horizon):
        mujoco.mj_kinematics(m, data)  # the end effector where the state is now (mj_step left the previous one)
        while k_goal < len(goals) - 1 and float(np.linalg.norm(_end_effector(data, arm) - points[k_goal])) < switch:
            k_goal += 1
        q, dq = data.qpos[arm.qpos], data.qvel[arm.dof]
        effort = (goals[k_goal] - q) / SATURATION - DERIVATIVE * dq / SATURATION
        torques[k] = np.clip(effort * arm.torque, -arm.torque, arm.torque)
        data.ctrl[:] = torques[k]
        for _ in range(env.steps_per_control):
            mujoco.mj_step(m, data)
    return torques


def _dls(model: mujoco.MjModel, data: mujoco.MjData, arm: _Arm, goal: FloatArray, q0: FloatArray) -> FloatArray:
    """Joint angles ``[A]`` within range that put the end effector nearest ``goal``, by damped least squares.

    Started from ``q0`` and, when the first joint turns about a vertical axis (a base yaw), also from
    ``q0`` with that joint turned to face ``goal`` (each of its 2 pi turns in range: a goal past the
    yaw limit one way is reached the other way); the best end, then the smallest largest joint turn,
    wins. ``data`` holds the layout's state; its arm joints are overwritten.
    """
    seeds = [np.array(q0, dtype=float)]
    data.qpos[arm.qpos] = q0
    mujoco.mj_kinematics(model, data)
    axis, anchor = data.xaxis[arm.joints[0]], data.xanchor[arm.joints[0]]
    if abs(abs(float(axis[2])) - 1.0) < 1e-9:
        tip = _end_effector(data, arm)
        turn = _wrap(math.atan2(goal[1] - anchor[1], goal[0] - anchor[0])
                     - math.atan2(tip[1] - anchor[1], tip[0] - anchor[0])) * float(np.sign(axis[2]))
        for whole in (-2 * math.pi, 0.0, 2 * math.pi):
            yaw = q0[0] + turn + whole
            if arm.low[0] <= yaw <= arm.high[0]:
                seeds.append(np.concatenate([[yaw], q0[1:]]))
    ends = [_dls_from(model, data, arm, goal, seed) for seed in seeds]
    return min(ends, key=lambda e: (round(e[1], 3), float(np.max(np.abs(e[0] - q0)))))[0]


def _dls_from(model: mujoco.MjModel, data: mujoco.MjData, arm: _Arm, goal: FloatArray,
              q0: FloatArray) -> tuple[FloatArray, float]:
    """Damped least squares from ``q0``: the joint angles ``[A]`` and the end effector's distance to ``goal``."""
    q = np.array(q0, dtype=float)
    jacp = np.zeros((3, model.nv))
    error = np.full(3, np.inf)
    for _ in range(IK_ITERATIONS + 1):
        data.qpos[arm.qpos] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        tip = _end_effector(data, arm)
        error = goal - tip
        if float(np.linalg.norm(error)) < IK_TOLERANCE:
            break
        mujoco.mj_jac(model, data, jacp, None, tip, arm.body)
        jac = jacp[:, arm.dof]
        step = jac.T @ np.linalg.solve(jac @ jac.T + IK_DAMPING**2 * np.eye(3), error)
        step *= min(1.0, IK_STEP / max(float(np.linalg.norm(step)), 1e-12))
        q = np.clip(q + step, arm.low, arm.high)
    return q, float(np.linalg.norm(error))


@dataclasses.dataclass(frozen=True, kw_only=True)
class _TwoLink:
    """A planar two-hinge arm about +z: closed-form inverse kinematics of its end effector."""

    base: FloatArray
    """``[2]`` the shoulder axis in the table's plane."""
    lengths: tuple[float, float]
    """Shoulder-to-elbow and elbow-to-end-effector distances, metres."""
    offsets: tuple[float, float]
    """Angles of link 1 (world) and link 2 (relative to link 1) at zero joint angles, radians."""
    low: FloatArray
    """``[2]`` joint range lower bounds, radians."""
    high: FloatArray
    """``[2]`` joint range upper bounds, radians."""

    def solve(self, goal: FloatArray, q_now: FloatArray) -> FloatArray:
        """Joint angles ``[2]`` in range putting the end effector at ``goal``'s ``(x, y)``, clamped to the reachable
        annulus: of the two elbow solutions (and their shoulder's 2 pi turns) in range, the one whose largest
        joint turn from ``q_now`` is smallest; if none is in range, the clipped candidate ending nearest ``goal``."""
        (l1, l2), (o1, o2) = self.lengths, self.offsets
        rel = goal[:2] - self.base
        reach = min(l1 + l2, max(abs(l1 - l2), float(np.linalg.norm(rel))))
        cos2 = float(np.clip((reach**2 - l1**2 - l2**2) / (2 * l1 * l2), -1.0, 1.0))
        bearing = math.atan2(rel[1], rel[0])
        candidates = []
        for elbow in (math.acos(cos2), -math.acos(cos2)):
            shoulder = bearing - math.atan2(l2 * math.sin(elbow), l1 + l2 * math.cos(elbow))
            q1, q2 = shoulder - o1, elbow - o2
            for turn in (-2 * math.pi, 0.0, 2 * math.pi):
                candidates.append(np.array([q1 + turn, _wrap(q2)]))
        feasible = [c for c in candidates if np.all(c >= self.low) and np.all(c <= self.high)]
        if feasible:
            # The joints turn at once, so the largest turn sets how soon the arm gets there.
            return min(feasible, key=lambda c: float(np.max(np.abs(c - q_now))))
        clipped: list[FloatArray] = [np.clip(c, self.low, self.high) for c in candidates]
        best: FloatArray = min(clipped, key=lambda c: float(np.linalg.norm(self.forward(c) - goal[:2])))
        return best

    def forward(self, q: FloatArray) -> FloatArray:
        """``[2]`` the end effector's ``(x, y)`` at joint angles ``q``."""
        (l1, l2), (o1, o2) = self.lengths, self.offsets
        a1, a2 = q[0] + o1, q[0] + o1 + q[1] + o2
        return np.asarray(self.base + l1 * np.array([math.cos(a1), math.sin(a1)])
                          + l2 * np.array([math.cos(a2), math.sin(a2)]))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _two_link(env: ArmEnv, arm: _Arm) -> _TwoLink | None:
    """The closed-form solver when the arm is two hinges about world +z (``arm2d``), else ``None``."""
    m = env.model
    joints = [int(m.actuator_trnid[i, 0]) for i in range(m.nu)]
    hinge = int(mujoco.mjtJoint.mjJNT_HINGE)
    if len(joints) != 2 or any(int(m.jnt_type[j]) != hinge for j in joints):
        return None
    data = mujoco.MjData(m)
    data.qpos[arm.qpos] = 0.0
    mujoco.mj_kinematics(m, data)
    if not all(np.allclose(data.xaxis[j], (0.0, 0.0, 1.0)) for j in joints):
        return None
    # Joint anchors and the end effector at zero angles give the lengths and the zero-angle directions.
    shoulder, elbow = (np.array(data.xanchor[j][:2]) for j in joints)
    tip = _end_effector(data, arm)[:2]
    link1, link2 = elbow - shoulder, tip - elbow
    o1 = math.atan2(link1[1], link1[0])
    o2 = math.atan2(link2[1], link2[0]) - o1
    return _TwoLink(base=shoulder, lengths=(float(np.linalg.norm(link1)), float(np.linalg.norm(link2))),
                    offsets=(o1, o2), low=arm.low, high=arm.high)


__all__ = ["aim_actions"]
