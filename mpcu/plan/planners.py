"""Action selection: planners that search actions to maximise a differentiable objective.

One contract for all: ``plan(objective, initial, space=..., budget=..., generator=...) -> Plan``.
An objective maps actions ``[B, H, A]`` to scores ``[B]`` (higher is better; goal-reaching MPC
passes the negated distance). Actions live in the scene's :class:`~mpcu.envs.base.ActionSpace`
(a norm ball per step for a force, a box for torques), which also samples and projects them.

* ``gradient``: MPCu, gradient ascent by backpropagation into the action, with restarts and
  projection (the paper's method).
* ``random``: one uniform action (the exploration baseline; uses no model).
* ``sampling``: best of N uniform actions (Haber et al. 2018, "Learning to Play with
  Intrinsically-Motivated Self-Aware Agents").
* ``cem``: the cross-entropy method.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Protocol

import torch

from mpcu.envs.actions import ActionSpace

Objective = Callable[[torch.Tensor], torch.Tensor]


@dataclasses.dataclass(frozen=True, kw_only=True)
class Plan:
    """A planner's answer."""

    action: torch.Tensor
    """``[H, A]`` the chosen action."""
    score: float
    """Objective value of ``action``."""
    iterates: torch.Tensor
    """``[K, H, A]`` the search path that produced ``action`` (for a viewer to animate)."""
    iterate_scores: torch.Tensor
    """``[K]`` objective value at each iterate."""
    evaluations: int
    """Objective evaluations spent (one per action scored)."""
    all_iterates: torch.Tensor | None = None
    """``[K, R, H, A]`` every iterate of every restart (``gradient`` only)."""
    all_scores: torch.Tensor | None = None
    """``[K, R]`` objective value of every iterate of every restart (``gradient`` only)."""
    best_restart: int = 0
    """The restart that produced ``action`` (restart 0 starts at ``initial``)."""


class Planner(Protocol):
    @property
    def name(self) -> str: ...

    def plan(
        self, objective: Objective, initial: torch.Tensor, *, space: ActionSpace, budget: int,
        generator: torch.Generator,
    ) -> Plan:
        """Search ``[H, A]`` actions of ``space`` from ``initial [H, A]`` within ``budget`` evaluations."""
        ...


@dataclasses.dataclass(frozen=True, kw_only=True)
class GradientPlanner:
    """MPCu: projected gradient ascent on the objective, from several starts.

    Each step moves every start along its normalised gradient by a step that decays
    geometrically, then projects back onto the action space. Normalising makes the step
    independent of the curiosity model's scale; the decay lets the last iterates settle on an
    optimum, including one on the boundary (where Adam plus projection oscillates). The ascent
    works in the space's natural units (actions divided by ``space.scale``), and a step is a
    fraction of the whole set's radius (``space.radius``: 1 for one push, ``sqrt(H * A)`` for a
    torque box), so one step size means the same in every scene. Restart 0 starts at ``initial``
    (the pre-MPCu action); the others are the space's random samples. The budget is split as
    ``restarts x iterations``; the best iterate seen wins.
    """

    name: str = "gradient"
    step_size: float = 0.2
    """First step, as a fraction of the action set's radius."""
    decay: float = 0.8
    """Each step is this fraction of the one before in an 8-iteration ascent; a longer ascent decays
    by the same total (``decay ** 7`` from first step to last) in smaller factors, so a larger budget
    buys a longer path, not a shorter one."""
    max_restarts: int = 32
    """Most restarts; fewer when the budget is small. Many short ascents beat few long ones:
    in tower3d the tower subtends a narrow cone of directions, and a start outside it sees a
    flat, uninformative landscape (8 x 32 reached 0.86 interaction, 32 x 8 reached 0.995)."""
    min_iterations: int = 8
    """Fewest ascent iterations per restart: the budget buys restarts only past this."""

    def plan(
        self, objective: Objective, initial: torch.Tensor, *, space: ActionSpace, budget: int,
        generator: torch.Generator,
    ) -> Plan:
        restarts = max(1, min(self.max_restarts, budget // self.min_iterations))
        iterations = max(1, budget // restarts)
        starts = torch.cat([initial[None].float(), space.sample(restarts - 1, generator=generator)])
        scale = space.scale
        u = (space.project(starts) / scale).clone().requires_grad_(True)
        path, scores = [], []
        step = self.step_size * space.radius
        factor = self.decay ** (7 / max(iterations - 1, 7))
        with torch.enable_grad():
            for k in range(iterations):
                score = objective(u * scale)
                path.append(u.detach() * scale)
                scores.append(score.detach())
                if k + 1 == iterations:
                    break
                (grad,) = torch.autograd.grad(score.sum(), u)
                with torch.no_grad():
                    norm = grad.flatten(1).norm(dim=1).clamp_min(1e-12).view(-1, *([1] * (grad.dim() - 1)))
                    u.add_(step * grad / norm)
                    u.copy_(space.project(u * scale) / scale)
                step *= factor
        all_scores = torch.stack(scores)  # [K, R]
        flat = int(torch.argmax(all_scores))
        k_best, r_best = divmod(flat, restarts)
        every = torch.stack(path)  # [K, R, H, A]
        return Plan(
            action=every[k_best, r_best].clone(), score=float(all_scores[k_best, r_best]),
            iterates=every[:, r_best], iterate_scores=all_scores[:, r_best],
            evaluations=restarts * iterations, all_iterates=every, all_scores=all_scores, best_restart=r_best,
        )


@dataclasses.dataclass(frozen=True, kw_only=True)
class RandomPlanner:
    """One random action from the space's sampler; scores nothing (0 model evaluations)."""

    name: str = "random"

    def plan(
        self, objective: Objective, initial: torch.Tensor, *, space: ActionSpace, budget: int,
        generator: torch.Generator,
    ) -> Plan:
        action = space.sample(1, generator=generator)
        return Plan(action=action[0], score=math.nan, iterates=action, iterate_scores=torch.full((1,), math.nan),
                    evaluations=0)


@dataclasses.dataclass(frozen=True, kw_only=True)
class SamplingPlanner:
    """Best of ``budget`` random actions from the space's sampler (the initial action among them)."""

    name: str = "sampling"

    def plan(
        self, objective: Objective, initial: torch.Tensor, *, space: ActionSpace, budget: int,
        generator: torch.Generator,
    ) -> Plan:
        cands = space.project(torch.cat([initial[None].float(), space.sample(budget - 1, generator=generator)]))
        with torch.no_grad():
            scores = objective(cands)
        best = int(torch.argmax(scores))
        return Plan(action=cands[best].clone(), score=float(scores[best]), iterates=cands[best][None],
                    iterate_scores=scores[best][None], evaluations=budget)


@dataclasses.dataclass(frozen=True, kw_only=True)
class CEMPlanner:
    """Cross-entropy method: refit a Gaussian to the elite fraction, a few rounds."""

    name: str = "cem"
    rounds: int = 4
    """Refits of the sampling distribution."""
    elite_fraction: float = 0.1
    """Share of each population that refits the distribution."""

    def plan(
        self, objective: Objective, initial: torch.Tensor, *, space: ActionSpace, budget: int,
        generator: torch.Generator,
    ) -> Plan:
        rounds = max(1, min(self.rounds, budget // 8))
        pop = max(1, budget // rounds)
        n_elite = max(1, round(pop * self.elite_fraction))
        initial = initial.float()
        mean = space.project(initial).clone()
        scale = space.scale.expand_as(initial)
        std = scale / 2
        best_a, best_s = mean.clone(), -math.inf
        path, path_scores = [], []
        with torch.no_grad():
            for _ in range(rounds):
                noise = torch.randn((pop, *initial.shape), generator=generator)
                cands = space.project(mean + std * noise)
                scores = objective(cands)
                elite = cands[torch.topk(scores, n_elite).indices]
                mean, std = elite.mean(0), elite.std(0, unbiased=False) + 1e-3 * scale
                top = int(torch.argmax(scores))
                if float(scores[top]) > best_s:
                    best_a, best_s = cands[top].clone(), float(scores[top])
                path.append(best_a.clone())
                path_scores.append(best_s)
        return Plan(action=best_a, score=best_s, iterates=torch.stack(path), iterate_scores=torch.tensor(path_scores),
                    evaluations=rounds * pop)


PLANNERS: dict[str, Planner] = {
    p.name: p for p in (GradientPlanner(), RandomPlanner(), SamplingPlanner(), CEMPlanner())
}


def make_planner(name: str) -> Planner:
    """The registered planner ``name``.

    Raises:
        ValueError: unknown name; the message lists the registered ones.
    """
    if name not in PLANNERS:
        raise ValueError(f"unknown planner {name!r}; choose one of {', '.join(PLANNERS)}")
    return PLANNERS[name]
