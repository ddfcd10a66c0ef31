"""Planners (mpcu.plan.planners) on closed-form objectives, every planner, in ball and box action spaces."""

from __future__ import annotations

import math

import pytest
import torch

from mpcu.envs import ENV_NAMES, ActionSpace, make_env
from mpcu.plan.planners import (
    PLANNERS,
    CostedObjective,
    GradientPlanner,
    Objective,
    Plan,
    Planner,
    default_budget,
    gradient_budget,
    make_planner,
)

SEARCHING = sorted(name for name in PLANNERS if name != "random")
ACTION_DIMS = sorted({make_env(n).action_space.dim for n in ENV_NAMES if make_env(n).action_space.shape == "ball"})
MAX_NORM = 30.0
BUDGET = 1024
TARGETS = 6

# Largest distance to the optimum, as a fraction of MAX_NORM, at BUDGET evaluations from the centre.
# Measured over 30 random targets per case (planners as of this suite): gradient <= 0.009 / 0.019
# inside the ball (2-D / 3-D) and <= 0.005 / 0.063 on the sphere; cem <= 0.01 inside, 0.02 on the
# sphere; sampling (best of N uniform, spacing ~N^(-1/A)) <= 0.06 / 0.14 in 2-D, 0.15 / 0.28 in 3-D.
# On the TARGETS fixed targets here gradient stays <= 0.02 everywhere. Its 3-D outliers on the sphere
# come from projected Adam (per-coordinate steps, then projection), not from the budget: normalised
# projected gradient steps of decaying size reach ~1e-4 on the same targets.
# The peers, measured the same way with their tuned settings: icem <= 1e-4 / 4e-4 inside and 1e-4 / 0.003 on
# the sphere; mppi <= 0.060 / 0.400 inside and 5e-4 / 0.013 on the sphere. MPPI's exploration noise is fixed
# (tuned on the learned objective to the whole bound) and its temperature makes the update nearly best-of-
# samples, so inside the 3-D ball it is as coarse as sampling: that is MPPI as configured, not a budget bug.
TOLERANCE = {"gradient": {2: 0.03, 3: 0.03}, "cem": {2: 0.05, 3: 0.05}, "sampling": {2: 0.2, 3: 0.4},
             "mppi": {2: 0.1, 3: 0.5}, "icem": {2: 0.02, 3: 0.02}}


class CountingObjective:
    """``score = -|a - target|^2`` summed over the horizon; counts the actions it scores, forward and backward."""

    def __init__(self, target: torch.Tensor, cost: int = 1) -> None:
        self.target = target
        self.cost = cost
        self.evaluations = 0
        self.backwards = 0

    def __call__(self, action: torch.Tensor) -> torch.Tensor:
        self.evaluations += action.shape[0]
        score = -(action - self.target).square().sum(dim=(-2, -1))
        if score.requires_grad:
            n = action.shape[0]

            def count(grad: torch.Tensor) -> None:
                self.backwards += n

            score.register_hook(count)  # type: ignore[no-untyped-call]
        return score

    @property
    def transitions(self) -> int:
        """The budget convention: a forward costs ``cost`` per candidate, a backward twice that."""
        return self.cost * (self.evaluations + 2 * self.backwards)

    def costed(self) -> CostedObjective:
        return CostedObjective(self, cost=self.cost)


def _targets(action_dim: int, radius: float) -> torch.Tensor:
    """``TARGETS`` fixed targets ``[TARGETS, 1, A]`` at ``radius`` from the origin."""
    direction = torch.randn(TARGETS, 1, action_dim, generator=torch.Generator().manual_seed(123))
    targets: torch.Tensor = direction / direction.norm(dim=-1, keepdim=True) * radius
    return targets


def ball(horizon: int, dim: int) -> ActionSpace:
    """``horizon`` steps, each in the ball of radius ``MAX_NORM``."""
    return ActionSpace(horizon=horizon, dim=dim, hold=1, steps=horizon, shape="ball", limit=(MAX_NORM,),
                       names=tuple(f"f{i}" for i in range(dim)), unit="N")


def box(horizon: int, limits: tuple[float, ...]) -> ActionSpace:
    """``horizon`` steps of torques within ``limits``."""
    return ActionSpace(horizon=horizon, dim=len(limits), hold=1, steps=horizon, shape="box", limit=limits,
                       names=tuple(f"j{i}" for i in range(len(limits))), unit="N m", noise_beta=2.0, noise_scale=0.5)


def _plan(name: str | Planner, objective: Objective, initial: torch.Tensor, *, budget: int = BUDGET, seed: int = 0,
          space: ActionSpace | None = None) -> Plan:
    space = space or ball(initial.shape[0], initial.shape[1])
    planner = make_planner(name) if isinstance(name, str) else name
    return planner.plan(objective, initial, space=space, budget=budget, generator=torch.Generator().manual_seed(seed))


NO_WARM = GradientPlanner(warm_start=0.0)


def test_registry_and_unknown_planner() -> None:
    assert {"gradient", "random", "sampling", "cem", "mppi", "icem"} <= set(PLANNERS)
    for name, planner in PLANNERS.items():
        assert planner.name == name
    with pytest.raises(ValueError, match="gradient"):
        make_planner("no-such-planner")


@pytest.mark.parametrize("action_dim", ACTION_DIMS)
@pytest.mark.parametrize("name", SEARCHING)
def test_finds_interior_optimum(name: str, action_dim: int) -> None:
    errors = []
    for i, target in enumerate(_targets(action_dim, 0.6 * MAX_NORM)):
        initial = torch.zeros_like(target)  # 0.6 x MAX_NORM away: a planner that stays put fails
        plan = _plan(name, CountingObjective(target), initial, seed=i)
        errors.append(float((plan.action - target).norm()) / MAX_NORM)
    assert max(errors) < TOLERANCE[name][action_dim], errors


@pytest.mark.parametrize("action_dim", ACTION_DIMS)
@pytest.mark.parametrize("name", SEARCHING)
def test_finds_projection_of_exterior_optimum(name: str, action_dim: int) -> None:
    errors = []
    for i, target in enumerate(_targets(action_dim, 1.6 * MAX_NORM)):
        optimum = target / target.norm() * MAX_NORM  # the constrained optimum: projection onto the sphere
        initial = torch.zeros_like(target)
        plan = _plan(name, CountingObjective(target), initial, seed=i)
        errors.append(float((plan.action - optimum).norm()) / MAX_NORM)
    assert max(errors) < TOLERANCE[name][action_dim], errors


@pytest.mark.parametrize("horizon", [1, 3])
@pytest.mark.parametrize("initial_scale", [0.0, 0.5, 2.0])
@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_plans_stay_in_the_ball(name: str, initial_scale: float, horizon: int) -> None:
    # The objective rewards sheer norm (the trap of a raw loss predictor), so every planner presses
    # against the constraint; an initial action outside the ball must not leak through either.
    push = torch.tensor([1.0, -2.0, 0.5]).repeat(horizon, 1)

    def objective(action: torch.Tensor) -> torch.Tensor:
        return (action * push).sum(dim=(-2, -1)) + 0.01 * (action**2).sum(dim=(-2, -1))

    initial = push / push.norm(dim=-1, keepdim=True) * MAX_NORM * initial_scale
    plan = _plan(name, objective, initial, budget=128)
    limit = MAX_NORM * (1 + 1e-5)
    assert plan.action.shape == (horizon, 3)
    assert (plan.action.norm(dim=-1) <= limit).all(), plan.action.norm(dim=-1)
    assert (plan.iterates.norm(dim=-1) <= limit).all()
    if name != "random":
        assert plan.score == pytest.approx(float(objective(plan.action[None])[0]), rel=1e-5)


@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_same_generator_seed_same_plan(name: str) -> None:
    target = torch.tensor([[3.0, -7.0, 12.0]])
    initial = torch.tensor([[-5.0, 5.0, 0.0]])
    a = _plan(name, CountingObjective(target), initial, budget=200, seed=7)
    b = _plan(name, CountingObjective(target), initial, budget=200, seed=7)
    c = _plan(name, CountingObjective(target), initial, budget=200, seed=8)
    assert torch.equal(a.action, b.action)
    assert torch.equal(a.iterates, b.iterates)
    assert a.evaluations == b.evaluations
    if name == "random":
        assert math.isnan(a.score) and math.isnan(b.score)
    else:
        assert a.score == b.score
    assert not torch.equal(a.iterates, c.iterates)


@pytest.mark.parametrize("budget", [1, 7, 20, 100, 256, 1000])
@pytest.mark.parametrize("name", sorted(PLANNERS))
@pytest.mark.parametrize("cost", [1, 20])
def test_evaluations_are_the_transitions_spent_within_budget(name: str, budget: int, cost: int) -> None:
    # The convention: a candidate scored costs the objective's cost, a backward pass twice that.
    objective = CountingObjective(torch.tensor([[10.0, 0.0]]), cost=cost)
    budget *= cost
    plan = _plan(name, objective.costed(), torch.zeros(1, 2), budget=budget)
    assert plan.evaluations == objective.transitions
    assert plan.evaluations <= budget
    if name != "random":
        assert plan.evaluations >= budget // 2  # spends most of what it is given
    if name != "gradient":
        assert objective.backwards == 0


@pytest.mark.parametrize("name", SEARCHING)
def test_a_budget_below_one_candidate_is_refused(name: str) -> None:
    objective = CountingObjective(torch.tensor([[10.0, 0.0]]), cost=20)
    with pytest.raises(ValueError, match="below one candidate's cost"):
        _plan(name, objective.costed(), torch.zeros(1, 2), budget=19)
    assert default_budget(20) == 20 * 1024


def test_gradient_budget_is_forward_plus_two_backward_per_step() -> None:
    objective = CountingObjective(torch.tensor([[10.0, 0.0]]), cost=3)
    plan = _plan(GradientPlanner(warm_start=0.0, max_restarts=4, min_iterations=5), objective.costed(),
                 torch.zeros(1, 2), budget=gradient_budget(4, 5, 3))
    assert plan.all_iterates is not None and plan.all_iterates.shape[:2] == (5, 4)
    assert objective.backwards == 4 * 4 and objective.evaluations == 4 * 5
    assert plan.evaluations == gradient_budget(4, 5, 3) == 3 * (4 * 5 + 2 * 4 * 4)


@pytest.mark.parametrize("budget", [7, 16])
def test_gradient_iterates_start_at_initial_and_ascend(budget: int) -> None:
    target = torch.tensor([[12.0, -9.0]])
    initial = torch.tensor([[-4.0, 2.0]])
    objective = CountingObjective(target)
    plan = _plan(NO_WARM, objective, initial, budget=budget)  # a tiny budget buys a single restart
    assert plan.evaluations == objective.transitions == budget
    assert torch.equal(plan.iterates[0], initial)
    torch.testing.assert_close(plan.iterate_scores, objective(plan.iterates))
    best = int(torch.argmax(plan.iterate_scores))
    assert torch.equal(plan.action, plan.iterates[best])
    assert plan.score == pytest.approx(float(plan.iterate_scores[best]))
    # The path is an ascent in steps, not a jump across the ball.
    assert plan.iterate_scores[-1] > plan.iterate_scores[0]
    steps = (plan.iterates[1:] - plan.iterates[:-1]).norm(dim=-1)
    assert (steps > 0).all() and steps.max() < 0.5 * MAX_NORM


@pytest.mark.parametrize("budget", [256, 1000, 4000])
def test_gradient_restarts_account_for_the_budget(budget: int) -> None:
    target = torch.tensor([[12.0, -9.0]])
    initial = torch.tensor([[-4.0, 2.0]])
    objective = CountingObjective(target)
    plan = _plan(NO_WARM, objective, initial, budget=budget)
    assert plan.all_iterates is not None
    k, r = plan.all_iterates.shape[:2]
    assert plan.all_iterates.shape[2:] == (1, 2)
    assert plan.evaluations == objective.transitions == gradient_budget(r, k) <= budget
    assert r > 1  # a real budget buys restarts
    assert torch.equal(plan.all_iterates[0, 0], initial)  # restart 0 starts at the pre-MPCu action
    assert (plan.all_iterates.norm(dim=-1) <= MAX_NORM * (1 + 1e-5)).all()
    # The reported path is one restart's, and the action is its best point.
    matches = [j for j in range(r) if torch.equal(plan.all_iterates[:, j], plan.iterates)]
    assert len(matches) == 1
    torch.testing.assert_close(plan.iterate_scores, objective(plan.iterates))
    assert plan.score == pytest.approx(float(objective(plan.all_iterates.reshape(-1, 1, 2)).max()))
    assert plan.score == pytest.approx(float(objective(plan.action[None])[0]))


def test_gradient_warm_start_ascends_from_the_best_samples() -> None:
    target = torch.tensor([[12.0, -9.0]])
    objective = CountingObjective(target)
    planner = GradientPlanner(warm_start=0.5, max_restarts=4)
    plan = _plan(planner, objective, torch.tensor([[-20.0, 20.0]]), budget=400)
    assert plan.all_iterates is not None and plan.all_scores is not None
    k, r = plan.all_iterates.shape[:2]
    n_warm = 200
    assert r == 4 and plan.evaluations == objective.transitions == n_warm + gradient_budget(r, k) <= 400
    # The same seed's warm pool: the starts are its four best, in order.
    space = ball(1, 2)
    pool = torch.cat([torch.tensor([[[-20.0, 20.0]]]),
                      space.sample(n_warm - 1, generator=torch.Generator().manual_seed(0))])
    best = pool[torch.topk(CountingObjective(target)(pool), 4).indices]
    torch.testing.assert_close(plan.all_iterates[0], best)
    assert plan.score >= float(plan.all_scores[0].max())


def test_random_planner_uses_no_evaluations_and_stays_in_ball() -> None:
    def objective(action: torch.Tensor) -> torch.Tensor:
        raise AssertionError("random must not score anything")

    actions = torch.stack([
        _plan("random", objective, torch.zeros(1, 3), seed=seed).action[0] for seed in range(400)
    ])
    plan = _plan("random", objective, torch.zeros(1, 3))
    assert plan.evaluations == 0 and math.isnan(plan.score)
    norms = actions.norm(dim=-1)
    assert norms.max() <= MAX_NORM * (1 + 1e-6)
    # Uniform in the ball: P(|a| <= max/2) = 1/8 in 3-D, every octant visited.
    assert 0.05 < float((norms <= MAX_NORM / 2).float().mean()) < 0.2
    assert len({tuple((a > 0).tolist()) for a in actions}) == 8


def test_ball_space_projects_and_samples() -> None:
    space = ball(2, 3)
    a = torch.tensor([[[30.0, 40.0, 0.0]], [[0.3, 0.4, 0.0]]])
    torch.testing.assert_close(ball(1, 3).project(a), torch.tensor([[[18.0, 24.0, 0.0]], [[0.3, 0.4, 0.0]]]))
    samples = space.sample(1000, generator=torch.Generator().manual_seed(0))
    assert samples.shape == (1000, 2, 3)
    assert samples.norm(dim=-1).max() <= MAX_NORM * (1 + 1e-6)
    assert torch.equal(samples, space.sample(1000, generator=torch.Generator().manual_seed(0)))


def test_box_space_projects_and_samples_smooth_coloured_noise() -> None:
    space = box(20, (2.0, 1.0))
    a = torch.tensor([[[3.0, -0.5]] * 20])
    torch.testing.assert_close(space.project(a), torch.tensor([[[2.0, -0.5]] * 20]))
    samples = space.sample(2000, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert (samples.abs() <= torch.tensor([2.0, 1.0], dtype=torch.float64)).all()
    # Coloured (1/f^2) noise: neighbouring steps are strongly correlated; white noise would give ~0.
    lag1 = (samples[:, 1:] * samples[:, :-1]).mean() / (samples**2).mean()
    assert float(lag1) > 0.6
    # Spread: the torques use a real share of their range, both signs, every joint.
    assert float(samples.abs().mean(dim=(0, 1)).min() / 1.0) > 0.15
    assert (samples > 0).any() and (samples < 0).any()


# Relative error at the optimum of a 40-D and a 100-D box (measured with these settings):
# gradient reaches the corner (2e-4 in 40-D, 0.021 in 100-D, where the budget buys fewer steps); the
# samplers stay far from it.
BOX_LIMITS = {
    (2.0, 1.0): {"gradient": 0.01, "cem": 0.6, "sampling": 0.7, "mppi": 0.7, "icem": 0.7},
    (2.0, 1.0, 1.5, 0.5, 1.0): {"gradient": 0.05, "cem": 0.8, "sampling": 0.9, "mppi": 0.9, "icem": 0.9},
}


@pytest.mark.parametrize("limits", list(BOX_LIMITS))
@pytest.mark.parametrize("name", SEARCHING)
def test_finds_clipped_optimum_in_a_high_dimensional_box(name: str, limits: tuple[float, ...]) -> None:
    # 20 steps x 2 torques = 40 numbers (x 5 = 100); the optimum clips every coordinate past its bound.
    space = box(20, limits)
    target = torch.linspace(-3.0, 3.0, 20 * len(limits)).reshape(20, len(limits))
    optimum = space.project(target[None])[0]
    objective = CountingObjective(target)
    plan = _plan(name, objective, torch.zeros(20, len(limits)), budget=4096, space=space)
    assert plan.action.shape == (20, len(limits))
    assert (plan.action.abs() <= torch.tensor(limits) * (1 + 1e-6)).all()
    error = float((plan.action - optimum).norm() / optimum.norm())
    assert error < BOX_LIMITS[limits][name], error


def test_gradient_path_has_no_no_grad() -> None:
    # Under an outer no_grad the gradient planner must still differentiate the objective.
    objective = CountingObjective(torch.tensor([[12.0, -9.0]]))
    with torch.no_grad():
        plan = _plan("gradient", objective, torch.zeros(1, 2), budget=64)
    assert float((plan.action - torch.tensor([[12.0, -9.0]])).norm()) < 0.1 * MAX_NORM
