"""The registered planners' names, without importing them (the planners need torch; the CLI's parser does not)."""

PLANNER_NAMES: tuple[str, ...] = ("gradient", "random", "sampling", "cem", "mppi", "icem")
"""Every name :data:`mpcu.plan.planners.PLANNERS` registers, in its order (it checks that they agree)."""
