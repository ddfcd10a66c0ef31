"""The ``mpcu`` commands but ``sweep`` (:mod:`mpcu.cli.sweep`): each takes its parsed arguments, prints its result
and raises :class:`~mpcu.cli.common.CliError` (or the core's ``ValueError``) for what the user got wrong."""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from mpcu.cli.common import CliError, explore_options, given, progress_bar, train_options
from mpcu.envs import ENV_NAMES, SCENE_NAMES, make_env
from mpcu.explore.config import STRATEGY_NAMES


def env_cmd(args: argparse.Namespace) -> None:
    if args.env_command == "list":
        for name in SCENE_NAMES:
            env = make_env(name)
            space = env.action_space
            bound = f"|a| <= {space.limit[0]:g}" if space.shape == "ball" else f"|a_i| <= {max(space.limit):g}"
            kind = "" if name in ENV_NAMES else "\tvariant (no shipped model)"
            print(f"{name}\trows={env.n_objects}\taction=[H={space.horizon}, A={space.dim}] ({space.size} numbers, "
                  f"{bound} {space.unit}){kind}")
        return
    if args.env_command == "rates":
        from mpcu.sim import default_threads, random_action_rates

        for name in args.env or ENV_NAMES:
            env = make_env(name)
            rates = random_action_rates(env, n=args.n, seed=args.seed)
            if args.json:
                print(json.dumps({"env": name, "n": args.n, "seed": args.seed, "threads": default_threads(), **rates}))
            else:
                print(f"{name}: {args.n} random scenarios (action {env.action_space.size} numbers): "
                      + ", ".join(f"{k} {v:.4g}" for k, v in rates.items()) + f" ({default_threads()} threads)")
        return
    env = make_env(args.env)
    doc = env.export()
    if args.json:
        print(json.dumps(doc))
    else:
        for key, value in doc.items():
            if key != "mjcf":
                print(f"{key}: {value}")
        print(f"mjcf: {len(doc['mjcf'])} characters (use --json)")


def generate_cmd(args: argparse.Namespace) -> None:
    from mpcu.data import GenerateConfig, generate

    config = GenerateConfig(env=args.env, n=args.n, seed=args.seed, chunk=args.chunk)
    if args.ray is None and args.ray_resources is not None:
        raise CliError("--ray-resources needs --ray")
    make_env(config.env)
    if args.ray is None:
        with progress_bar("generate", unit="scenario") as on_progress:
            meta = generate(config, args.out, on_progress=on_progress)
    else:
        from mpcu.cluster.generate import RayExecutor, RayGenerationError
        from mpcu.cluster.ray import RayUnavailable, connect

        try:
            options = {"resources": args.ray_resources} if args.ray_resources else None
            executor = RayExecutor(connect(args.ray or None), num_cpus=args.ray_cpus, options=options)
            with progress_bar("generate", unit="scenario") as on_progress:
                meta = generate(config, args.out, on_progress=on_progress, executor=executor)
        except (RayUnavailable, RayGenerationError) as exc:
            raise CliError(str(exc)) from exc
    print(f"wrote {meta['n']} {meta['env']} scenarios to {args.out}")


def train_cmd(args: argparse.Namespace) -> None:
    import dataclasses

    from mpcu.data import GenerateConfig, generate
    from mpcu.learn.train import TrainConfig, default_preset, train
    from mpcu.storage import default_run_dir, load_dataset, save_run

    if args.preset == "default":
        if args.env is None:
            raise CliError("--preset default needs --env (the scene whose shipped model to make)")
        make_env(args.env)
        out = Path(args.out) if args.out else default_run_dir(args.env)
        with tempfile.TemporaryDirectory() as tmp:
            data_path = args.data or str(Path(tmp) / "default.npz")
            if args.data is None:
                with progress_bar("generate", unit="scenario") as on_progress:
                    generate(GenerateConfig(env=args.env, n=50_000, seed=0), data_path, on_progress=on_progress)
            data = load_dataset(data_path)
        config = default_preset(args.env)
    else:
        if args.data is None or args.out is None:
            raise CliError("train needs --data FILE and --out RUN_DIR (or --preset default --env ENV)")
        config = dataclasses.replace(TrainConfig(), **given(args, train_options()))  # the options before the file
        data, out = load_dataset(args.data), Path(args.out)
    if args.env is not None and data.meta["env"] != args.env:
        raise CliError(f"dataset is for {data.meta['env']}, not --env {args.env}")
    with progress_bar("train", unit="step") as on_progress:
        result = train(data, config, on_progress=on_progress)
    save_run(out, result.models, history=result.history, summary=result.summary)
    s = result.summary
    print(f"trained {data.meta['env']} on {int(s['train_scenarios'])} scenarios in {s['train_seconds']:.0f} s")
    first = result.history[0]
    print(f"  dynamics loss   train {first['dynamics_loss']:.4f} -> "
          f"{_last(result.history, 'dynamics_loss'):.4f}   held-out {s['heldout_dynamics_loss']:.4f}")
    print(f"  dynamics pose error (held-out, box edges + rad) {s['heldout_dynamics_pose_error']:.4f}")
    print(f"  curiosity loss  train {_last(result.history, 'curiosity_loss'):.4f}   "
          f"held-out {s['heldout_curiosity_loss']:.4f}")
    print(f"wrote {out}/model.pt and {out}/config.json")


def _last(history: list[dict[str, float]], key: str) -> float:
    return next(row[key] for row in reversed(history) if key in row)


def evaluate_cmd(args: argparse.Namespace) -> None:
    from mpcu.evaluate import EvalConfig, evaluate, export_records, load_cases
    from mpcu.plan.planners import make_planner
    from mpcu.storage import default_run_dir, load_run, write_json

    make_planner(args.planner)
    if args.cases is not None and (args.episodes is not None):
        raise CliError("give either --cases FILE or --episodes N, not both")
    config = EvalConfig(env=args.env, planner=args.planner, budget=args.budget,
                        episodes=args.episodes or 200, seed=args.seed, horizon=args.horizon)
    env = make_env(args.env, args.horizon)
    cases = load_cases(args.cases, env) if args.cases is not None else None
    models = load_run(args.run or default_run_dir(args.env))
    with progress_bar(f"evaluate {args.planner}", unit="case") as on_progress:
        result = evaluate(config, models, cases, on_progress=on_progress)
    if args.export:
        write_json(args.export, export_records(result, env))
    if args.json:
        print(json.dumps(result.summary, indent=2))
    else:
        s = result.summary
        events = ", ".join(f"{k.removesuffix('_rate')} {v:.3f}" for k, v in s.items()
                           if k.endswith("_rate") and not k.startswith("pre_") and "interaction" not in k)
        print(f"{s['planner']} on {s['cases']} {s['env']} cases: interaction {s['interaction_rate']:.3f} "
              f"(pre-MPCu {s['pre_interaction_rate']:.3f}), multi {s['multi_interaction_rate']:.3f}, {events}, "
              f"objective {s['objective_mean']:.3f}, {s['model_evaluations']:.0f} model transitions, "
              f"{s['decision_ms_median']:.1f} ms/decision")


def error_cmd(args: argparse.Namespace) -> None:
    from mpcu.evaluate import held_out_cases, load_cases
    from mpcu.learn.ensemble import mean_of
    from mpcu.learn.errors import model_errors
    from mpcu.learn.testsets import fixed_cases
    from mpcu.storage import default_run_dir, load_run

    if sum(x is not None for x in (args.cases, args.episodes, args.testset)) > 1:
        raise CliError("give one of --cases FILE, --episodes N or --testset KIND")
    env = make_env(args.env)
    if args.cases is not None:
        cases = load_cases(args.cases, env)
    elif args.testset is not None:
        cases = fixed_cases(env, args.testset, args.n)
    else:
        cases = held_out_cases(env, args.episodes or 200, seed=args.seed)
    runs = args.run or [default_run_dir(args.env)]
    models = mean_of([load_run(run) for run in runs])  # a ValueError is the CLI's one-line error
    errors = model_errors(models, env, cases)
    s = {"env": env.name, "runs": len(runs), **errors.summary(), "per_object": errors.per_object()}
    if args.json:
        print(json.dumps(s, indent=2))
    else:
        model = f"the mean of {len(runs)} runs on " if len(runs) > 1 else ""
        print(f"{model}{s['cases']} {s['env']} cases ({s['hits']} hits): one-step pose error {s['one_step_pose']:.4f}; "
              f"targets one-step {s['one_step_position']:.4f} sizes / {s['one_step_rotation']:.4f} rad, "
              f"rollout at the end {s['rollout_position']:.4f} sizes / {s['rollout_rotation']:.4f} rad")
        print("per target, one-step and rollout at the end: " + ", ".join(
            f"{name} {e['one_step_position']:.4f} / {e['one_step_rotation']:.4f} and {e['rollout_position']:.4f} / "
            f"{e['rollout_rotation']:.4f}" for name, e in s["per_object"].items()))


def mpc_cmd(args: argparse.Namespace) -> None:
    import dataclasses

    from mpcu.plan.goals import load_goals, sample_goals
    from mpcu.plan.mpc import MPCConfig, export_episodes, run_mpc
    from mpcu.storage import default_run_dir, load_run, write_json

    if args.goals is not None and args.episodes is not None:
        raise CliError("give either --goals FILE or --episodes N, not both")
    options = {k: getattr(args, k) for k in ("budget", "replan_every", "time_limit", "object", "running", "effort")
               if getattr(args, k) is not None}
    config = MPCConfig(env=args.env, planner=args.planner, episodes=args.episodes or 100, seed=args.seed, **options)
    env = make_env(config.env)
    row = config.row(env)
    models = load_run(args.run or default_run_dir(args.env))
    if args.goals is not None:
        goals = load_goals(args.goals, env, row=row)
        config = dataclasses.replace(config, episodes=len(goals))
    else:
        try:
            goals = sample_goals(env, config.episodes, row=row, seed=config.seed)
        except RuntimeError as exc:  # no reachable goal in the bounded tries: the scene cannot give this goal
            raise CliError(str(exc)) from exc
    with progress_bar(f"mpc {config.planner}", unit="episode") as on_progress:
        result = run_mpc(config, models, goals, on_progress=on_progress)
    if args.export:
        write_json(args.export, export_episodes(result, config))
    s = result.summary
    if args.json:
        print(json.dumps(s, indent=2))
    else:
        print(f"{s['planner']} on {s['episodes']} {s['env']} goals ({s['object']}): success {s['success_rate']:.3f}, "
              f"final distance median {s['final_distance_median_m']:.3f} m ({s['final_distance_median_sizes']:.2f} "
              f"sizes; start {s['initial_distance_median_m']:.3f} m), {s['plan_ms_median']:.1f} ms/re-plan, "
              f"{s['replans']} re-plans of {s['budget']} model transitions")


def bench_cmd(args: argparse.Namespace) -> None:
    from mpcu import bench

    if args.section and "explore" in args.section:
        from tqdm import tqdm

        from mpcu.bench.explore import bench_explore

        with progress_bar("bench explore", unit="run") as on_progress:  # lines go through tqdm: the bar stays whole
            bench_explore(args.env or ["tower2d"], tqdm.write, root=args.runs,
                          strategies=args.strategy or STRATEGY_NAMES, seeds=args.seeds, workers=args.workers,
                          rounds=args.rounds, long_rounds=args.long_rounds, long_steps=args.long_steps,
                          plot_path=args.plot or "bench-explore.png",
                          on_progress=on_progress, **({} if args.steps is None else {"steps": args.steps}))
        args.section = [s for s in args.section if s != "explore"]
        if not args.section:
            return
    bench.run(sections=args.section, episodes=args.episodes, envs=args.env or list(ENV_NAMES),
              data=args.data, out=print, plot=args.plot or "bench-dimension.png")


def explore_cmd(args: argparse.Namespace) -> None:
    from mpcu.explore.config import ExploreConfig
    from mpcu.explore.loop import explore

    config = ExploreConfig(env=args.env, strategy=args.strategy, seed=args.seed, **given(args, explore_options()))
    with progress_bar(f"explore {config.strategy}", unit="round") as on_progress:
        result = explore(config, args.out, on_progress=on_progress)
    last = result.rows[-1]
    print(f"explored {config.env} with {config.strategy}: {last['scenarios']} scenarios in "
          f"{last['elapsed_s']:.0f} s over {len(result.rows) - 1} rounds")
    for kind in ("uniform", "aimed"):
        print(f"  {kind:7s} test set: one-step pose error {last[f'{kind}_one_step_pose']:.4f}, rollout at the end: "
              f"position {last[f'{kind}_rollout_position']:.3f} sizes, "
              f"rotation {last[f'{kind}_rollout_rotation']:.3f} rad")
    print(f"  curiosity calibration: Spearman {last['curiosity_spearman']:.3f}, bias {last['curiosity_bias']:+.3f}")
    print(f"  collected interaction {last['collected_interaction_rate']:.2f} in the last round")
    print(f"wrote {args.out}/curves.json")


def demo_cmd(args: argparse.Namespace) -> None:
    from mpcu import demo

    demo.run(env=args.env, scenarios=args.n, steps=args.steps, episodes=args.episodes, out=print)
