"""The planners' contract: objectives and what scoring a candidate costs, plans, the budget convention.

An objective maps actions ``[B, H, A]`` to scores ``[B]`` (higher is better). An *evaluation* is one
learned-model transition: scoring one candidate costs the objective's :attr:`CostedObjective.cost`
(a plain callable costs 1), and a backward pass counts as two forwards. ``budget`` and
:attr:`Plan.evaluations` are in these units (:mod:`mpcu.plan.planners` has the planners).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Protocol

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
