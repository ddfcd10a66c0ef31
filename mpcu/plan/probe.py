"""One layout under study: MPCu from a chosen force, then MuJoCo and the learned model side by side.

This is the science behind the lab's interactive scene (paper, Figs. 3a and 5): a person picks
an initial action (a force for the towers; an end-effector push mapped to torques for the arms), MPCu
ascends the curiosity model from it, and both actions are judged twice: by MuJoCo (the truth) and by the
dynamics model's free-running prediction (what it believes). By default the ascent that starts at the
person's action is the only one (``restarts=1``), so what they chose and what MPCu chose are one path.
Any scene of the registry works here.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import torch

from mpcu.checks import NonFiniteError as NonFiniteError  # re-exported: the scene catches it from here
from mpcu.envs import Layout, make_env
from mpcu.envs.base import Env, Outcome
from mpcu.learn.models import M_POS, M_ROT, TrainedModels, to_model_state
from mpcu.learn.targets import curiosity_errors
from mpcu.plan.errormap import ErrorMap, error_map
from mpcu.plan.objectives import curiosity_objective, predicted_log_error
from mpcu.plan.planners import PLANNERS, CEMPlanner, GradientPlanner, Plan, Planner, gradient_budget, make_planner
from mpcu.sim import Simulator
from mpcu.state import CATEGORY, LINVEL, N_FEATURES, POS, RPY, FloatArray, matrix_to_rpy, rot6d_to_matrix


@dataclasses.dataclass(frozen=True, kw_only=True)
class ProbeConfig:
    """How the interactive scene searches from the dragged action."""

    planner: str = "gradient"
    """Registered planner name."""
    iterations: int = 8
    """Gradient steps per restart (``gradient``); rounds (``cem``). The budget is what ``restarts`` such
    ascents cost."""
    restarts: int = 1
    """Starts of the gradient ascent: the first is the dragged action, the rest the scene's random samples. With
    1 (the default) the answer is the ascent from the dragged action; with more, the best iterate of any
    start, which may come from another start than the person's (:attr:`Plan.best_restart`)."""
    step_size: float = 0.2
    """First gradient step, as a fraction of the action set's radius (``max_force`` for a push)."""
    seed: int = 0
    """Seed of the restarts and of the sampling planners."""

    def __post_init__(self) -> None:
        if self.planner not in PLANNERS:
            raise ValueError(f"unknown planner {self.planner!r}; choose one of {', '.join(PLANNERS)}")
        if not 1 <= self.iterations <= 512:
            raise ValueError(f"iterations must be in [1, 512], got {self.iterations}")
        if not 1 <= self.restarts <= 512:
            raise ValueError(f"restarts must be in [1, 512], got {self.restarts}")
        if not (math.isfinite(self.step_size) and 0.0 < self.step_size <= 2.0):
            raise ValueError(f"step_size must be in (0, 2], got {self.step_size}")

    def budget(self, cost: int) -> int:
        """Model transitions per plan for an objective of ``cost``: what ``restarts`` ascents of
        ``iterations`` steps spend (the sampling planners get the same)."""
        return gradient_budget(self.restarts, self.iterations, cost)

    def make_planner(self) -> Planner:
        """The planner these settings describe (gradient and cem take the iteration count as given)."""
        if self.planner == "gradient":
            # No warm start: restart 0 ascends from the person's action.
            return GradientPlanner(step_size=self.step_size, max_restarts=self.restarts,
                                   min_iterations=self.iterations, warm_start=0.0)
        if self.planner == "cem":
            return CEMPlanner(rounds=self.iterations)
        return make_planner(self.planner)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Trial:
    """One action from the probe's layout, as MuJoCo and the dynamics model see it."""

    action: FloatArray
    """``[H, A]`` the action (for the towers, ``[1, A]``: the force in newtons)."""
    true_states: FloatArray
    """``[T + 1, N, 13]`` MuJoCo's object states (layout of :mod:`mpcu.state`)."""
    predicted_states: FloatArray
    """``[T + 1, N, 13]`` the dynamics model's free-running prediction from the same start."""
    predicted_log_error: float
    """The curiosity objective's value: predicted ``log`` mean pose error over the scenario (one-step, or along the
    rollout: the models' ``curiosity_target``)."""
    actual_log_error: float
    """``log`` of that error measured on MuJoCo's trajectory (:func:`mpcu.learn.targets.curiosity_errors`)."""
    outcome: Outcome
    """What the scene measured: which objects moved, its events (batch of one)."""

    @property
    def interacted(self) -> bool:
        return bool(self.outcome.moved[0].any())

    @property
    def objects_moved(self) -> int:
        return int(self.outcome.moved[0].sum())

    def event(self, name: str) -> bool | None:
        """A scene event (``toppled``, ``contact``), or ``None`` where the scene has no such event."""
        flag = self.outcome.events.get(name)
        return None if flag is None else bool(flag[0])


def model_to_object_states(model_states: torch.Tensor, categories: tuple[int, ...]) -> FloatArray:
    """Model states ``[..., N, 15]`` back to object states ``[..., N, 13]`` (rotation via Gram-Schmidt)."""
    m = model_states.detach().double().numpy()
    out = np.zeros((*m.shape[:-1], N_FEATURES))
    out[..., POS] = m[..., M_POS]
    out[..., LINVEL] = m[..., 3:6]
    out[..., RPY] = matrix_to_rpy(rot6d_to_matrix(m[..., M_ROT]))
    out[..., 9:12] = m[..., 12:15]
    out[..., CATEGORY] = np.asarray(categories, dtype=float)
    return out


class Probe:
    """A layout, a pair of trained models and a MuJoCo simulator, ready for many questions.

    Not thread-safe: one caller at a time (the lab keeps one per browser session).
    """

    def __init__(self, env: Env | str, models: TrainedModels, layout: Layout, *, nthread: int = 1) -> None:
        """Args:
            env: the scene (or its registered name).
            models: a trained pair for that scene.
            layout: a batch of one layout.

        Raises:
            ValueError: the models were trained on another scene, or the layout is not one valid layout.
        """
        self.env = make_env(env) if isinstance(env, str) else env
        if models.env != self.env.name:
            raise ValueError(f"model was trained on {models.env}, not {self.env.name}")
        if len(layout) != 1:
            raise ValueError(f"a probe studies one layout, got {len(layout)}")
        self.env.validate_layout(layout)
        self.models = models
        self.layout = layout
        self.qpos, self.qvel = self.env.initial_qpos_qvel(layout)
        self.initial_states = self.env.object_states(self.qpos, self.qvel)[0]  # [N, 13]
        self.model_state = to_model_state(torch.from_numpy(self.initial_states).float())  # [N, 15]
        self._sim = Simulator(self.env, nthread=nthread)

    def close(self) -> None:
        self._sim.close()

    def __enter__(self) -> Probe:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def actuated_position(self) -> FloatArray:
        """``[3]`` where the scene's actuated body (the view hints') is at t = 0 (the ball's centre)."""
        data = mujoco.MjData(self.env.model)
        data.qpos[:] = self.qpos[0]
        mujoco.mj_kinematics(self.env.model, data)
        body = mujoco.mj_name2id(self.env.model, mujoco.mjtObj.mjOBJ_BODY, self.env.view.actuated_body)
        return np.asarray(data.xpos[body], dtype=float).copy()

    def clamp(self, action: FloatArray) -> FloatArray:
        """``action [H, A]`` projected onto the scene's action space."""
        projected = self.env.action_space.project(torch.from_numpy(np.asarray(action, dtype=float)[None]))
        return np.asarray(projected[0].numpy())

    def plan(self, action: FloatArray, config: ProbeConfig) -> Plan:
        """Search an action from ``action [H, A]`` with the curiosity objective (MPCu for ``gradient``).

        Raises:
            NonFiniteError: the curiosity model returned a non-finite score.
        """
        space = self.env.action_space
        objective = curiosity_objective(self.models, space, self.model_state)
        initial = torch.from_numpy(self.clamp(action)).float()
        generator = torch.Generator().manual_seed(config.seed)
        plan = config.make_planner().plan(objective, initial, space=space, budget=config.budget(objective.cost),
                                     generator=generator)
        scores = plan.iterate_scores
        if config.planner != "random" and not bool(torch.isfinite(scores).all()):
            raise NonFiniteError(f"the curiosity model returned a non-finite score ({float(scores[-1])})")
        if not bool(torch.isfinite(plan.action).all()):
            raise NonFiniteError("the planner produced a non-finite action")
        return plan

    def curiosity(self, actions: FloatArray) -> FloatArray:
        """The curiosity objective ``[B]`` (predicted log error) of actions ``[B, H, A]``."""
        with torch.no_grad():
            state = self.model_state.expand(len(actions), *self.model_state.shape)
            value = predicted_log_error(self.models, self.env.action_space, state,
                                        torch.from_numpy(np.asarray(actions)).float())
            return np.asarray(value.double().numpy())

    def predict(self, actions: FloatArray) -> FloatArray:
        """The dynamics model's free-running prediction ``[B, T + 1, N, 13]`` of actions ``[B, H, A]`` from the
        layout (object states; the first is the true start). The 3-D scene draws each iterate of an arm's
        ascent from it: the end effector's path the model expects.

        Raises:
            NonFiniteError: the dynamics model returned a non-finite state.
        """
        space = self.env.action_space
        action = torch.from_numpy(np.asarray(actions, dtype=float)).float()
        with torch.no_grad():
            predicted = self.models.dynamics.rollout(self.model_state.expand(len(action), *self.model_state.shape),
                                                     space.per_step(action))
        if not bool(torch.isfinite(predicted).all()):
            raise NonFiniteError("the dynamics model returned a non-finite state")
        return model_to_object_states(predicted, self.env.categories)

    def trials(self, actions: FloatArray) -> list[Trial]:
        """Simulate actions ``[B, H, A]`` in MuJoCo and predict them with the dynamics model.

        Raises:
            NonFiniteError: a model returned a non-finite value.
        """
        env = self.env
        space = env.action_space
        actions = space.project(torch.from_numpy(np.asarray(actions, dtype=float))).numpy()
        b = len(actions)
        rollouts = self._sim.run(np.repeat(self.qpos, b, 0), np.repeat(self.qvel, b, 0), actions)
        outcome = env.measure(rollouts.states, rollouts.qpos)
        action = torch.from_numpy(actions).float()
        true_model = to_model_state(torch.from_numpy(rollouts.states).float())  # [B, T+1, N, 15]
        with torch.no_grad():
            actual = torch.log(curiosity_errors(self.models, space, true_model, action))
        predicted_states = self.predict(actions)
        curiosity = self.curiosity(actions)
        if not bool(torch.isfinite(actual).all()):
            raise NonFiniteError("the dynamics model returned a non-finite state")
        if not np.all(np.isfinite(curiosity)):
            raise NonFiniteError("the curiosity model returned a non-finite value")
        return [
            Trial(
                action=actions[i], true_states=rollouts.states[i], predicted_states=predicted_states[i],
                predicted_log_error=float(curiosity[i]), actual_log_error=float(actual[i]),
                outcome=outcome.take(i),
            )
            for i in range(b)
        ]

    def error_map(self, *, centre_action: FloatArray | None = None,
                  resolution: tuple[int, int] = (24, 24)) -> ErrorMap:
        """Where the model is wrong from this layout: :func:`mpcu.plan.errormap.error_map` on the probe's simulator
        (``centre_action [H, A]``: a joint plane's origin, the person's action; ``resolution``: ``(n, m)`` cells)."""
        return error_map(self.env, self.models.dynamics, self.models.curiosity, self.layout,
                         centre_action=centre_action, resolution=resolution, simulator=self._sim)
