"""Where the model is wrong: predicted curiosity beside the dynamics model's actual error over a 2-D slice of actions.

For one layout, a grid of actions (:func:`action_grid`, the slice the scene's action space and view hints call
for) is simulated in MuJoCo in one batch, and every action gets two numbers of the same kind: what the curiosity
model predicts the dynamics model's loss to be (the objective MPCu ascends,
:func:`mpcu.plan.objectives.predicted_log_error`) and that loss measured against MuJoCo's trajectory, exactly as
the curiosity model's training target is defined (:func:`mpcu.learn.targets.curiosity_errors`: the mean one-step
pose error over the scenario, each step predicted from the true state before it, or along the model's own rollout
for a curiosity trained on that). Both are ``log`` errors, so the
two maps share units, and their Spearman says how well curiosity ranks the slice (paper, Fig. 4's calibration,
here over one layout's actions instead of held-out scenarios).

The slices (each axis's values are cell centres):

* a planar force (``initial_action == "force"``, two action dims, a norm ball): **angle x magnitude**, the angle
  from the first action axis toward the second in ``[-180, 180)`` degrees, the magnitude in ``(0, limit]``;
* a 3-D force (three action dims): **azimuth x elevation at full force**, world directions (azimuth from world
  ``+x`` toward ``+y`` in ``[-180, 180)``, elevation above the horizontal in ``[-90, 90]``), turned into actions
  through the view's ``action_axes``;
* joint torques (``initial_action == "torques"``, a box): **a plane through the centre action** (the user's initial
  torque sequence) spanned by the two principal joint directions, a constant torque over the whole horizon on each
  of the two joints with the largest torque limits (ties: actuator order; both arms: their two proximal joints),
  offsets in ``[-limit_j, limit_j]`` N m, projected onto the box.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal

import numpy as np
import torch

from mpcu.checks import NonFiniteError
from mpcu.envs.base import Env, Layout, displacement_outcome
from mpcu.learn.models import CuriosityModel, Dynamics, TrainedModels, to_model_state
from mpcu.learn.targets import curiosity_errors, spearman
from mpcu.plan.objectives import predicted_log_error
from mpcu.sim import Simulator
from mpcu.state import FloatArray

BoolArray = np.ndarray[Any, np.dtype[np.bool_]]
MAX_CELLS = 128
"""Most cells along one axis of a map."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class MapAxis:
    """One axis of an error map."""

    name: str
    """``angle``, ``magnitude``, ``azimuth``, ``elevation``, or a joint's name (``shoulder``)."""
    unit: str
    """``deg``, ``N``, ``N m``."""
    description: str
    """What the coordinate means, for a label (``angle from +fx toward +fz``)."""
    low: float
    """Where the axis starts (the first cell's lower edge)."""
    high: float
    """Where it ends (the last cell's upper edge)."""
    values: FloatArray
    """``[n]`` the cells' centres."""

    @property
    def label(self) -> str:
        return f"{self.description} ({self.unit})"


@dataclasses.dataclass(frozen=True, kw_only=True)
class ActionGrid:
    """A 2-D slice of a scene's action space: ``n x m`` actions on two named axes."""

    kind: Literal["angle-magnitude", "azimuth-elevation", "joint-plane"]
    """Which slice (see the module's docstring)."""
    axes: tuple[MapAxis, MapAxis]
    """The first axis indexes rows of a map (``n``), the second its columns (``m``)."""
    actions: FloatArray
    """``[n * m, H, A]`` feasible actions, row-major: action ``i * m + j`` is at ``(axes[0].values[i],
    axes[1].values[j])``."""
    centre: FloatArray
    """``[H, A]`` the action the slice goes through (a joint plane's origin; zeros for the force slices)."""
    joints: tuple[int, int] = (0, 1)
    """A joint plane's two action dimensions (the force slices: unused)."""
    world_axes: FloatArray | None = None
    """``[A, 3]`` a force's world direction per action dimension (the view's ``action_axes``)."""

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.axes[0].values), len(self.axes[1].values)

    @property
    def centred(self) -> bool:
        """Whether the slice goes through :attr:`centre` (a joint plane), so another centre is another slice; the
        force slices cover every direction whatever the centre."""
        return self.kind == "joint-plane"

    def locate(self, action: FloatArray) -> tuple[float, float] | None:
        """Where ``action [H, A]`` lies on the map, in the axes' units; ``None`` when it has no place there (a
        zero force has no direction). A joint plane places any action by its least-squares projection onto the
        plane (the mean torque offset of each of the two joints over the horizon)."""
        a = np.asarray(action, dtype=float)
        if self.kind == "joint-plane":
            offset = (a - self.centre).mean(axis=0)
            return float(offset[self.joints[0]]), float(offset[self.joints[1]])
        force = a[0]
        if not np.all(np.isfinite(force)) or float(np.linalg.norm(force)) < 1e-9:
            return None
        if self.kind == "angle-magnitude":
            return math.degrees(math.atan2(float(force[1]), float(force[0]))), float(np.linalg.norm(force))
        assert self.world_axes is not None
        world = force @ self.world_axes
        return (math.degrees(math.atan2(float(world[1]), float(world[0]))),
                math.degrees(math.atan2(float(world[2]), float(np.hypot(world[0], world[1])))))


@dataclasses.dataclass(frozen=True, kw_only=True)
class ErrorMap:
    """Predicted curiosity beside the dynamics model's actual error over one layout's :class:`ActionGrid`."""

    env: str
    grid: ActionGrid
    predicted: FloatArray
    """``[n, m]`` the curiosity objective (predicted ``log`` mean one-step pose error) of each action."""
    actual: FloatArray
    """``[n, m]`` ``log`` of the dynamics model's actual mean one-step pose error on MuJoCo's trajectory."""
    moved: BoolArray
    """``[n, m]`` at least one of the scene's targets moved (an interaction)."""
    spearman: float
    """Spearman rank correlation of ``predicted`` and ``actual`` over every cell."""

    @property
    def axes(self) -> tuple[MapAxis, MapAxis]:
        return self.grid.axes

    @property
    def shape(self) -> tuple[int, int]:
        return self.grid.shape


def _centres(low: float, high: float, n: int) -> FloatArray:
    return np.asarray(low + (np.arange(n) + 0.5) * (high - low) / n)


def action_grid(env: Env, *, centre_action: FloatArray | None = None,
                resolution: tuple[int, int] = (24, 24)) -> ActionGrid:
    """The scene's 2-D slice of its action space (see the module's docstring), asked of its action space
    (shape, bounds, names) and view hints (``initial_action``, ``action_axes``).

    Args:
        env: the scene.
        centre_action: ``[H, A]`` the action a joint plane goes through (default zeros); the force slices cover
            every direction and ignore it.
        resolution: ``(n, m)`` cells along the two axes, each in ``[2, MAX_CELLS]``.

    Returns:
        An :class:`ActionGrid` of ``n * m`` feasible actions ``[n * m, H, A]``.

    Raises:
        ValueError: a resolution out of range, a centre of the wrong shape or not finite, or a scene whose action
            space has no slice here.
    """
    n, m = (int(r) for r in resolution)
    if not (2 <= n <= MAX_CELLS and 2 <= m <= MAX_CELLS):
        raise ValueError(f"resolution must be two numbers in [2, {MAX_CELLS}], got {tuple(resolution)}")
    space, view = env.action_space, env.view
    h, a = space.horizon, space.dim
    centre = np.zeros((h, a)) if centre_action is None else np.asarray(centre_action, dtype=float)
    if centre.shape != (h, a) or not np.all(np.isfinite(centre)):
        raise ValueError(f"centre_action must be a finite [H, A] = [{h}, {a}], got shape {list(centre.shape)}")
    if view.initial_action == "force" and space.shape == "ball" and view.action_axes is not None:
        return _force_slice(env, n, m)
    if view.initial_action == "torques" and space.shape == "box" and a >= 2:
        return _joint_plane(env, centre, n, m)
    raise ValueError(f"scene {env.name!r}: its action space ({space.shape}, {a} dims) has no error-map slice")


def _force_slice(env: Env, n: int, m: int) -> ActionGrid:
    """Angle x magnitude of a planar force, or azimuth x elevation of a 3-D one at full force."""
    space = env.action_space
    h, a, radius = space.horizon, space.dim, space.limit[0]
    assert env.view.action_axes is not None
    axes_world = np.asarray(env.view.action_axes, dtype=float)
    first = _centres(-180.0, 180.0, n)
    kind: Literal["angle-magnitude", "azimuth-elevation"]
    if a == 2:
        kind, second = "angle-magnitude", _centres(0.0, radius, m)
        theta, magnitude = np.meshgrid(np.radians(first), second, indexing="ij")
        force = np.stack([np.cos(theta), np.sin(theta)], axis=-1) * magnitude[..., None]
        axes = (MapAxis(name="angle", unit="deg", low=-180.0, high=180.0, values=first,
                        description=f"angle from +{space.names[0]} toward +{space.names[1]}"),
                MapAxis(name="magnitude", unit=space.unit, low=0.0, high=radius, values=second,
                        description="force magnitude"))
    elif a == 3:
        kind, second = "azimuth-elevation", _centres(-90.0, 90.0, m)
        az, el = np.meshgrid(np.radians(first), np.radians(second), indexing="ij")
        world = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
        force = world @ np.linalg.pinv(axes_world) * radius  # the components along the action axes
        axes = (MapAxis(name="azimuth", unit="deg", low=-180.0, high=180.0, values=first,
                        description="azimuth from world +x toward +y"),
                MapAxis(name="elevation", unit="deg", low=-90.0, high=90.0, values=second,
                        description=f"elevation above the floor, at full force ({radius:g} {space.unit})"))
    else:
        raise ValueError(f"scene {env.name!r}: a force of {a} dimensions has no error-map slice")
    steps = np.repeat(force.reshape(n * m, 1, a), h, axis=1)  # the force held at every action step
    actions = space.project(torch.from_numpy(steps)).numpy()
    return ActionGrid(kind=kind, axes=axes, actions=actions, centre=np.zeros((h, a)), world_axes=axes_world)


def _joint_plane(env: Env, centre: FloatArray, n: int, m: int) -> ActionGrid:
    """The plane through ``centre [H, A]`` of constant offsets on the two joints with the largest torque limits."""
    space = env.action_space
    limits = np.asarray(space.limit, dtype=float)
    # Stable sort of the negated limits: the strongest joints first, actuator order among equals.
    j0, j1 = sorted(int(j) for j in np.argsort(-limits, kind="stable")[:2])
    first, second = _centres(-limits[j0], limits[j0], n), _centres(-limits[j1], limits[j1], m)
    s, t = np.meshgrid(first, second, indexing="ij")
    steps = np.repeat(centre[None], n * m, axis=0)
    steps[:, :, j0] += s.reshape(-1, 1)
    steps[:, :, j1] += t.reshape(-1, 1)
    actions = space.project(torch.from_numpy(steps)).numpy()
    plane = [MapAxis(name=space.names[j], unit=space.unit, low=-float(limits[j]), high=float(limits[j]), values=v,
                     description=f"{space.names[j]} torque offset, held over the horizon")
             for j, v in ((j0, first), (j1, second))]
    return ActionGrid(kind="joint-plane", axes=(plane[0], plane[1]), actions=actions, centre=centre, joints=(j0, j1))


def error_map(env: Env, dynamics: Dynamics, curiosity: CuriosityModel, layout: Layout, *,
              centre_action: FloatArray | None = None, resolution: tuple[int, int] = (24, 24),
              simulator: Simulator | None = None) -> ErrorMap:
    """Predicted curiosity and the actual model error over the scene's slice of actions from one layout.

    Every action of :func:`action_grid` is simulated in one batch (:meth:`mpcu.sim.Simulator.run`, MuJoCo's
    rollout on every core), scored by the dynamics model against MuJoCo's trajectory as the curiosity model's
    target is (:func:`mpcu.learn.targets.curiosity_errors`), and by the curiosity objective MPCu ascends.

    Args:
        env: the scene the models were trained on.
        dynamics, curiosity: a trained pair.
        layout: a batch of one layout.
        centre_action: ``[H, A]`` the joint plane's origin (the user's initial action); see :func:`action_grid`.
        resolution: ``(n, m)`` cells.
        simulator: a simulator of ``env`` to use (not thread-safe: one caller at a time); default: a new one on
            every core, closed before returning.

    Returns:
        An :class:`ErrorMap` with ``[n, m]`` maps.

    Raises:
        ValueError: not one valid layout, or a bad resolution or centre (:func:`action_grid`).
        NonFiniteError: a model returned a non-finite value.
    """
    if len(layout) != 1:
        raise ValueError(f"an error map is of one layout, got {len(layout)}")
    env.validate_layout(layout)
    grid = action_grid(env, centre_action=centre_action, resolution=resolution)
    b = len(grid.actions)
    qpos, qvel = env.initial_qpos_qvel(layout)
    sim = simulator if simulator is not None else Simulator(env)
    try:
        rollouts = sim.run(np.repeat(qpos, b, 0), np.repeat(qvel, b, 0), grid.actions)
    finally:
        if simulator is None:
            sim.close()
    space = env.action_space
    action = torch.from_numpy(grid.actions).float()
    true_model = to_model_state(torch.from_numpy(rollouts.states).float())  # [B, T + 1, N, 15]
    models = TrainedModels(dynamics=dynamics, curiosity=curiosity, env=env.name, meta={})
    with torch.no_grad():
        actual = torch.log(curiosity_errors(models, space, true_model, action))
        predicted = predicted_log_error(models, space, true_model[:, 0], action)
    if not bool(torch.isfinite(actual).all()):
        raise NonFiniteError("the dynamics model returned a non-finite state")
    if not bool(torch.isfinite(predicted).all()):
        raise NonFiniteError("the curiosity model returned a non-finite value")
    moved = displacement_outcome(env.rows, env.targets, rollouts.states, {}).interacted
    shape = grid.shape
    return ErrorMap(env=env.name, grid=grid, predicted=predicted.double().numpy().reshape(shape),
                    actual=actual.double().numpy().reshape(shape), moved=np.asarray(moved).reshape(shape),
                    spearman=spearman(predicted.double(), actual.double()))
