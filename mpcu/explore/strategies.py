"""Exploration strategies: how each round of ``mpcu explore`` picks one action per new layout.

Every strategy sees the same layouts, the same models (trained on the same budget) and, where it plans,
the same budget per decision in model transitions (:mod:`mpcu.plan.base`). They differ only in what they
score and how they search:

* ``random``: the scene's own sampler (uniform pushes; coloured-noise torques). The baseline.
* ``mpcu``: the paper's Model Predictive Curiosity: gradient ascent on the curiosity model's predicted
  log error (:func:`mpcu.plan.objectives.curiosity_objective`) from a random initial action.
* ``haber``: Haber et al. 2018 ("Learning to Play with Intrinsically-Motivated, Self-Aware Agents"): the
  same curiosity model scored on random candidates, one drawn with Boltzmann probabilities
  ``softmax(c / temperature)``, no gradients.
* ``disagreement``: Pathak et al. 2019 ("Self-Supervised Exploration via Disagreement"): an ensemble of
  dynamics models each rolled out over the scenario; the objective is the log of their variance (positions
  in object sizes, rotation features), ascended by gradient (the ``gradient`` planner's ascent, batched
  over the round's layouts: :func:`batched_ascent`). ``disagreement-icem``: the same objective searched by
  iCEM, as CEE-US (Sancaktar et al. 2022) does (the library's controller per layout, every layout's population
  scored in one call: :meth:`mpcu.plan.peers.ICEMPlanner.plan_batch`). The ensemble is rolled out as one
  stacked network (:func:`mpcu.learn.ensemble.stack`). Their default budget is 32 candidates' worth
  (:data:`ENSEMBLE_CANDIDATES`), the others' 256.
* ``progress`` (this lab's design): learning-progress curiosity (Kim et al. 2020's gamma-progress, with
  the previous round's models as the old model) mixed with random coverage. A ``mix`` share of the
  round's layouts gets random actions, which keeps free motion in the data (raw MPCu pushes at the
  tower at full force only, so a model trained on its data forgets rolling). The rest ascend
  ``c_prev(s, a) - c_now(s, a)``: the predicted drop of the log error since the last round, which is
  large where the model is learning and ~0 where it cannot (an unpredictable distractor errs as much
  before as after, so raw error draws MPCu to it and progress does not). Round 1 has no previous models
  yet: its curious share ascends the plain curiosity.
* ``local``: plain curiosity ascended only within a trust region (``radius``) around a random anchor action.
* ``privileged``: the privileged heuristic as a data collector, no model at all: the same ``mix`` share of
  random actions as ``progress`` (the same layouts, drawn the same way), the rest aimed at an object with the
  scene's true geometry and varied as the aimed test set's actions are
  (:func:`mpcu.plan.privileged.varied_aims`). It knows what the aimed test set asks and where the objects are,
  which no curiosity strategy does: the bar a learned strategy has to clear to be worth its models.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from mpcu.envs.actions import ActionSpace
from mpcu.envs.base import Env
from mpcu.learn.ensemble import Ensemble, stack
from mpcu.learn.models import M_POS, M_ROT, Dynamics, TrainedModels, row_scales, to_model_state
from mpcu.plan.base import CostedObjective, Objective, candidates_in
from mpcu.plan.objectives import curiosity_objective, predicted_log_error
from mpcu.plan.peers import ICEMPlanner
from mpcu.plan.planners import make_planner
from mpcu.plan.privileged import varied_aims

BASE_CANDIDATES = 256
"""A decision's default budget buys this many candidate scorings of the strategy's objective."""
ENSEMBLE_CANDIDATES = 32
"""The disagreement strategies' default: their objective costs ``E * T`` transitions (100 on a tower, against
1 for the curiosity model). Both search every layout of a round at once (the ensemble stacked, one batched model
call a step), and the cost is then the arithmetic: 32 candidates' worth (3,200 transitions a decision) takes
3-4 s a tower2d round of 300 layouts on one core (a run ~2 minutes); 256 candidates' worth would take 8x that."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Context:
    """What a strategy may use to choose a round's actions."""

    env: Env
    models: TrainedModels
    """The current models (trained on every scenario collected so far)."""
    previous: TrainedModels | None
    """The previous round's models (``progress``); ``None`` in round 1."""
    ensemble: tuple[Dynamics, ...]
    """The disagreement ensemble (member 0 is ``models.dynamics``); empty for other strategies."""
    budget: int | None
    """Model transitions per decision; ``None``: :data:`BASE_CANDIDATES` candidates' worth."""
    temperature: float
    mix: float
    radius: float = 0.3


@dataclasses.dataclass(frozen=True, kw_only=True)
class Choice:
    """A round's chosen actions and what choosing them cost."""

    action: np.ndarray[Any, np.dtype[np.float64]]
    """``[K, H, A]`` feasible actions."""
    evaluations: float
    """Mean model transitions per decision."""
    curious: np.ndarray[Any, np.dtype[np.bool_]]
    """``[K]`` which layouts got a searched (not random) action."""


def disagreement(ensemble: Ensemble, env: Env, states: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """Log of the ensemble's predicted-state variance over the whole scenario, ``[B]``, from states ``[B, N, 15]``
    under actions ``[B, H, A]``.

    Each member rolls its own prediction out over the scenario's ``T`` control steps (all members in one
    batched call a step: :func:`mpcu.learn.ensemble.stack`); the variance across members of every row's
    position (in the row's size) and 6-D rotation features is summed per row and averaged over rows and steps.
    Costs ``E * T`` transitions per candidate.
    """
    space = env.action_space
    scales = row_scales(ensemble.config)[:, None]
    trajs = ensemble.rollout(states, space.per_step(action))[:, :, 1:]  # [E, B, T, N, 15]
    features = torch.cat([trajs[..., M_POS] / scales, trajs[..., M_ROT]], dim=-1)
    # The (unbiased) variance over members in two passes: Tensor.var over the leading axis took 4x as long here.
    spread = ((features - features.mean(0)) ** 2).sum(0) / (len(ensemble) - 1)
    return torch.log(spread.sum(-1).mean((1, 2)) + 1e-8)


def disagreement_objective(ensemble: Ensemble, env: Env, model_state: torch.Tensor) -> CostedObjective:
    """:func:`disagreement` from one state ``[N, 15]`` as a planner's objective over actions ``[B, H, A]``."""

    def objective(action: torch.Tensor) -> torch.Tensor:
        return disagreement(ensemble, env, model_state.expand(action.shape[0], *model_state.shape), action)

    return CostedObjective(objective, cost=len(ensemble) * env.action_space.steps)


def batched_ascent(score: Callable[[torch.Tensor], torch.Tensor], space: ActionSpace, k: int, *, warm: int,
                   generator: torch.Generator, iterations: int = 8, step_size: float = 0.2,
                   decay: float = 0.8) -> torch.Tensor:
    """The ``gradient`` planner's ascent for ``k`` independent decisions at once, ``[k, H, A]``.

    ``score`` maps actions ``[k * m, H, A]``, decision-major (``m`` candidates of decision 0 first), to
    ``[k * m]``, each candidate scored from its decision's own state. Each decision scores ``warm`` samples,
    ascends from the best with the planner's normalised, decaying, projected steps
    (:class:`mpcu.plan.planners.GradientPlanner`, one restart) and keeps its best iterate. One batched
    model call per step instead of ``k`` plans: the disagreement objective rolls five models out over the
    scenario, and ``k`` separate plans took ~1 s each (300 a round: a tower2d run took 30 minutes).
    """
    pool = space.sample(k * warm, generator=generator)
    with torch.no_grad():
        pool_scores = score(pool).view(k, warm)
    best = pool.view(k, warm, space.horizon, space.dim)[torch.arange(k), pool_scores.argmax(1)]
    scale = space.scale
    u = (best / scale).clone().requires_grad_(True)
    keep, keep_score = best.clone(), torch.full((k,), -math.inf)
    step = step_size * space.radius
    with torch.enable_grad():
        for it in range(iterations):
            value = score(u * scale)
            better = value.detach() > keep_score
            keep[better], keep_score[better] = (u.detach() * scale)[better], value.detach()[better]
            if it + 1 == iterations:
                break
            (grad,) = torch.autograd.grad(value.sum(), u)
            with torch.no_grad():
                norm = grad.flatten(1).norm(dim=1).clamp_min(1e-12).view(-1, 1, 1)
                u.add_(step * grad / norm)
                u.copy_(space.project(u * scale) / scale)
            step *= decay
    return keep


def progress_objective(now: TrainedModels, previous: TrainedModels, env: Env,
                       model_state: torch.Tensor) -> CostedObjective:
    """Predicted learning progress ``c_prev(s, a) - c_now(s, a)`` (log error drop since the last round)."""
    space = env.action_space

    def objective(action: torch.Tensor) -> torch.Tensor:
        start = model_state.expand(action.shape[0], *model_state.shape)
        return predicted_log_error(previous, space, start, action) - predicted_log_error(now, space, start, action)

    return CostedObjective(objective, cost=2 * space.horizon)


def _budget(ctx: Context, objective: Objective) -> int:
    cost = objective.cost if isinstance(objective, CostedObjective) else 1
    base = ENSEMBLE_CANDIDATES if ctx.ensemble else BASE_CANDIDATES
    return ctx.budget if ctx.budget is not None else base * cost


def _plan(planner: str, ctx: Context, objective: Objective, generator: torch.Generator) -> tuple[torch.Tensor, int]:
    space = ctx.env.action_space
    initial = space.sample(1, generator=generator)[0]
    plan = make_planner(planner).plan(objective, initial, space=space, budget=_budget(ctx, objective),
                                      generator=generator)
    return plan.action.detach(), plan.evaluations


def _boltzmann(ctx: Context, objective: Objective, generator: torch.Generator) -> tuple[torch.Tensor, int]:
    space = ctx.env.action_space
    n = candidates_in(_budget(ctx, objective), objective)
    cands = space.sample(n, generator=generator)
    with torch.no_grad():
        scores = objective(cands).double()
    weights = torch.softmax(scores / ctx.temperature, dim=0)
    pick = int(torch.multinomial(weights, 1, generator=generator))
    return cands[pick], n * (objective.cost if isinstance(objective, CostedObjective) else 1)


LOCAL_STEPS = 8
"""Steps of the ``local`` strategy's trust-region ascent."""


def local_ascent(objective: Objective, anchor: torch.Tensor, space: ActionSpace, *, radius: float,
                 steps: int = LOCAL_STEPS) -> torch.Tensor:
    """Gradient ascent on ``objective`` within ``radius`` (a share of the action bound) of ``anchor [H, A]``.

    Normalised gradient steps of a quarter of the radius, each projected back onto the trust region and the
    action space: the anchor's kind of action (its direction, roughly its strength) is kept and moved to
    the most informative one nearby. Costs ``3 * (steps - 1) + 1`` candidates' transitions.
    """
    bound = torch.as_tensor(space.scale, dtype=torch.float32)
    reach = radius * bound
    action = anchor.float().clone()
    for _ in range(steps - 1):
        current = action.detach().requires_grad_(True)
        (grad,) = torch.autograd.grad(objective(current[None]).sum(), current)
        unit = grad / grad.norm().clamp_min(1e-12) * math.sqrt(grad.numel())
        stepped = current.detach() + 0.25 * reach * unit
        offset = stepped - anchor.float()
        # The trust region is a ball of ``radius`` in bound units around the anchor.
        size = (offset / bound).norm() / (radius * math.sqrt(space.horizon))
        offset = offset / size.clamp_min(1.0)
        action = space.project((anchor.float() + offset)[None])[0]
    return action.detach()


def choose(strategy: str, ctx: Context, layout: Any, *, generator: torch.Generator) -> Choice:
    """One action per layout of ``layout`` (``K`` layouts) with ``strategy`` (the module docstring).

    Raises:
        ValueError: an unknown strategy, or a strategy missing the models it needs.
    """
    env, space = ctx.env, ctx.env.action_space
    qpos, qvel = env.initial_qpos_qvel(layout)
    states = to_model_state(torch.from_numpy(env.object_states(qpos, qvel)).float())
    k = len(layout)
    randoms = space.sample(k, generator=generator, dtype=torch.float64).numpy()
    if strategy == "random":
        return Choice(action=randoms, evaluations=0.0, curious=np.zeros(k, dtype=bool))
    if strategy in ("disagreement", "disagreement-icem") and len(ctx.ensemble) < 2:
        raise ValueError(f"strategy {strategy} needs an ensemble of at least 2 dynamics models")
    curious = np.ones(k, dtype=bool)
    if strategy in ("progress", "privileged"):
        n_random = round(ctx.mix * k)
        curious[torch.randperm(k, generator=generator)[:n_random].numpy()] = False
    if strategy == "privileged":
        rng = np.random.default_rng(int(torch.randint(0, 2**62, (1,), generator=generator)))
        aimed = np.flatnonzero(curious)
        actions = randoms.copy()
        if aimed.size:
            actions[aimed] = varied_aims(env, layout.take(aimed), randoms[aimed], rng)
        return Choice(action=actions, evaluations=0.0, curious=curious)
    actions = randoms.copy()
    evaluations = 0
    if strategy in ("disagreement", "disagreement-icem"):
        ensemble = stack(ctx.ensemble)
        sized = disagreement_objective(ensemble, env, states[0])
        n = candidates_in(_budget(ctx, sized), sized)

        def score(action: torch.Tensor) -> torch.Tensor:
            return disagreement(ensemble, env, states.repeat_interleave(action.shape[0] // k, 0), action)

        if strategy == "disagreement-icem":
            # What one iCEM plan per layout draws from the generator (its start, its noise's seed), in that order.
            starts, seeds = [], []
            for _ in range(k):
                starts.append(space.sample(1, generator=generator)[0])
                seeds.append(int(torch.randint(0, 2**62, (1,), generator=generator)))
            chosen, scored = ICEMPlanner().plan_batch(score, torch.stack(starts), space=space, candidates=n,
                                                      seeds=seeds)
            actions = space.project(chosen.double()).numpy()
            return Choice(action=actions, evaluations=float(scored * sized.cost), curious=curious)
        iterations = min(8, max(1, (n + 1) // 3))  # an ascent of i steps costs 3 (i - 1) + 1 candidates' worth
        ascent = 3 * (iterations - 1) + 1
        warm = max(1, n - ascent)  # the rest scores warm-start samples
        chosen = batched_ascent(score, space, k, warm=warm, generator=generator, iterations=iterations)
        actions = space.project(chosen.double()).numpy()
        return Choice(action=actions, evaluations=float((warm + ascent) * sized.cost), curious=curious)
    for i in np.flatnonzero(curious):
        state = states[i]
        if strategy == "mpcu":
            action, spent = _plan("gradient", ctx, curiosity_objective(ctx.models, space, state), generator)
        elif strategy == "haber":
            action, spent = _boltzmann(ctx, curiosity_objective(ctx.models, space, state), generator)
        elif strategy == "local":
            objective = curiosity_objective(ctx.models, space, state)
            action = local_ascent(objective, torch.from_numpy(randoms[i]).float(), space, radius=ctx.radius)
            spent = (3 * (LOCAL_STEPS - 1) + 1) * objective.cost
        elif strategy == "progress":
            objective = (curiosity_objective(ctx.models, space, state) if ctx.previous is None
                         else progress_objective(ctx.models, ctx.previous, env, state))
            action, spent = _plan("gradient", ctx, objective, generator)
        else:
            raise ValueError(f"unknown strategy {strategy!r}")
        actions[i] = action.double().numpy()
        evaluations += spent
    actions = space.project(torch.from_numpy(actions)).numpy()
    return Choice(action=actions, evaluations=evaluations / k if k else math.nan, curious=curious)
