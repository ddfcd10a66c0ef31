"""The peer planners from their own libraries (the ``peers`` extra): MPPI (``pytorch-mppi``), iCEM (``pytorch-icem``).

Thin wrappers onto :mod:`mpcu.plan.base`'s contract; each class says why it wraps and what the library
lacks. The libraries are imported when a plan is made, with a clear error naming the extra.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch

from mpcu.envs.actions import ActionSpace
from mpcu.plan.base import Objective, Plan, candidates_in, cost_of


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


def _unused_cost(states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    raise AssertionError("ICEMPlanner.plan_batch scores its populations itself")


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
        n = candidates_in(budget, objective)
        rounds, samples = _split(n, self.rounds, least=4)
        tracker = _Tracker(objective, space)
        seed = int(torch.randint(0, 2**62, (1,), generator=generator))
        ctrl = self._controller(lambda states, actions: -tracker(actions), initial, space=space, rounds=rounds,
                                samples=samples, seed=seed)
        with warnings.catch_warnings():  # a one-sample population has no spread (refit unused: no next round)
            warnings.simplefilter("ignore", UserWarning)
            ctrl.command(torch.zeros(1), shift_nominal_trajectory=False)
        return tracker.plan(objective)

    def _controller(self, cost: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], initial: torch.Tensor, *,
                    space: ActionSpace, rounds: int, samples: int, seed: int) -> Any:
        """The library's controller for one decision: its coloured noise drawn from ``seed``, samples projected,
        the per-joint noise and the mean at ``initial`` set."""
        icem = _peer("pytorch_icem.icem")
        colorednoise = _peer("colorednoise")
        beta = space.noise_beta if space.horizon > 1 else 0.0
        rng = np.random.default_rng(seed)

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
                lambda state, action: state, cost, 1, space.dim,
                sigma=torch.ones((1,) * space.dim), num_samples=samples, num_elites=min(n_elites, samples),
                horizon=space.horizon, elites_keep_fraction=self.keep_elites, noise_beta=beta,
                warmup_iters=rounds, online_iters=rounds,
            )
        # pytorch-icem 0.1.0 checks sigma's number of axes against nu, so any nu > 1 fails with a
        # per-dimension sigma: construct with a placeholder that passes, then set the per-joint noise.
        ctrl.sigma = (self.noise * space.scale).float()
        ctrl.std = ctrl.sigma.clone()
        ctrl.mean = space.project(initial.float()).clone()
        return ctrl

    def plan_batch(self, score: Callable[[torch.Tensor], torch.Tensor], initial: torch.Tensor, *,
                   space: ActionSpace, candidates: int, seeds: Sequence[int]) -> tuple[torch.Tensor, int]:
        """:meth:`plan` for ``K`` independent decisions at once: the best actions ``[K, H, A]`` and the candidates
        each decision scored.

        ``score`` maps actions ``[K * m, H, A]``, decision-major, to ``[K * m]`` (each scored from its decision's
        own state); ``initial [K, H, A]`` and ``seeds`` (``K`` of them: what :meth:`plan` draws from its
        generator) start each decision; ``candidates`` is a decision's budget in candidates. Every decision
        runs the library's own controller (sampler, elite refit with momentum, kept elites) through the loop of
        its ``command`` step by step, all decisions in lockstep, so each iteration scores the ``K`` populations
        in one model call instead of ``K``. Each decision gets what :meth:`plan` would give it alone (the
        same draws; equal up to the objective's float rounding in a larger batch).
        """
        k = initial.shape[0]
        if len(seeds) != k:
            raise ValueError(f"one seed per decision: got {len(seeds)} for {k}")
        rounds, samples = _split(candidates, self.rounds, least=4)
        ctrls = [self._controller(_unused_cost, initial[i], space=space, rounds=rounds, samples=samples,
                                  seed=seeds[i]) for i in range(k)]
        best = torch.zeros(k, space.horizon, space.dim)
        best_score = torch.full((k,), -math.inf)
        with warnings.catch_warnings():  # a one-sample population has no spread (refit unused: no next round)
            warnings.simplefilter("ignore", UserWarning)
            for _ in range(rounds):  # iCEM.command's loop, for every decision at once
                pops = []
                for c in ctrls:
                    if c.kept_elites is None:
                        pops.append(c.sample_action_sequences(None, c.N))
                    else:
                        pops.append(torch.cat((c.sample_action_sequences(None, c.N - len(c.kept_elites)),
                                               c.kept_elites), dim=0))
                population = torch.stack(pops)  # [K, m, H, A]
                cands = space.project(population.detach().float())  # what _Tracker scores
                with torch.no_grad():
                    scores = score(cands.flatten(0, 1)).view(k, samples)
                top = scores.argmax(1)
                top_score = scores[torch.arange(k), top]
                better = top_score > best_score
                best[better], best_score[better] = cands[torch.arange(k), top][better], top_score[better]
                for c, u, cost in zip(ctrls, population, -scores, strict=True):
                    indices = torch.sort(cost).indices
                    c.update_distribution(u[indices[:c.K]])
                    c.kept_elites = u[indices[: int(c.K * c.keep_fraction)]]
        return best, rounds * samples
