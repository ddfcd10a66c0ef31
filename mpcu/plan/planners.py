"""Action selection: planners that search actions to maximise a differentiable objective.

One contract for all: ``plan(objective, initial, space=..., budget=..., generator=...) -> Plan``.
An objective maps actions ``[B, H, A]`` to scores ``[B]`` (higher is better; goal-reaching MPC
passes the negated distance). Actions live in the scene's :class:`~mpcu.envs.base.ActionSpace`
(a norm ball per step for a force, a box for torques), which also samples and projects them.

**Budget convention** (every planner, every table): an *evaluation* is one learned-model
transition. Scoring one candidate costs the objective's :attr:`CostedObjective.cost` (MPCu's
curiosity over ``H`` action steps costs ``H``: a 20-step torque rollout costs 20; a tower push
costs 1), and a backward pass counts as two forwards, so one gradient step of one candidate costs
``3 * cost``. ``budget`` and :attr:`Plan.evaluations` are in these units. A plain callable costs 1.

* ``gradient``: MPCu, projected gradient ascent by backpropagation into the action, from a sampled
  warm start (GradCEM / CEM-GD style), with restarts (the paper's method).
* ``random``: one action from the space's sampler (the exploration baseline; uses no model).
* ``sampling``: best of N samples (Haber et al. 2018, "Learning to Play with Intrinsically-Motivated
  Self-Aware Agents").
* ``cem``: the cross-entropy method.
* ``mppi``: model predictive path integral control, from the ``pytorch-mppi`` library.
* ``icem``: the improved cross-entropy method (Pinneri et al. 2020), from the ``pytorch-icem`` library.

``mppi`` and ``icem`` live in :mod:`mpcu.plan.peers` and need the optional extra ``mpcu-lab[peers]``;
the contract (:class:`CostedObjective`, :class:`Plan`, :class:`Planner`, the budget helpers) lives in
:mod:`mpcu.plan.base` and is re-exported here.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from mpcu.envs.actions import ActionSpace
from mpcu.plan.base import (
    DEFAULT_CANDIDATES,
    CostedObjective,
    Objective,
    Plan,
    Planner,
    candidates_in,
    cost_of,
    default_budget,
    gradient_budget,
)
from mpcu.plan.names import PLANNER_NAMES
from mpcu.plan.peers import ICEMPlanner, MPPIPlanner


@dataclasses.dataclass(frozen=True, kw_only=True)
class GradientPlanner:
    """MPCu: projected gradient ascent on the objective, from several starts.

    Each step moves every start along its normalised gradient by a step that decays
    geometrically, then projects back onto the action space. Normalising makes the step
    independent of the curiosity model's scale; the decay lets the last iterates settle on an
    optimum, including one on the boundary (where Adam plus projection oscillates). The ascent
    works in the space's natural units (actions divided by ``space.scale``), and a step is a
    fraction of the whole set's radius (``space.radius``: 1 for one push, ``sqrt(H * A)`` for a
    torque box), so one step size means the same in every scene.

    Starts: with ``warm_start > 0`` that share of the budget scores samples of the space (the
    initial action among them) and the best ones start the ascents (GradCEM, Bharadhwaj et al.
    2020; CEM-GD, Huang et al. 2021); without it, restart 0 starts at ``initial`` (the pre-MPCu
    action) and the others at the space's random samples. The rest of the budget is split as
    ``restarts x iterations`` (one step costs a forward and a backward); the best iterate wins.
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
    warm_start: float = 0.25
    """Share of the budget spent scoring samples whose best start the ascents (0: no warm start)."""

    def plan(
        self, objective: Objective, initial: torch.Tensor, *, space: ActionSpace, budget: int,
        generator: torch.Generator,
    ) -> Plan:
        cost = cost_of(objective)
        n = candidates_in(budget, objective)
        n_warm = int(self.warm_start * n)
        per_ascent = 3 * self.min_iterations - 2
        restarts = max(1, min(self.max_restarts, (n - n_warm) // per_ascent))
        if n_warm <= restarts:  # too small a budget to choose starts from: ascend from initial and samples
            n_warm = 0
            restarts = max(1, min(self.max_restarts, n // per_ascent))
        iterations = max(1, ((n - n_warm) // restarts + 2) // 3)
        initial = space.project(initial[None].float())
        if n_warm:
            pool = torch.cat([initial, space.sample(n_warm - 1, generator=generator)])
            with torch.no_grad():
                pool_scores = objective(pool)
            starts = pool[torch.topk(pool_scores, restarts).indices]
        else:
            starts = torch.cat([initial, space.sample(restarts - 1, generator=generator)])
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
            evaluations=cost * n_warm + gradient_budget(restarts, iterations, cost),
            all_iterates=every, all_scores=all_scores, best_restart=r_best,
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
    """Best of the samples the budget buys from the space's sampler (the initial action among them)."""

    name: str = "sampling"

    def plan(
        self, objective: Objective, initial: torch.Tensor, *, space: ActionSpace, budget: int,
        generator: torch.Generator,
    ) -> Plan:
        n = candidates_in(budget, objective)
        cands = space.project(torch.cat([initial[None].float(), space.sample(n - 1, generator=generator)]))
        with torch.no_grad():
            scores = objective(cands)
        best = int(torch.argmax(scores))
        return Plan(action=cands[best].clone(), score=float(scores[best]), iterates=cands[best][None],
                    iterate_scores=scores[best][None], evaluations=n * cost_of(objective))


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
        n = candidates_in(budget, objective)
        rounds = max(1, min(self.rounds, n // 8))
        pop = max(1, n // rounds)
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
                    evaluations=rounds * pop * cost_of(objective))


PLANNERS: dict[str, Planner] = {
    p.name: p
    for p in (GradientPlanner(), RandomPlanner(), SamplingPlanner(), CEMPlanner(), MPPIPlanner(), ICEMPlanner())
}
if tuple(PLANNERS) != PLANNER_NAMES:  # the names the CLI offers before it imports any planner
    raise ImportError(f"mpcu.plan.names.PLANNER_NAMES {PLANNER_NAMES} must list the planners {tuple(PLANNERS)}")


def make_planner(name: str) -> Planner:
    """The registered planner ``name``.

    Raises:
        ValueError: unknown name; the message lists the registered ones.
    """
    if name not in PLANNERS:
        raise ValueError(f"unknown planner {name!r}; choose one of {', '.join(PLANNERS)}")
    return PLANNERS[name]


__all__ = [
    "DEFAULT_CANDIDATES",
    "PLANNERS",
    "CEMPlanner",
    "CostedObjective",
    "GradientPlanner",
    "ICEMPlanner",
    "MPPIPlanner",
    "Objective",
    "Plan",
    "Planner",
    "RandomPlanner",
    "SamplingPlanner",
    "candidates_in",
    "cost_of",
    "default_budget",
    "gradient_budget",
    "make_planner",
]
