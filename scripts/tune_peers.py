"""Tune the planners' settings on the learned MPCu objective, on development layouts.

The dimension sweep (`mpcu bench --section dimension`) holds each peer to the settings chosen here,
so the peers are compared at their best, not at library defaults; the gradient planner's warm start,
step size and restart/iteration split are measured the same way. Development layouts come from
seed 2 of the held-out stream; the bench measures on seed 1. Prints one table per scene and budget:
the mean objective reached (predicted log error, higher is better) per setting.

    .venv/bin/python scripts/tune_peers.py [--env arm2d --env arm3d] [--layouts 20] [--budget 4096 --budget 16384]
"""

from __future__ import annotations

import argparse
import itertools

import torch

from mpcu.envs import make_env
from mpcu.evaluate import held_out_cases
from mpcu.learn.models import to_model_state
from mpcu.plan.objectives import curiosity_objective
from mpcu.plan.planners import CEMPlanner, GradientPlanner, ICEMPlanner, MPPIPlanner, Planner
from mpcu.storage import default_run_dir, load_run

GRID: dict[str, list[Planner]] = {
    "cem": [CEMPlanner(rounds=r) for r in (4, 8, 16)],
    "icem": [ICEMPlanner(rounds=r, noise=n) for r, n in itertools.product((4, 8, 16), (0.25, 0.5, 1.0))],
    "mppi": [MPPIPlanner(rounds=r, temperature=t, noise=n)
             for r, t, n in itertools.product((4, 16, 32), (0.001, 0.01, 0.1, 1.0), (0.25, 0.5, 1.0))],
    "gradient": [GradientPlanner(warm_start=w) for w in (0.0, 0.25, 0.5)]
    + [GradientPlanner(step_size=s, min_iterations=k) for s, k in itertools.product((0.1, 0.2, 0.4), (4, 8, 16))
       if (s, k) != (0.2, 8)],
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", action="append")
    p.add_argument("--layouts", type=int, default=20)
    p.add_argument("--budget", action="append", type=int)
    p.add_argument("--planner", action="append", choices=sorted(GRID))
    args = p.parse_args()
    torch.set_num_threads(1)
    for env_name in args.env or ["arm2d", "arm3d"]:
        env = make_env(env_name)
        models = load_run(default_run_dir(env_name))
        cases = held_out_cases(env, args.layouts, seed=2)
        qpos, qvel = env.initial_qpos_qvel(cases.layout)
        states = to_model_state(torch.from_numpy(env.object_states(qpos, qvel)).float())
        for budget in args.budget or [4096, 16384]:
            print(f"\n## {env_name}, budget {budget} model transitions, {args.layouts} development layouts")
            for name in args.planner or sorted(GRID):
                for planner in GRID[name]:
                    scores = []
                    for i in range(args.layouts):
                        objective = curiosity_objective(models, env.action_space, states[i])
                        plan = planner.plan(objective, torch.from_numpy(cases.action[i]).float(),
                                            space=env.action_space, budget=budget,
                                            generator=torch.Generator().manual_seed(i))
                        scores.append(plan.score)
                    print(f"{planner!r:90s} {sum(scores) / len(scores):8.3f}", flush=True)


if __name__ == "__main__":
    main()
