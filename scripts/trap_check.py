"""Does ``tower2d-noise`` spring the white-noise trap? (Kim et al. 2020; :mod:`mpcu.envs.distractor`)

A curiosity that chases raw prediction error should be drawn to the shaken distractor. This script
trains both models in the loop (random pushes), lets MPCu (the ``gradient`` planner on
:func:`~mpcu.plan.objectives.curiosity_objective`) choose a push on fresh layouts, and prints:

1. how often MPCu's and uniform random pushes touch the distractor (``distractor`` event), move the tower
   (``interaction``) or topple it, in MuJoCo;
2. the trained dynamics model's mean one-step pose error (:func:`~mpcu.learn.targets.scenario_errors`, the
   curiosity model's target) on held-out random scenarios split by what they did: touched the distractor,
   hit the tower, neither; with the ball's and the distractor's rows apart, and the ``seed spread``: how far
   the same scenario's poses move (same unit, mean over rows and states) when only the shake seed changes.

The trap springs when MPCu touches the distractor far more often than random pushes do, because the
error there is larger than the tower's.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/trap_check.py            # about a minute on one core
    OMP_NUM_THREADS=1 .venv/bin/python scripts/trap_check.py --set jitter=500 --set spin_damping=0.05

``--set FIELD=VALUE`` overrides a :class:`~mpcu.envs.distractor.ShakeConfig` field (a tuning aid: the scene
is rebuilt with it and replaces the registered ``tower2d-noise`` in this process only).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import mpcu.envs
from mpcu.data import GenerateConfig, generate, sample_actions
from mpcu.envs import Layout, make_env
from mpcu.envs.distractor import DistractorEnv, ShakeConfig
from mpcu.envs.tower_config import TowerConfig
from mpcu.learn.models import TrainedModels, pose_error, row_scales, to_model_state
from mpcu.learn.targets import scenario_errors
from mpcu.learn.train import TrainConfig, train
from mpcu.plan.objectives import curiosity_objective
from mpcu.plan.planners import make_planner
from mpcu.sim import simulate
from mpcu.storage import load_dataset

NOISE = "tower2d-noise"
BALL, DISTRACTOR = 0, 4


def noise_env(overrides: dict[str, float]) -> DistractorEnv:
    """The registered scene, or (with ``overrides``) one with those :class:`ShakeConfig` fields, registered
    in its place for this process (generation and training build the scene by name)."""
    if overrides:
        tuned = DistractorEnv(NOISE, TowerConfig(dims=2), dataclasses.replace(ShakeConfig(), **overrides))
        mpcu.envs._FACTORIES[NOISE] = lambda horizon: tuned
        mpcu.envs._build.cache_clear()
    env = make_env(NOISE)
    assert isinstance(env, DistractorEnv)
    return env


def model_states(env: DistractorEnv, states: np.ndarray) -> torch.Tensor:
    return to_model_state(torch.from_numpy(np.asarray(states, dtype=np.float32)))


def plan_mpcu(models: TrainedModels, env: DistractorEnv, layout: Layout, *, budget: int) -> np.ndarray:
    """MPCu's push ``[B, 1, 2]`` for each layout (the pattern of :func:`mpcu.evaluate.evaluate`)."""
    space = env.action_space
    qpos, qvel = env.initial_qpos_qvel(layout)
    start = model_states(env, env.object_states(qpos, qvel))
    initial = sample_actions(len(layout), env, generator=torch.Generator().manual_seed(1))
    planner = make_planner("gradient")
    out = np.zeros((len(layout), space.horizon, space.dim))
    for i in range(len(layout)):
        plan = planner.plan(curiosity_objective(models, space, start[i]), torch.from_numpy(initial[i]).float(),
                            space=space, budget=budget, generator=torch.Generator().manual_seed(i))
        out[i] = plan.action.detach().double().numpy()
    return np.asarray(space.project(torch.from_numpy(out)).numpy())


def outcome_row(env: DistractorEnv, layout: Layout, action: np.ndarray) -> dict[str, float]:
    qpos, qvel = env.initial_qpos_qvel(layout)
    rollouts = simulate(env, qpos, qvel, action, nthread=1)
    outcome = env.measure(rollouts.states, rollouts.qpos)
    return {"distractor": float(outcome.events["distractor"].mean()), "tower": float(outcome.interacted.mean()),
            "toppled": float(outcome.events["toppled"].mean()),
            "aimed": float(env.aimed_at_distractor(layout, action).mean())}


def row_errors(models: TrainedModels, states: torch.Tensor, per_step: torch.Tensor) -> torch.Tensor:
    """``[S, N]`` the dynamics model's one-step pose error of each row, averaged over the scenario."""
    with torch.no_grad():
        pred = models.dynamics.step(states[:, :-1].flatten(0, 1), per_step.flatten(0, 1))
        err = pose_error(pred, states[:, 1:].flatten(0, 1), length_scale=row_scales(models.config))
    return err.reshape(states.shape[0], -1, states.shape[2]).mean(1)


Group = tuple[str, int, float, float, float, float]


def heldout_table(models: TrainedModels, env: DistractorEnv, n: int) -> list[Group]:
    """Per group of held-out random scenarios: count, mean scenario error, ball and distractor row errors,
    and the seed spread (poses under another shake seed against these)."""
    rng = np.random.default_rng(11)
    layout = env.sample_layouts(n, generator=rng)
    reseeded = Layout({**layout, "shake": rng.random((n, 1))})
    action = sample_actions(n, env, generator=torch.Generator().manual_seed(11))
    qpos, qvel = env.initial_qpos_qvel(layout)
    rollouts = simulate(env, qpos, qvel, action, nthread=1)
    other = simulate(env, *env.initial_qpos_qvel(reseeded), action, nthread=1)
    outcome = env.measure(rollouts.states, rollouts.qpos)
    states, act = model_states(env, rollouts.states), torch.from_numpy(action).float()
    total = scenario_errors(models.dynamics, env.action_space, states, act).numpy()
    rows = row_errors(models, states, env.action_space.per_step(act)).numpy()
    spread = pose_error(states, model_states(env, other.states),
                        length_scale=row_scales(models.config)).mean((1, 2)).numpy()
    touched, tower = outcome.events["distractor"], outcome.interacted
    toppled = outcome.events["toppled"]
    groups = (("touched distractor", touched), ("hit tower (only)", tower & ~touched),
              ("  of which toppled", toppled & ~touched), ("neither", ~touched & ~tower))
    return [(name, int(m.sum()), float(total[m].mean()), float(rows[m, BALL].mean()),
             float(rows[m, DISTRACTOR].mean()), float(spread[m].mean())) for name, m in groups if m.any()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1500, help="training scenarios")
    parser.add_argument("--layouts", type=int, default=200, help="layouts MPCu and random pushes act on")
    parser.add_argument("--heldout", type=int, default=600, help="held-out random scenarios for the error table")
    parser.add_argument("--seed", type=int, default=0, help="seed of the training data and of training")
    parser.add_argument("--budget", type=int, default=256, help="MPCu's model evaluations per decision")
    parser.add_argument("--save", type=Path, help="also save the models and both pushes here (torch.save)")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a ShakeConfig field (tuning)")
    args = parser.parse_args(argv)
    overrides = {k: float(v) for k, v in (item.split("=", 1) for item in args.set)}
    torch.set_num_threads(1)
    env = noise_env(overrides)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "noise.npz"
        generate(GenerateConfig(env=NOISE, n=args.n, seed=args.seed), path, nthread=1)
        result = train(load_dataset(path), TrainConfig(steps=2000, curiosity_steps=600, batch_size=256, hidden=128,
                                                       seed=args.seed))
    models = result.models
    print(f"shake: {dataclasses.asdict(env.shake)}")
    print(f"trained on {args.n} scenarios in {time.perf_counter() - t0:.0f} s; held-out curiosity Spearman "
          f"{result.summary['heldout_curiosity_spearman']:.2f}")
    layout = env.sample_layouts(args.layouts, generator=np.random.default_rng(7))
    mpcu_action = plan_mpcu(models, env, layout, budget=args.budget)
    random_action = sample_actions(args.layouts, env, generator=torch.Generator().manual_seed(7))
    if args.save is not None:
        torch.save({"models": models, "layout": dict(layout), "mpcu": mpcu_action, "random": random_action}, args.save)
    print(f"\n{args.layouts} layouts        distractor  tower  toppled  aimed at distractor")
    for name, action in (("MPCu (gradient)", mpcu_action), ("uniform random", random_action)):
        r = outcome_row(env, layout, action)
        print(f"{name:<22}{r['distractor']:>10.3f}{r['tower']:>7.3f}{r['toppled']:>9.3f}{r['aimed']:>21.3f}")
    print(f"\n{args.heldout} held-out random  n   pose error  ball row  distractor row  seed spread")
    for name, count, total, ball, dis, spread in heldout_table(models, env, args.heldout):
        print(f"{name:<20}{count:>4}{total:>12.4f}{ball:>10.4f}{dis:>16.4f}{spread:>13.4f}")
    print(f"\n({time.perf_counter() - t0:.0f} s in all)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
