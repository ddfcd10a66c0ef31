"""One layout under study: MPCu from a chosen force, then MuJoCo and the learned model side by side.

This is the science behind the lab's interactive scene (paper, Figs. 3a and 5): a person picks
an initial force, MPCu ascends the curiosity model from it, and both forces are judged twice:
by MuJoCo (the truth) and by the dynamics model's free-running prediction (what it believes).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from mpcu.checks import NonFiniteError as NonFiniteError  # re-exported: the scene catches it from here
from mpcu.envs import Layout, make_env, project_to_ball
from mpcu.envs.base import Env
from mpcu.evaluate import Outcome, outcome_of
from mpcu.models import M_POS, M_ROT, TrainedModels, to_model_state
from mpcu.objectives import curiosity_objective
from mpcu.planners import PLANNERS, CEMPlanner, GradientPlanner, Plan, Planner, make_planner
from mpcu.sim import Simulator
from mpcu.state import CATEGORY, LINVEL, N_FEATURES, POS, RPY, FloatArray, matrix_to_rpy, rot6d_to_matrix
from mpcu.train import scenario_errors


@dataclasses.dataclass(frozen=True, kw_only=True)
class ProbeConfig:
    """How the interactive scene searches from the dragged force."""

    planner: str = "gradient"
    """Registered planner name."""
    iterations: int = 8
    """Gradient steps per restart (``gradient``); rounds (``cem``). The budget is ``iterations * restarts``."""
    restarts: int = 32
    """Starts of the gradient ascent: the first is the dragged force, the rest uniform in the ball."""
    step_size: float = 0.2
    """First gradient step, as a fraction of ``max_force``."""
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

    @property
    def budget(self) -> int:
        """Model evaluations per plan."""
        return self.iterations * self.restarts

    def make_planner(self) -> Planner:
        """The planner these settings describe (gradient and cem take the iteration count as given)."""
        if self.planner == "gradient":
            return GradientPlanner(step_size=self.step_size, max_restarts=self.restarts,
                                   min_iterations=self.iterations)
        if self.planner == "cem":
            return CEMPlanner(rounds=self.iterations)
        return make_planner(self.planner)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Trial:
    """One force from the probe's layout, as MuJoCo and the dynamics model see it."""

    force: FloatArray
    """``[A]`` the force, newtons."""
    true_states: FloatArray
    """``[T + 1, N, 13]`` MuJoCo's object states (layout of :mod:`mpcu.state`)."""
    predicted_states: FloatArray
    """``[T + 1, N, 13]`` the dynamics model's free-running prediction from the same start."""
    predicted_log_error: float
    """The curiosity model's value: predicted ``log`` mean one-step pose error."""
    actual_log_error: float
    """``log`` of the dynamics model's actual mean one-step pose error on MuJoCo's trajectory."""
    outcome: Outcome
    """Which boxes moved and whether the tower toppled (batch of one)."""

    @property
    def interacted(self) -> bool:
        return bool(self.outcome.moved[0].any())

    @property
    def boxes_moved(self) -> int:
        return int(self.outcome.moved[0].sum())

    @property
    def toppled(self) -> bool:
        return bool(self.outcome.toppled[0])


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
    def ball_centre(self) -> FloatArray:
        """``[3]`` where the force acts at t = 0."""
        return np.asarray(self.initial_states[0, POS], dtype=float)

    def clamp(self, force: FloatArray) -> FloatArray:
        """``force [A]`` projected onto ``|f| <= max_force``."""
        return np.asarray(project_to_ball(np.asarray(force, dtype=float)[None], self.env.max_force)[0])

    def plan(self, force: FloatArray, config: ProbeConfig) -> Plan:
        """Search a force from ``force [A]`` with the curiosity objective (MPCu for ``gradient``).

        Raises:
            NonFiniteError: the curiosity model returned a non-finite score.
        """
        objective = curiosity_objective(self.models, self.model_state)
        initial = torch.from_numpy(self.clamp(force)[None]).float()
        generator = torch.Generator().manual_seed(config.seed)
        plan = config.make_planner().plan(objective, initial, max_norm=self.env.max_force, budget=config.budget,
                                          generator=generator)
        scores = plan.iterate_scores
        if config.planner != "random" and not bool(torch.isfinite(scores).all()):
            raise NonFiniteError(f"the curiosity model returned a non-finite score ({float(scores[-1])})")
        if not bool(torch.isfinite(plan.action).all()):
            raise NonFiniteError("the planner produced a non-finite force")
        return plan

    def curiosity(self, forces: FloatArray) -> FloatArray:
        """Predicted log error ``[B]`` of forces ``[B, A]``."""
        with torch.no_grad():
            state = self.model_state.expand(len(forces), *self.model_state.shape)
            return self.models.curiosity.log_loss(state, torch.from_numpy(np.asarray(forces)).float()).double().numpy()

    def trials(self, forces: FloatArray) -> list[Trial]:
        """Simulate forces ``[B, A]`` in MuJoCo and predict them with the dynamics model.

        Raises:
            NonFiniteError: a model returned a non-finite value.
        """
        env = self.env
        forces = project_to_ball(np.asarray(forces, dtype=float), env.max_force)
        b = len(forces)
        rollouts = self._sim.run(np.repeat(self.qpos, b, 0), np.repeat(self.qvel, b, 0), forces)
        outcome = outcome_of(env, rollouts)
        action = torch.from_numpy(forces).float()
        true_model = to_model_state(torch.from_numpy(rollouts.states).float())  # [B, T+1, N, 15]
        per_step = (torch.arange(env.n_control_steps) < env.push_control_steps).float()[None, :, None] * action[:, None]
        with torch.no_grad():
            predicted = self.models.dynamics.rollout(self.model_state.expand(b, *self.model_state.shape), per_step)
            actual = torch.log(scenario_errors(self.models.dynamics, true_model, action, env.push_control_steps))
        curiosity = self.curiosity(forces)
        if not (bool(torch.isfinite(predicted).all()) and bool(torch.isfinite(actual).all())):
            raise NonFiniteError("the dynamics model returned a non-finite state")
        if not np.all(np.isfinite(curiosity)):
            raise NonFiniteError("the curiosity model returned a non-finite value")
        predicted_states = model_to_object_states(predicted, env.categories)
        return [
            Trial(
                force=forces[i], true_states=rollouts.states[i], predicted_states=predicted_states[i],
                predicted_log_error=float(curiosity[i]), actual_log_error=float(actual[i]),
                outcome=Outcome(displacement=outcome.displacement[i : i + 1], moved=outcome.moved[i : i + 1],
                                toppled=outcome.toppled[i : i + 1]),
            )
            for i in range(b)
        ]
