"""``mpcu bench --section mpc``: closed-loop goal reaching, every planner on the same goals (:mod:`mpcu.plan.mpc`)."""

from __future__ import annotations

import dataclasses
from typing import Any

from mpcu.bench import Printer, _check, _table
from mpcu.envs import make_env
from mpcu.plan.goals import sample_goals
from mpcu.plan.mpc import MPCConfig, run_mpc
from mpcu.storage import default_run_dir, load_run

PLANNER_ORDER = ("gradient", "sampling", "cem", "mppi", "icem", "random")
"""Every registered planner: gradient (MPCu's descent on the goal distance), its peers, and random."""
ARM2D_TARGET = 0.8
"""arm2d's success-rate target with the shipped model."""


def bench_mpc(env_name: str, episodes: int, out: Printer, *, seed: int = 0,
              equal_time: bool = True) -> dict[str, dict[str, Any]]:
    """Every planner in closed loop on the same ``episodes`` random goals (:class:`MPCConfig`'s defaults).

    Prints a table (success rate, final distance median, planning ms per re-plan) and the checks:
    arm2d success >= 0.8 with the shipped model, and gradient's success >= the best peer's (random
    is no peer) at equal budget and, with ``equal_time``, again with each peer's budget scaled to
    gradient's planning time per re-plan. Returns each planner's summary (``name@equal-time`` too).
    """
    env = make_env(env_name)
    models = load_run(default_run_dir(env_name))
    base = MPCConfig(env=env_name, episodes=episodes, seed=seed)
    goals = sample_goals(env, episodes, row=base.row(env), seed=seed)
    results = {name: run_mpc(dataclasses.replace(base, planner=name), models, goals).summary for name in PLANNER_ORDER}
    g = results["gradient"]
    out(f"\n## closed-loop MPC on {episodes} random {env_name} goals ({g['object']}, shipped model, budget "
        f"{g['budget']} model transitions per re-plan, re-plan every {g['replan_every']} of {g['time_limit']} "
        f"control steps, success within {g['object_size_m']:g} m)")
    _table(out, ["planner", "success_rate", "final distance median m", "sizes", "plan ms per re-plan", "re-plans"],
           [[n, r["success_rate"], r["final_distance_median_m"], r["final_distance_median_sizes"],
             r["plan_ms_median"], r["replans"]] for n, r in results.items()])
    if env_name == "arm2d":
        out(f"arm2d success >= {ARM2D_TARGET} with the shipped model: {g['success_rate']:.3f} "
            f"{_check(g['success_rate'] >= ARM2D_TARGET)}")
    peers = [n for n in results if n not in ("gradient", "random")]
    best = max(peers, key=lambda n: results[n]["success_rate"])
    b = results[best]
    out(f"gradient success >= best peer's at equal budget ({best} {b['success_rate']:.3f} at "
        f"{b['plan_ms_median']:.1f} ms/re-plan; gradient {g['success_rate']:.3f} at {g['plan_ms_median']:.1f} ms): "
        f"{_check(g['success_rate'] >= b['success_rate'])}")
    if equal_time:
        # Each peer again with its budget scaled to gradient's planning time (whole candidates).
        cost = env.action_space.steps  # a goal objective's candidate: one T-step rollout
        timed = {}
        for name in peers:
            r = results[name]
            scale = g["plan_ms_median"] / max(r["plan_ms_median"], 1e-9)
            budget = max(cost, round(r["budget"] * scale / cost) * cost)
            timed[name] = run_mpc(dataclasses.replace(base, planner=name, budget=budget), models, goals).summary
        out("\nat equal wall-clock (each peer's budget scaled to gradient's planning time per re-plan):")
        _table(out, ["planner", "budget", "success_rate", "final distance median m", "plan ms per re-plan"],
               [["gradient", g["budget"], g["success_rate"], g["final_distance_median_m"], g["plan_ms_median"]]]
               + [[n, r["budget"], r["success_rate"], r["final_distance_median_m"], r["plan_ms_median"]]
                  for n, r in timed.items()])
        best_t = max(timed, key=lambda n: timed[n]["success_rate"])
        out(f"gradient success >= best peer's at equal wall-clock ({best_t} {timed[best_t]['success_rate']:.3f}): "
            f"{_check(g['success_rate'] >= timed[best_t]['success_rate'])}")
        results.update({f"{n}@equal-time": r for n, r in timed.items()})
    return results
