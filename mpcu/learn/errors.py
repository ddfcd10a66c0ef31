"""A trained dynamics model scored against MuJoCo on given cases: one-step and rollout errors.

``mpcu error`` runs this on any model and any cases (the cases format of :mod:`mpcu.evaluate`): MuJoCo
simulates each case's action from its layout, then the dynamics model predicts the same scenario
twice:

* **one-step**: every control step from MuJoCo's true state before it (what training minimises);
* **rollout**: open loop from the first true state, feeding its own predictions back over the whole
  scenario (``T`` control steps; what planning relies on), scored at the last step.

Errors are over the scene's target objects (:attr:`~mpcu.envs.base.Env.targets`), positions in each
object's size (:attr:`~mpcu.envs.base.Row.size`) and rotations in radians (the distance of the 6-D
rotation features, about the angle), plus the paper's pose error (their root sum of squares, over
every row, the loss the curiosity model predicts). Each figure is given over all cases and apart on
hits (the action moved a target, :attr:`~mpcu.envs.base.Outcome.interacted`) and misses.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch

from mpcu.envs.base import Env, Outcome
from mpcu.evaluate import Cases
from mpcu.learn.models import M_POS, M_ROT, TrainedModels, adapt_to_scene, to_model_state
from mpcu.learn.targets import scenario_errors
from mpcu.sim import Simulator
from mpcu.state import FloatArray


@dataclasses.dataclass(frozen=True, kw_only=True)
class CaseErrors:
    """Per-case errors ``[B]`` of one model on one set of cases."""

    one_step_pose: FloatArray
    """Mean one-step pose error over the scenario (every row; the training metric)."""
    one_step_position: FloatArray
    """Mean one-step position error of the targets, in object sizes."""
    one_step_rotation: FloatArray
    """Mean one-step rotation error of the targets, radians."""
    rollout_position: FloatArray
    """Open-loop position error of the targets at the scenario's end, in object sizes."""
    rollout_rotation: FloatArray
    """Open-loop rotation error of the targets at the scenario's end, radians."""
    hit: np.ndarray[Any, np.dtype[np.bool_]]
    """Whether the case's action moved a target in MuJoCo."""
    objects: tuple[str, ...]
    """The target rows' names (:attr:`~mpcu.envs.base.Row.name`), in the order of the per-object errors."""
    object_rollout_position: FloatArray
    """``[B, K]`` each target's open-loop position error at the end, in its size."""
    object_rollout_rotation: FloatArray
    """``[B, K]`` each target's open-loop rotation error at the end, radians."""
    object_one_step_position: FloatArray
    """``[B, K]`` each target's mean one-step position error over the scenario, in its size (from MuJoCo's true
    state every step: where the model is wrong before its errors compound)."""
    object_one_step_rotation: FloatArray
    """``[B, K]`` each target's mean one-step rotation error over the scenario, radians."""

    def summary(self) -> dict[str, Any]:
        """Means over all cases, hits and misses (``None`` where a group is empty)."""
        out: dict[str, Any] = {"cases": len(self.hit), "hits": int(self.hit.sum())}
        groups = {"": np.ones_like(self.hit), "_hits": self.hit, "_misses": ~self.hit}
        for field in dataclasses.fields(self):
            if field.name == "hit" or field.name == "objects" or field.name.startswith("object_"):
                continue
            values = getattr(self, field.name)
            for suffix, mask in groups.items():
                out[f"{field.name}{suffix}"] = float(values[mask].mean()) if mask.any() else None
        return out

    def per_object(self) -> dict[str, dict[str, float]]:
        """Each target's mean one-step and rollout errors over all cases, by name: where in the scene a model goes
        wrong (a tower's top box, say), and whether already in one step. Their means over objects are
        :meth:`summary`'s figures of the same names."""
        return {name: {"one_step_position": float(self.object_one_step_position[:, k].mean()),
                       "one_step_rotation": float(self.object_one_step_rotation[:, k].mean()),
                       "rollout_position": float(self.object_rollout_position[:, k].mean()),
                       "rollout_rotation": float(self.object_rollout_rotation[:, k].mean())}
                for k, name in enumerate(self.objects)}


@dataclasses.dataclass(frozen=True, kw_only=True)
class SimulatedCases:
    """Cases simulated once in MuJoCo, to score any number of models on (:func:`score_errors`)."""

    env: str
    """The scene they were simulated in."""
    true: torch.Tensor
    """``[B, T + 1, N, 15]`` MuJoCo's model states."""
    action: torch.Tensor
    """``[B, H, A]`` the (projected) actions."""
    hit: np.ndarray[Any, np.dtype[np.bool_]]
    """Whether each action moved a target."""
    outcome: Outcome
    """The scene's measurement of every case."""

    def __len__(self) -> int:
        return int(self.action.shape[0])


def simulate_cases(env: Env, cases: Cases, *, nthread: int | None = None) -> SimulatedCases:
    """Simulate ``cases`` in MuJoCo (actions projected onto the scene's action space first)."""
    qpos, qvel = env.initial_qpos_qvel(cases.layout)
    action = env.action_space.project(torch.from_numpy(np.asarray(cases.action, dtype=float))).numpy()
    with Simulator(env, nthread=nthread) as sim:
        rollouts = sim.run(qpos, qvel, action)
    outcome = env.measure(rollouts.states, rollouts.qpos)
    return SimulatedCases(env=env.name, true=to_model_state(torch.from_numpy(rollouts.states).float()),
                          action=torch.from_numpy(action).float(), hit=np.asarray(outcome.interacted, dtype=bool),
                          outcome=outcome)


def model_errors(models: TrainedModels, env: Env, cases: Cases, *, nthread: int | None = None) -> CaseErrors:
    """Simulate ``cases`` in MuJoCo and score ``models.dynamics`` on them (the module docstring).

    Raises:
        ValueError: the model was trained on another scene.
    """
    models = adapt_to_scene(models, env)  # checked before MuJoCo runs
    return score_errors(models, env, simulate_cases(env, cases, nthread=nthread))


def score_errors(models: TrainedModels, env: Env, cases: SimulatedCases) -> CaseErrors:
    """Score ``models.dynamics`` on cases already simulated in ``env`` (the module docstring).

    Raises:
        ValueError: the cases were simulated in another scene, or the models cannot predict ``env``.
    """
    if cases.env != env.name:
        raise ValueError(f"the cases were simulated in {cases.env}, not {env.name}")
    models = adapt_to_scene(models, env)  # the same models; a transformer bound to another tower's rows
    space = env.action_space
    true, act = cases.true, cases.action
    targets = list(env.targets)
    sizes = torch.tensor([env.rows[i].size for i in targets], dtype=torch.float32)
    dyn = models.dynamics
    with torch.no_grad():
        pose = scenario_errors(dyn, space, true, act)
        per_step = space.per_step(act)
        b, t = per_step.shape[:2]
        prev = true[:, :-1].flatten(0, 1)
        one = dyn.step(prev, per_step.flatten(0, 1)).view(b, t, *true.shape[2:])
        one_pos, one_rot = _errors(one[:, :, targets], true[:, 1:, targets], sizes)
        rolled = dyn.rollout(true[:, 0], per_step)[:, -1]
        roll_pos, roll_rot = _errors(rolled[:, targets], true[:, -1, targets], sizes)
    return CaseErrors(
        one_step_pose=pose.numpy().astype(float), one_step_position=one_pos.mean((1, 2)).numpy().astype(float),
        one_step_rotation=one_rot.mean((1, 2)).numpy().astype(float),
        rollout_position=roll_pos.mean(-1).numpy().astype(float),
        rollout_rotation=roll_rot.mean(-1).numpy().astype(float),
        hit=cases.hit,
        objects=tuple(env.rows[i].name for i in targets),
        object_rollout_position=roll_pos.numpy().astype(float),
        object_rollout_rotation=roll_rot.numpy().astype(float),
        object_one_step_position=one_pos.mean(1).numpy().astype(float),
        object_one_step_rotation=one_rot.mean(1).numpy().astype(float),
    )


def _errors(pred: torch.Tensor, true: torch.Tensor, sizes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Position error in sizes and rotation error in radians, ``[..., K]`` for target rows ``[..., K, 15]``."""
    position = (pred[..., M_POS] - true[..., M_POS]).norm(dim=-1) / sizes
    rotation = (pred[..., M_ROT] - true[..., M_ROT]).norm(dim=-1)
    return position, rotation
