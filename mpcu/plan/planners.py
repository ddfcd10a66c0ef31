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

``mppi`` and ``icem`` need the optional extra ``mpcu-lab[peers]``.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, Protocol

import numpy as np
import torch

from mpcu.envs.actions import ActionSpace

Objective = Callable[[torch.Tensor], torch.Tensor]


@dataclasses.dataclass(frozen=True)
class CostedObjective:
    """An objective that knows what scoring one candidate costs, in model transitions."""

    fn: Objective
    cost: int = 1
    """Learned-model transitions per candidate scored (forward only)."""

    def __post_init__(self) -> None:
        if self.cost < 1:
            raise ValueError(f"an objective's cost must be >= 1 transition, got {self.cost}")

    def __call__(self, action: torch.Tensor) -> torch.Tensor:
        return self.fn(action)


def cost_of(objective: Objective) -> int:
    """Transitions per candidate of ``objective`` (1 for a plain callable)."""
    return objective.cost if isinstance(objective, CostedObjective) else 1


def candidates_in(budget: int, objective: Objective) -> int:
    """Forward candidate evaluations that ``budget`` transitions buy.

    Raises:
        ValueError: the budget does not buy a single one.
    """
    cost = cost_of(objective)
    if budget < cost:
        raise ValueError(f"budget {budget} is below one candidate's cost ({cost} model transitions)")
    return budget // cost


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
    """Model transitions spent (the module's budget convention)."""
    all_iterates: torch.Tensor | None = None
    """``[K, R, H, A]`` every iterate of every restart (``gradient`` only)."""
    all_scores: torch.Tensor | None = None
    """``[K, R]`` objective value of every iterate of every restart (``gradient`` only)."""
    best_restart: int = 0
    """The restart that produced ``action`` (restart 0 starts at ``initial`` unless warm-started)."""


class Planner(Protocol):
    @property
    def name(self) -> str: ...

    def plan(
        self, objective: Objective, initial: torch.Tensor, *, space: ActionSpace, budget: int,
        generator: torch.Generator,
    ) -> Plan:
        """Search ``[H, A]`` actions of ``space`` from ``initial [H, A]`` within ``budget`` model transitions."""
        ...


DEFAULT_CANDIDATES = 1024
"""The default budget buys this many candidate scorings whatever the objective's cost."""


def default_budget(cost: int) -> int:
    """The default budget, in transitions, for an objective of ``cost`` (``DEFAULT_CANDIDATES * cost``).

    MPCu's curiosity: 1024 on the towers, 20,480 on the arms at ``H = 20`` (the gradient planner's
    32 ascents of 8 steps after a quarter of the budget on its warm start).
    """
    return DEFAULT_CANDIDATES * cost


def gradient_budget(restarts: int, iterations: int, cost: int = 1) -> int:
    """Transitions of ``restarts`` ascents of ``iterations`` steps (the last step scores, no backward)."""
    return restarts * cost * (3 * (iterations - 1) + 1)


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


class _Tracker:
    """Scores candidates for a peer library: projects them, counts them, keeps the best seen and its path."""

    def __init__(self, objective: Objective, space: ActionSpace) -> None:
        self.objective, self.space = objective, space
        self.scored = 0
        self.best_action: torch.Tensor | None = None
        self.best_score = -math.inf
        self.path: list[torch.Tensor] = []
        self.path_scores: list[float] = []

    def __call__(self, actions: torch.Tensor) -> torch.Tensor:
        """Scores ``[B, H, A]`` (the library's candidates, projected onto the space first)."""
        cands = self.space.project(actions.detach().float())
        with torch.no_grad():
            scores = self.objective(cands)
        self.scored += cands.shape[0]
        top = int(torch.argmax(scores))
        if float(scores[top]) > self.best_score:
            self.best_action, self.best_score = cands[top].clone(), float(scores[top])
        if self.best_action is not None:
            self.path.append(self.best_action)
            self.path_scores.append(self.best_score)
        return scores

    def plan(self, objective: Objective) -> Plan:
        if self.best_action is None:
            raise ValueError("the planner scored no candidate")
        return Plan(action=self.best_action, score=self.best_score, iterates=torch.stack(self.path),
                    iterate_scores=torch.tensor(self.path_scores), evaluations=self.scored * cost_of(objective))


def _peer(module: str) -> Any:
    """Import a peer planner's library, or say which extra provides it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(f"this planner needs {module} (install the extra: pip install 'mpcu-lab[peers]')") from exc


@contextmanager
def _seeded_torch(generator: torch.Generator) -> Iterator[None]:
    """Run a library that draws from torch's global generator, seeded from ``generator``, then restore it."""
    seed = int(torch.randint(0, 2**62, (1,), generator=generator))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


def _split(n: int, iterations: int, *, reserve: int = 0, least: int = 2) -> tuple[int, int]:
    """``(iterations, population)`` with ``iterations * population + reserve <= n``, population ``>= least``."""
    iters = max(1, min(iterations, (n - reserve) // max(least, 8)))
    return iters, max(1, (n - reserve) // iters)


@dataclasses.dataclass(frozen=True, kw_only=True)
class MPPIPlanner:
    """MPPI (Williams et al. 2017) from ``pytorch-mppi``, refining the whole action sequence in place.

    A thin wrapper, because the library plans over a state-transition model and costs per state
    while our objective scores whole action sequences (it runs the learned dynamics itself): the
    wrapper gives the library a one-number pass-through state, zero running cost, and the negated
    objective of the sampled sequence as the terminal cost. Each round is one ``command`` without
    shifting the nominal sequence (refinement, not receding-horizon execution). The library's own
    update decides the sequence; the best candidate scored (its final nominal sequence among them)
    is returned. Samples are the library's white Gaussian noise, clamped to a box by the library
    and projected onto a ball by the wrapper. The defaults are the best of a grid on development
    layouts (``scripts/tune_peers.py``: rounds, temperature, noise; arm2d and arm3d at 4k and 16k
    transitions), so the comparison holds MPPI at its best, not at the library's defaults.
    """

    name: str = "mppi"
    rounds: int = 16
    """``command`` calls (sampling rounds)."""
    temperature: float = 0.01
    """The library's ``lambda_``, in objective units (log error): weights ``exp(-cost / lambda)``."""
    noise: float = 1.0
    """Noise standard deviation, as a fraction of ``space.scale``."""

    def plan(
        self, objective: Objective, initial: torch.Tensor, *, space: ActionSpace, budget: int,
        generator: torch.Generator,
    ) -> Plan:
        mppi = _peer("pytorch_mppi")
        n = candidates_in(budget, objective)
        reserve = 1 if n > 1 else 0  # the final nominal sequence is scored too, when the budget allows
        rounds, samples = _split(n, self.rounds, reserve=reserve)
        tracker = _Tracker(objective, space)
        scale = space.scale
        bounds = {"u_min": -scale, "u_max": scale} if space.shape == "box" else {}

        def terminal(states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
            return -tracker(actions.reshape(-1, space.horizon, space.dim))  # actions: [1, K, H, A]

        with _seeded_torch(generator):
            ctrl = mppi.MPPI(
                lambda state, action: state, lambda state, action: torch.zeros(state.shape[0]), 1,
                torch.diag((self.noise * scale) ** 2), num_samples=samples, horizon=space.horizon,
                terminal_state_cost=terminal, lambda_=self.temperature, U_init=space.project(initial.float()),
                **bounds,
            )
            for _ in range(rounds):
                ctrl.command(torch.zeros(1), shift_nominal_trajectory=False)
        if reserve:
            tracker(ctrl.get_action_sequence()[None])
        return tracker.plan(objective)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ICEMPlanner:
    """iCEM (Pinneri et al. 2020) from ``pytorch-icem``: coloured-noise samples, kept elites, momentum.

    A thin wrapper, for the same reason as :class:`MPPIPlanner` (the library's cost takes the
    state trajectory and the actions; ours scores actions through the learned models): a
    pass-through state, the negated objective as the trajectory cost. It also overrides the
    library's sampler, only to draw its coloured noise from the planner's seeded generator
    (the library draws from an unseeded one) and to project samples onto the action space
    (the library has no bounds). Not in this library: the paper's population decay and adding the
    mean to the last population; its elite reuse and momentum (``alpha``) are used as they are.
    Defaults (rounds, noise) are the best of a grid on development layouts (``scripts/tune_peers.py``).
    """

    name: str = "icem"
    rounds: int = 8
    """iCEM iterations (the library's ``warmup_iters``)."""
    elite_fraction: float = 0.1
    """Share of each population that refits the distribution (at least 2 elites)."""
    keep_elites: float = 0.5
    """Share of the elites carried into the next population (the library's ``elites_keep_fraction``)."""
    noise: float = 1.0
    """Initial standard deviation, as a fraction of ``space.scale``."""

    def plan(
        self, objective: Objective, initial: torch.Tensor, *, space: ActionSpace, budget: int,
        generator: torch.Generator,
    ) -> Plan:
        icem = _peer("pytorch_icem.icem")
        colorednoise = _peer("colorednoise")
        n = candidates_in(budget, objective)
        rounds, samples = _split(n, self.rounds, least=4)
        tracker = _Tracker(objective, space)
        beta = space.noise_beta if space.horizon > 1 else 0.0
        rng = np.random.default_rng(int(torch.randint(0, 2**62, (1,), generator=generator)))

        class SeededICEM(icem.iCEM):  # type: ignore[misc, name-defined]
            def sample_action_sequences(self, state: torch.Tensor, count: int) -> torch.Tensor:
                if beta > 0:
                    noise = colorednoise.powerlaw_psd_gaussian(beta, size=(count, self.nu, self.H), random_state=rng)
                    noise = np.ascontiguousarray(noise.transpose(0, 2, 1))
                else:
                    noise = rng.standard_normal((count, self.H, self.nu))
                return space.project(self.mean + self.std * torch.from_numpy(noise).to(self.dtype))

        n_elites = max(2, round(samples * self.elite_fraction))
        with warnings.catch_warnings():  # the library copies our sigma with torch.tensor(), which warns
            warnings.simplefilter("ignore", UserWarning)
            ctrl = SeededICEM(
                lambda state, action: state, lambda states, actions: -tracker(actions), 1, space.dim,
                sigma=torch.ones((1,) * space.dim), num_samples=samples, num_elites=min(n_elites, samples),
                horizon=space.horizon, elites_keep_fraction=self.keep_elites, noise_beta=beta,
                warmup_iters=rounds, online_iters=rounds,
            )
        # pytorch-icem 0.1.0 checks sigma's number of axes against nu, so any nu > 1 fails with a
        # per-dimension sigma: construct with a placeholder that passes, then set the per-joint noise.
        ctrl.sigma = (self.noise * space.scale).float()
        ctrl.std = ctrl.sigma.clone()
        ctrl.mean = space.project(initial.float()).clone()
        with warnings.catch_warnings():  # a one-sample population has no spread (refit unused: no next round)
            warnings.simplefilter("ignore", UserWarning)
            ctrl.command(torch.zeros(1), shift_nominal_trajectory=False)
        return tracker.plan(objective)


PLANNERS: dict[str, Planner] = {
    p.name: p
    for p in (GradientPlanner(), RandomPlanner(), SamplingPlanner(), CEMPlanner(), MPPIPlanner(), ICEMPlanner())
}


def make_planner(name: str) -> Planner:
    """The registered planner ``name``.

    Raises:
        ValueError: unknown name; the message lists the registered ones.
    """
    if name not in PLANNERS:
        raise ValueError(f"unknown planner {name!r}; choose one of {', '.join(PLANNERS)}")
    return PLANNERS[name]
