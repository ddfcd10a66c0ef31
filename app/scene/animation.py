"""How a session times what it draws: the drag's previews, the ascent animated after a release, and what it reports.

While the gizmo is dragged a plan is previewed at most every :data:`PREVIEW_INTERVAL_S`; after a release the
ascent's iterates are animated within :data:`ANIMATION_BUDGET_S` (plan included), never two frames closer than
viser delivers them, and then the trajectories appear. These are the pure parts: which path is animated, how many
iterates each frame shows, and the latencies a release reports (:class:`Timing`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mpcu.plan.planners import Plan
from mpcu.state import FloatArray

PREVIEW_INTERVAL_S = 0.08
"""Fewest seconds between two plans computed while the gizmo is being dragged."""
PREVIEW_PLAN_S = 0.03
"""While dragging, the ascent is previewed only when the last plan took at most this long (a tower's does, ~5 ms);
otherwise (an arm's 20-step torque sequence, ~55 ms) only the dragged action's own path is drawn, so the session is
free the moment the drag is released."""
ANIMATION_BUDGET_S = 0.15
"""Longest time from the first iterate to the last, plan included, after a release; then the trajectories appear."""
MIN_ANIMATION_S = 0.06
"""Shortest animation of the iterates after the plan, however long the plan took (an arm's: three or so steps)."""
MIN_FRAME_GAP_S = 0.02
"""Fewest seconds between two animation frames: viser sends a frame's messages in windows of 1/60 s and keeps only
the newest message per node in one window, so frames closer than that would never reach the browser."""


@dataclasses.dataclass
class Timing:
    """Server-side latencies of one release, seconds from the drag-end message (after the flush to the socket).

    The first iterate is the ascent's start, the dragged action itself (for an arm, drawn as the end-effector path
    the dynamics model predicts for it); it is shown before the plan runs."""

    plan_s: float
    first_iterate_s: float
    trajectories_s: float


def animated_path(plan: Plan) -> tuple[FloatArray, FloatArray]:
    """The search path the scene animates (``[K, H, A]`` actions, ``[K]`` scores).

    For ``gradient`` it is restart 0, the ascent that starts at the dragged action: with one restart (the
    default) the chosen action is its best iterate; with restarts on it may come from another restart
    (:func:`winning_ascent`). Other planners animate their own best-so-far path.
    """
    if plan.all_iterates is not None and plan.all_scores is not None:
        return plan.all_iterates[:, 0].double().numpy(), plan.all_scores[:, 0].double().numpy()
    return plan.iterates.double().numpy(), plan.iterate_scores.double().numpy()


def animation_counts(k: int, budget_s: float) -> list[int]:
    """How many iterates each animation frame after the first shows: ``2 .. k`` when :data:`MIN_FRAME_GAP_S` apart
    they fit in ``budget_s``, else as many evenly spaced counts as fit (the last always ``k``)."""
    frames = max(1, min(k - 1, int(budget_s / MIN_FRAME_GAP_S)))
    counts: list[int] = np.rint(np.linspace(1, k, frames + 1)[1:]).astype(int).tolist()
    return sorted(set(counts))


def winning_ascent(plan: Plan) -> tuple[FloatArray, int] | None:
    """``([K] scores, restart)`` of the restart that produced the chosen action, when that is not the dragged
    action's ascent (restart 0); ``None`` otherwise."""
    if plan.all_scores is None or plan.best_restart == 0:
        return None
    return plan.iterate_scores.double().numpy(), plan.best_restart
