"""Goals for closed-loop MPC (:mod:`mpcu.plan.mpc`): where they may lie, random reachable ones, and goals files.

* **Random goals** (:func:`sample_goals`): a held-out layout (a seed stream distinct from
  ``generate``'s and ``evaluate``'s), random actions from the scene's own sampler simulated in
  MuJoCo, and the object's position at the scenario's end, kept when the object travelled at least
  :data:`GOAL_MIN_TRAVEL` sizes and the goal passes :func:`check_goal` (16 actions per layout, a
  new layout otherwise, at most ``tries`` rounds): every goal is reachable in one scenario by construction.
* **Where goals may lie** (:func:`check_goal`): on the object's support (its starting height; in
  ``tower2d`` also the scene's plane ``y = 0``), and within reach: for an arm, at most the arm's
  reach plus the object's size from the base axis (the reach measured on the MuJoCo model over
  the joint ranges); for a tower's ball, at most what the strongest push can carry it in one
  scenario without friction (``max_force * push_duration / mass * horizon``).
* **Which objects** (:func:`goal_objects`): what stands on the support at the start: the towers'
  ball; an arm's first body of each layout field (arm3d: the sphere, ``box0``, the cylinder).
* **The plane of motion** (:func:`plane_axes`), where distances are measured: the table's
  ``(x, y)`` for the arms and ``tower3d``'s floor, the scene's ``x-z`` plane for ``tower2d``.

Goals file (``mpcu mpc --goals FILE``): ``{"env": NAME, "cases": [CASE, ...]}``, each case the
scene's layout arrays by name (as :mod:`mpcu.evaluate`'s cases, no action) plus ``"goal"``: the
object's target centre ``[x, y]`` (on its support) or ``[x, y, z]``, metres, world frame::

    arm2d:   {"joints": [q0, q1], "sphere": [x, y], "goal": [x, y]}
    tower2d: {"ball": [x], "tower": [x], "goal": [x, 0]}
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from pathlib import Path
from typing import Any, TypeGuard

import mujoco
import numpy as np
import torch

from mpcu.data import sample_actions
from mpcu.envs import Layout, TowerEnv
from mpcu.envs._arm import ArmEnv
from mpcu.envs.base import Env
from mpcu.sim import Simulator
from mpcu.state import POS, FloatArray

GOAL_STREAM = 0x60A1
"""Second seed word of the goal stream (``evaluate`` uses ``0x4E1D``, ``generate`` the bare seed)."""
GOAL_MIN_TRAVEL = 2.0
"""A sampled goal is where a random action carried the object at least this many object sizes."""


class GoalsError(ValueError):
    """A goal or goals file is malformed or out of reach; ``loc`` says where, as pydantic's ``loc``."""

    def __init__(self, message: str, *, loc: tuple[str | int, ...] = ()) -> None:
        super().__init__(message)
        self.loc = loc


def goal_objects(env: Env) -> tuple[str, ...]:
    """Rows MPC may bring to a goal: what stands on the support at the start.

    A force scene: the pushed body (the towers' ball). An arm: the first body of each layout field
    (``arm2d``: the sphere; ``arm3d``: the sphere, ``box0`` (the tower's bottom box), the cylinder).
    """
    if isinstance(env, ArmEnv):
        bodies = [bodies[0] for bodies in env.fields.values()]
    elif isinstance(env, TowerEnv):
        bodies = [env.ball_body]
    else:
        raise ValueError(f"mpc does not know which objects of {env.name} can be sent to a goal")
    return tuple(r.name for r in env.rows if r.kind == "body" and r.body in bodies)


def plane_axes(env: Env) -> tuple[int, int]:
    """World axes of the objects' plane of motion: the scene's plane if planar, else the floor's ``(x, y)``."""
    normal = env.view.plane_normal
    if not env.view.planar or normal is None:
        return (0, 1)
    first, second = (i for i in range(3) if abs(normal[i]) < 0.5)
    return (first, second)


@functools.cache
def arm_reach(env: ArmEnv) -> tuple[tuple[float, float], float]:
    """The base axis ``(x, y)`` and the farthest horizontal distance from it that any arm geom reaches, metres.

    Measured on the MuJoCo model: the first joint's anchor, and each arm geom's centre plus its
    bounding radius over 4096 joint configurations uniform in the joint ranges (fixed seed).
    """
    model = env.model
    data = mujoco.MjData(model)
    lo, hi = np.asarray(env.joint_ranges).T
    joints = [model.joint(name) for name in env.joint_names]
    mujoco.mj_kinematics(model, data)
    axis = np.array(data.xanchor[joints[0].id][:2])
    bodies = {model.body(b).id for b in env.arm_bodies}
    geoms = [g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in bodies]
    rng = np.random.default_rng(0)
    reach = 0.0
    for q in rng.uniform(lo, hi, size=(4096, len(joints))):
        for j, value in zip(joints, q, strict=True):
            data.qpos[int(model.jnt_qposadr[j.id])] = value
        mujoco.mj_kinematics(model, data)
        far = np.linalg.norm(data.geom_xpos[geoms, :2] - axis, axis=-1) + model.geom_rbound[geoms]
        reach = max(reach, float(far.max()))
    return (float(axis[0]), float(axis[1])), reach


def push_reach(env: TowerEnv) -> float:
    """Farthest the strongest push carries the ball in one scenario without friction, metres."""
    mass = float(env.model.body(env.ball_body).mass[0])
    return env.max_force * env.push_duration / mass * env.horizon


def check_goal(env: Env, row: int, start: FloatArray, goal: FloatArray, *, field: str = "goal") -> None:
    """Raise :class:`GoalsError` naming ``field`` unless ``goal [3]`` is finite and reachable from ``start [3]``.

    ``start`` is the object's centre at the episode's start (on its support); see the module
    docstring for the region.
    """
    obj = env.rows[row]
    if not np.all(np.isfinite(goal)):
        raise GoalsError(f"{field} has a non-finite number", loc=(field,))
    axes = plane_axes(env)
    off = [i for i in range(3) if i not in axes]
    for i in sorted({*off, 2}):
        if abs(goal[i] - start[i]) > obj.size / 2:
            what = "off the support" if i == 2 else "off the scene's plane"
            raise GoalsError(f"{field} is {what}: the {obj.name}'s centre stays at {'xyz'[i]} = {start[i]:.4g} m, "
                             f"got {goal[i]:.4g} m", loc=(field,))
    if isinstance(env, ArmEnv):
        axis, reach = arm_reach(env)
        distance = float(np.hypot(goal[0] - axis[0], goal[1] - axis[1]))
        limit, what = reach + obj.size, f"the arm's reach plus the {obj.name}'s size"
    elif isinstance(env, TowerEnv):
        distance = float(np.linalg.norm((goal - start)[list(axes)]))
        limit, what = push_reach(env), f"what one full push carries the {obj.name} in {env.horizon:g} s"
    else:
        raise GoalsError(f"mpc does not know where goals may lie in {env.name}", loc=(field,))
    if distance > limit:
        raise GoalsError(f"{field} is out of reach: {distance:.3f} m from "
                         f"{'the arm base' if isinstance(env, ArmEnv) else 'the ' + obj.name}, past {what} "
                         f"({limit:.3f} m)", loc=(field,))


# -- goals --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, kw_only=True)
class Goals:
    """Episodes to run: layouts plus where the object should end."""

    layout: Layout
    goal: FloatArray
    """``[B, 3]`` world positions of the object's centre, metres."""

    def __len__(self) -> int:
        return len(self.layout)


def start_positions(env: Env, layout: Layout, row: int) -> FloatArray:
    """``[B, 3]`` the row's centre at each layout's start."""
    qpos, qvel = env.initial_qpos_qvel(layout)
    return np.asarray(env.object_states(qpos, qvel)[:, row, POS])


def sample_goals(env: Env, n: int, *, row: int, seed: int, tries: int = 50, per_layout: int = 16) -> Goals:
    """``n`` held-out layouts and goals reachable in one scenario by construction (the module docstring).

    Each round draws a fresh layout for every episode still without a goal and ``per_layout`` random
    actions from the scene's sampler; the first action (in sampling order) that carried the object
    at least :data:`GOAL_MIN_TRAVEL` sizes to a place :func:`check_goal` accepts gives the goal.

    Raises:
        RuntimeError: some episode found no goal in ``tries`` rounds.
    """
    rng = np.random.default_rng([seed, GOAL_STREAM])
    actions = torch.Generator().manual_seed(int(rng.integers(1 << 62)))
    size, axes = env.rows[row].size, list(plane_axes(env))
    arrays = {k: np.zeros((n, w)) for k, w in env.layout_fields.items()}
    goal = np.zeros((n, 3))
    todo = np.arange(n)
    with Simulator(env) as sim:
        for _ in range(tries):
            layout = env.sample_layouts(todo.size, generator=rng)
            qpos, qvel = env.initial_qpos_qvel(layout)
            action = sample_actions(todo.size * per_layout, env, generator=actions)
            rollout = sim.run(np.repeat(qpos, per_layout, 0), np.repeat(qvel, per_layout, 0), action)
            pos = rollout.states[:, :, row, POS].reshape(todo.size, per_layout, -1, 3)
            travel = np.linalg.norm((pos[:, :, -1] - pos[:, :, 0])[..., axes], axis=-1)
            found = np.zeros(todo.size, dtype=bool)
            for i, j in zip(*np.nonzero(travel >= GOAL_MIN_TRAVEL * size), strict=True):
                if found[i]:
                    continue
                try:
                    check_goal(env, row, pos[i, j, 0], pos[i, j, -1])
                except GoalsError:
                    continue
                found[i] = True
                goal[todo[i]] = pos[i, j, -1]
            for k in arrays:
                arrays[k][todo[found]] = layout[k][found]
            todo = todo[~found]
            if todo.size == 0:
                return Goals(layout=Layout(arrays), goal=goal)
    raise RuntimeError(f"{env.name}: no reachable goal for {todo.size} episode(s) in {tries} rounds of "
                       f"{per_layout} random actions (the {env.rows[row].name} must travel >= "
                       f"{GOAL_MIN_TRAVEL:g} sizes)")


def _numbers(value: Any) -> TypeGuard[list[float]]:
    return isinstance(value, list) and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)


def parse_goals(obj: Any, env: Env, *, row: int) -> Goals:
    """Validate a goals document (the module docstring's format) for ``env`` and goal row ``row``.

    Raises:
        GoalsError: naming the first bad field.
    """
    if not isinstance(obj, dict):
        raise GoalsError("goals file must hold a JSON object")
    if obj.get("env") != env.name:
        raise GoalsError(f"goals file is for env {obj.get('env')!r}, not {env.name!r}", loc=("env",))
    cases = obj.get("cases")
    if not isinstance(cases, list) or not cases:
        raise GoalsError("cases must be a non-empty list", loc=("cases",))
    fields = dict(env.layout_fields)
    cols: dict[str, list[list[float]]] = {k: [] for k in fields}
    goals: list[list[float]] = []
    for i, case in enumerate(cases):
        where = f"cases[{i}]"
        if not isinstance(case, dict):
            raise GoalsError(f"{where} must be an object", loc=("cases", i))
        unknown = set(case) - set(fields) - {"goal"}
        if unknown:
            raise GoalsError(f"{where} has unknown field {sorted(unknown)[0]!r}", loc=("cases", i))
        for key, width in fields.items():
            value = case.get(key)
            if not (_numbers(value) and len(value) == width):
                raise GoalsError(f"{where}.{key} must be a list of {width} numbers", loc=("cases", i, key))
            if not all(math.isfinite(v) for v in value):
                raise GoalsError(f"{where}.{key} has a non-finite number", loc=("cases", i, key))
            cols[key].append([float(v) for v in value])
        value = case.get("goal")
        if not (_numbers(value) and len(value) in (2, 3)):
            raise GoalsError(f"{where}.goal must be a list of 2 numbers [x, y] or 3 numbers [x, y, z]",
                             loc=("cases", i, "goal"))
        goals.append([float(v) for v in value])
    layout = Layout({k: np.array(v) for k, v in cols.items()})
    try:
        env.validate_layout(layout)
    except ValueError as exc:
        raise GoalsError(str(exc), loc=("cases",)) from exc
    start = start_positions(env, layout, row)
    goal = start.copy()
    for i, value in enumerate(goals):
        goal[i, : len(value)] = value
        try:
            check_goal(env, row, start[i], goal[i], field=f"cases[{i}].goal")
        except GoalsError as exc:
            raise GoalsError(str(exc), loc=("cases", i, "goal")) from exc
    return Goals(layout=layout, goal=goal)


def load_goals(path: str | os.PathLike[str], env: Env, *, row: int) -> Goals:
    """Read and validate a goals file."""
    try:
        obj = json.loads(Path(path).read_text())
    except FileNotFoundError as exc:
        raise GoalsError(f"goals file {path} does not exist") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise GoalsError(f"goals file {path} is not valid JSON: {exc}") from exc
    return parse_goals(obj, env, row=row)
