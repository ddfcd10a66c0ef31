"""The ``mpcu`` command line: env, generate, train, evaluate, error, mpc, explore, sweep, bench, demo.

Every failure the user can cause ends as one line on stderr (``mpcu: error: ...``) and exit
status 2; files are written atomically, so a failed command leaves no partial output.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NoReturn

from tqdm import tqdm

from mpcu.envs import ENV_NAMES, SCENE_NAMES, make_env
from mpcu.explore.config import STRATEGY_NAMES
from mpcu.learn.models import ATTENTIONS, MODEL_KINDS
from mpcu.plan.planners import PLANNERS
from mpcu.progress import Progress

EXIT_USAGE = 2


class CliError(Exception):
    """A user-facing failure: printed as one line, exit status 2."""


class HelpFormatter(argparse.HelpFormatter):
    """argparse's help, with each option's default appended (as ``ArgumentDefaultsHelpFormatter``) where there is
    one to show: not for ``None`` (the help says what happens), flags, or a help that names its default already."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (not action.option_strings or any(action.default is v for v in (None, False, argparse.SUPPRESS))
                or "default" in text):
            return text
        return f"{text} (default %(default)s)"


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"mpcu: error: {message} (see `{self.prog} --help`)\n")
        sys.exit(EXIT_USAGE)


@contextmanager
def progress_bar(desc: str, *, unit: str = "it") -> Iterator[Any]:
    """A tqdm bar on stderr, fed by the core's ``on_progress`` callback."""
    bars: list[tqdm[Any]] = []  # created on the first report, so an early error prints one line only
    phase: list[str] = []  # the phase the bar counts

    def on_progress(p: Progress) -> None:
        if not bars:
            bars.append(tqdm(desc=desc, unit=unit, dynamic_ncols=True, leave=False, total=p.total))
        bar = bars[0]
        if phase and phase[0] != p.phase:  # each phase counts its own units from 0
            bar.reset(total=p.total)
        phase[:] = [p.phase]
        bar.total = p.total
        if p.unit:
            bar.unit = p.unit
        bar.set_description(f"{desc} {p.phase}".strip())
        if p.metrics:
            bar.set_postfix({k: f"{v:.4g}" for k, v in p.metrics.items() if "heldout" in k or k == "lr"},
                            refresh=False)
        bar.update(p.step - bar.n)

    try:
        yield on_progress
    finally:
        for bar in bars:
            bar.close()


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _env_cmd(args: argparse.Namespace) -> None:
    if args.env_command == "list":
        for name in SCENE_NAMES:
            env = make_env(name)
            space = env.action_space
            bound = f"|a| <= {space.limit[0]:g}" if space.shape == "ball" else f"|a_i| <= {max(space.limit):g}"
            kind = "" if name in ENV_NAMES else "\tvariant (no shipped model)"
            print(f"{name}\trows={env.n_objects}\taction=[H={space.horizon}, A={space.dim}] ({space.size} numbers, "
                  f"{bound} {space.unit}){kind}")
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


def _generate_cmd(args: argparse.Namespace) -> None:
    from mpcu.data import GenerateConfig, generate

    config = GenerateConfig(env=args.env, n=args.n, seed=args.seed, chunk=args.chunk)
    make_env(config.env)
    if args.ray is None:
        with progress_bar("generate", unit="scenario") as on_progress:
            meta = generate(config, args.out, on_progress=on_progress)
    else:
        from mpcu.cluster.generate import RayExecutor, RayGenerationError
        from mpcu.cluster.ray import RayUnavailable, connect

        try:
            executor = RayExecutor(connect(args.ray or None), num_cpus=args.ray_cpus)
            with progress_bar("generate", unit="scenario") as on_progress:
                meta = generate(config, args.out, on_progress=on_progress, executor=executor)
        except (RayUnavailable, RayGenerationError) as exc:
            raise CliError(str(exc)) from exc
    print(f"wrote {meta['n']} {meta['env']} scenarios to {args.out}")


def _train_cmd(args: argparse.Namespace) -> None:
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
        data, out = load_dataset(args.data), Path(args.out)
        overrides = {k: getattr(args, k) for k in ("steps", "curiosity_steps", "batch_size", "seed", "hidden",
                                                   "model", "rollout_steps", "attention", "input_noise")
                     if getattr(args, k) is not None}
        config = dataclasses.replace(TrainConfig(), **overrides)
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


def _evaluate_cmd(args: argparse.Namespace) -> None:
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


def _error_cmd(args: argparse.Namespace) -> None:
    from mpcu.evaluate import held_out_cases, load_cases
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
    models = load_run(args.run or default_run_dir(args.env))
    s = {"env": env.name, **model_errors(models, env, cases).summary()}
    if args.json:
        print(json.dumps(s, indent=2))
    else:
        print(f"{s['cases']} {s['env']} cases ({s['hits']} hits): one-step pose error {s['one_step_pose']:.4f}; "
              f"targets one-step {s['one_step_position']:.4f} sizes / {s['one_step_rotation']:.4f} rad, "
              f"rollout at the end {s['rollout_position']:.4f} sizes / {s['rollout_rotation']:.4f} rad")


def _mpc_cmd(args: argparse.Namespace) -> None:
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


def _bench_cmd(args: argparse.Namespace) -> None:
    from mpcu import bench

    if args.section and "explore" in args.section:
        from mpcu.bench.explore import bench_explore

        bench_explore(args.env or ["tower2d"], print, root=args.runs, strategies=args.strategy or STRATEGY_NAMES,
                      seeds=args.seeds, workers=args.workers, rounds=args.rounds,
                      plot_path=args.plot or "bench-explore.png")
        args.section = [s for s in args.section if s != "explore"]
        if not args.section:
            return
    bench.run(sections=args.section, episodes=args.episodes, envs=args.env or list(ENV_NAMES),
              data=args.data, out=print, plot=args.plot or "bench-dimension.png")


def _explore_cmd(args: argparse.Namespace) -> None:
    from mpcu.explore.config import ExploreConfig
    from mpcu.explore.loop import explore

    fields = ("rounds", "per_round", "initial", "steps", "curiosity_steps", "budget", "model", "test_n")
    overrides = {k: getattr(args, k) for k in fields if getattr(args, k) is not None}
    config = ExploreConfig(env=args.env, strategy=args.strategy, seed=args.seed, **overrides)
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


def _strategy_list(text: str) -> list[str]:
    names = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [n for n in names if n not in STRATEGY_NAMES]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"unknown strategy {(unknown or [text])[0]!r} (choose from "
                                         f"{', '.join(STRATEGY_NAMES)})")
    return names


def _non_negative(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {value}")
    return value


def _sweep_cmd(args: argparse.Namespace) -> int:
    from mpcu.cluster.ray import RayUnavailable
    from mpcu.cluster.sweep import Executor, LocalExecutor, RayExecutor, grid, sweep

    fields = ("rounds", "per_round", "initial", "steps", "curiosity_steps", "budget", "model", "test_n")
    overrides = {k: getattr(args, k) for k in fields if getattr(args, k) is not None}
    specs = grid(args.out, args.env, args.strategies or STRATEGY_NAMES, args.seeds, **overrides)  # checked, none run
    executor: Executor
    if args.ray is None:
        executor = LocalExecutor(args.workers)
    else:
        try:
            executor = RayExecutor(args.ray or None, num_cpus=args.ray_cpus)
        except RayUnavailable as exc:
            raise CliError(str(exc)) from exc
    with progress_bar("sweep", unit="run") as on_progress:
        result = sweep(args.out, specs, executor, max_retries=args.retries, on_progress=on_progress)
    for line in result.tables:
        print(line)
    ran = [r for r in result.records if not r.reused]
    nodes = {r.attempts[-1].node for r in ran if r.attempts and r.attempts[-1].node}
    print(f"\nsweep of {len(specs)} runs ({executor.backend}): {len(specs) - len(result.failed)} succeeded "
          f"({len(specs) - len(ran)} already finished), {len(result.failed)} failed, in {result.wall_s:.0f} s on "
          f"{len(nodes)} node{'s' if len(nodes) != 1 else ''}")
    for r in result.failed:
        print(f"  failed {r.spec.key} after {len(r.attempts)} attempts: {r.error}")
    print(f"wrote {result.manifest}")
    return 1 if result.failed else 0


def _demo_cmd(args: argparse.Namespace) -> None:
    from mpcu import demo

    demo.run(env=args.env, scenarios=args.n, steps=args.steps, episodes=args.episodes, out=print)


def build_parser() -> argparse.ArgumentParser:
    from mpcu.explore.config import ExploreConfig
    from mpcu.learn.train import TrainConfig

    trained, explored = TrainConfig(), ExploreConfig()
    p = _Parser(prog="mpcu", description="Model Predictive Curiosity lab (MuJoCo + torch). `mpcu COMMAND --help` "
                "shows a command's options and their defaults.")
    # Each command's help is its one line in `mpcu --help` (app/cli.py adds `serve`); its description, its page.
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="COMMAND", title="commands")

    e = sub.add_parser("env", help="list scenes, or export one for plain MuJoCo",
                       description="List the scenes, or export one scene's MJCF and every constant a "
                       "plain-MuJoCo replay needs.")
    esub = e.add_subparsers(dest="env_command", required=True, parser_class=_Parser, metavar="ACTION",
                            help="list or export")
    esub.add_parser("list", help="every scene: the main ones, then the research variants",
                    description="Every scene: the main ones, then the research variants (no shipped model).")
    ex = esub.add_parser("export", help="the scene's MJCF and every constant a plain-MuJoCo replay needs",
                         description="The scene's MJCF and every constant a plain-MuJoCo replay needs.")
    ex.add_argument("env", choices=SCENE_NAMES, help="the scene")
    ex.add_argument("--json", action="store_true", help="print one JSON object")
    e.set_defaults(func=_env_cmd)

    g = sub.add_parser("generate", help="simulate random layouts x random actions",
                       description="Simulate random layouts x random actions in MuJoCo; write a dataset (.npz).")
    g.add_argument("--env", required=True, choices=SCENE_NAMES, help="the scene")
    g.add_argument("--n", type=_positive, required=True, help="scenarios")
    g.add_argument("--seed", type=int, default=0, help="seed of the layouts and actions")
    g.add_argument("--out", required=True, help="output .npz file")
    g.add_argument("--chunk", type=_positive, default=2048, help="scenarios per simulated chunk")
    g.add_argument("--ray", nargs="?", const="", metavar="ADDRESS", help="simulate the chunks as Ray tasks on the "
                   "cluster at ADDRESS (HOST:PORT, or auto); bare --ray: a private Ray on this machine's cores. "
                   "Same file as without")
    g.add_argument("--ray-cpus", type=_positive, default=1, help="--ray: CPUs (MuJoCo threads) per task")
    g.set_defaults(func=_generate_cmd)

    t = sub.add_parser("train", help="train the dynamics and curiosity models",
                       description="Train the dynamics model on 70% of a dataset, the curiosity model on its "
                       "errors on 20% it never saw, and check both on the last 10%; write a run directory.")
    t.add_argument("--data", help="dataset from `mpcu generate`")
    t.add_argument("--out", help="run directory to write (--preset default without --out: the shipped model's "
                   "folder)")
    t.add_argument("--preset", choices=["default"], help="make the shipped default model (50,000 scenarios)")
    t.add_argument("--env", choices=SCENE_NAMES, help="scene (with --preset default; else checks the dataset's)")
    t.add_argument("--steps", type=_positive, help=f"dynamics optimiser steps (default {trained.steps})")
    t.add_argument("--curiosity-steps", type=_positive,
                   help=f"curiosity optimiser steps (default {trained.curiosity_steps})")
    t.add_argument("--batch-size", type=_positive, help=f"scenarios per optimiser step (default {trained.batch_size})")
    t.add_argument("--hidden", type=_positive, help="dynamics hidden width (the transformer's token width: try 64; "
                   f"default {trained.hidden})")
    t.add_argument("--seed", type=int, help=f"seed of the split, initialisation and batches (default {trained.seed})")
    t.add_argument("--model", choices=MODEL_KINDS, help="dynamics model: mlp (a fixed N) or transformer (any N; "
                   f"default {trained.model})")
    t.add_argument("--rollout-steps", type=_positive, help="train on k-step open-loop rollouts (default "
                   f"{trained.rollout_steps}: one step)")
    t.add_argument("--attention", choices=ATTENTIONS, help="the transformer's attention over the other objects: "
                   f"softmax, or sigmoid gates whose messages add (default {trained.attention})")
    t.add_argument("--input-noise", type=float, help="noise injection: input noise in per-step changes (default "
                   f"{trained.input_noise:g}: none)")
    t.set_defaults(func=_train_cmd)

    v = sub.add_parser("evaluate", help="plan actions and measure interaction in MuJoCo",
                       description="Plan each case's action with a planner over the curiosity objective, simulate "
                       "it in MuJoCo and report interaction rates before and after planning.")
    v.add_argument("--env", required=True, choices=ENV_NAMES, help="the scene")
    v.add_argument("--planner", required=True, choices=sorted(PLANNERS), help="how actions are searched")
    v.add_argument("--run", help="run directory (default: the shipped model)")
    v.add_argument("--cases", help='JSON file {"env": ..., "cases": [{<layout arrays>, "action": [H][A]}, ...]}; '
                   "format with an example per scene in mpcu/evaluate.py's docstring")
    v.add_argument("--episodes", type=_positive, help="random held-out cases (default 200)")
    v.add_argument("--seed", type=int, default=0, help="seed of the random cases and the planner")
    v.add_argument("--budget", type=_positive, help="model transitions per decision (a backward pass counts as "
                   "two; default: 1024 candidates' worth, 1024 on the towers, 20480 on the arms)")
    v.add_argument("--horizon", type=_positive, help="action steps of the scene variant (arms; default: the scene's)")
    v.add_argument("--json", action="store_true", help="print the summary as JSON")
    v.add_argument("--export", help="write per-case qpos, qvel, actions, displacements, events to this JSON file")
    v.set_defaults(func=_evaluate_cmd)

    b = sub.add_parser("bench", help="the project's figures, compared side by side",
                       description="The project's figures, compared side by side: planners, calibration, scenes, "
                       "budgets, the white-noise trap, and (by --section) generation, training, action dimension, "
                       "MPC, the privileged heuristic and the explore loop.")
    b.add_argument("--section", action="append", choices=["planners", "budget", "trap", "calibration", "scenes",
                                                         "generate", "train", "dimension", "mpc",
                                                         "privileged", "explore", "ray"],
                   help="repeatable; default: planners, calibration, scenes, budget, trap")
    b.add_argument("--env", action="append", choices=SCENE_NAMES,
                   help="repeatable; default: every main scene (explore: tower2d)")
    b.add_argument("--runs", default="bench-explore", help="explore: root of the run directories (resumed; default "
                   "bench-explore)")
    b.add_argument("--strategy", action="append", choices=STRATEGY_NAMES, help="explore: repeatable; default: all")
    b.add_argument("--seeds", type=_positive, default=5, help="explore: seeds per strategy")
    b.add_argument("--workers", type=_positive, default=2, help="explore: runs at once")
    b.add_argument("--rounds", type=_positive, help=f"explore: rounds per run (default {explored.rounds})")
    b.add_argument("--episodes", type=_positive, default=500, help="cases per figure")
    b.add_argument("--data", help="dataset directory for the train section (default: generate)")
    b.add_argument("--plot", help="PNG the dimension section writes, and PNG.json with every cell (default "
                   "bench-dimension.png); explore: its learning curves (default bench-explore.png)")
    b.set_defaults(func=_bench_cmd)

    r = sub.add_parser("error", help="a model's one-step and rollout errors vs MuJoCo",
                       description="A dynamics model's one-step and open-loop rollout errors against MuJoCo on "
                       "given cases, held-out episodes or a fixed test set.")
    r.add_argument("--env", required=True, choices=SCENE_NAMES, help="the scene")
    r.add_argument("--run", help="run directory (default: the shipped model)")
    r.add_argument("--cases", help="cases file, as for evaluate (each case's action is simulated and predicted)")
    r.add_argument("--episodes", type=_positive, help="random held-out cases (default 200)")
    r.add_argument("--seed", type=int, default=0, help="seed of the random held-out cases")
    r.add_argument("--testset", choices=["uniform", "aimed"], help="the project's fixed test set of the scene "
                   "(mpcu/learn/testsets.py: random actions, or interaction-rich ones aimed at the objects)")
    r.add_argument("--n", type=_positive, default=1000, help="cases of the test set (default 1000)")
    r.add_argument("--json", action="store_true", help="print the errors as JSON")
    r.set_defaults(func=_error_cmd)

    c = sub.add_parser("mpc", help="goal-reaching MPC in closed loop",
                       description="Goal-reaching MPC in closed loop: plan with the dynamics model, act k steps in "
                       "MuJoCo, re-plan from the true state; success is judged in MuJoCo.")
    c.add_argument("--env", required=True, choices=ENV_NAMES, help="the scene")
    c.add_argument("--planner", required=True, choices=sorted(PLANNERS), help="how actions are searched")
    c.add_argument("--run", help="run directory (default: the shipped model)")
    c.add_argument("--episodes", type=_positive, help="random reachable goals (default 100)")
    c.add_argument("--seed", type=int, default=0, help="seed of the goals and the planner")
    c.add_argument("--budget", type=_positive, help="model transitions per re-plan (one candidate costs T = 20; "
                   "a backward pass counts as two; default 20480)")
    c.add_argument("--object", help="row to bring to the goal (arm3d: sphere, box0, cylinder; default: the sphere, "
                   "the ball)")
    c.add_argument("--goals", help='JSON file {"env": ..., "cases": [{<layout arrays>, "goal": [x, y(, z)]}, ...]}; '
                   "format in mpcu/plan/goals.py's docstring")
    c.add_argument("--replan-every", type=_positive, help="control steps executed per plan (default: 5 on the "
                   "arms, 20 = one push on the towers)")
    c.add_argument("--time-limit", type=_positive, help="control steps per episode (default 60 = 3 s)")
    c.add_argument("--running", type=float, help="weight of the squared distance along the predicted rollout "
                   "(default 0)")
    c.add_argument("--effort", type=float, help="weight of the mean squared action in bound units (default 0.01)")
    c.add_argument("--json", action="store_true", help="print the summary as JSON")
    c.add_argument("--export", help="write every episode (layout, initial qpos/qvel, goal, executed controls, "
                   "qpos after each chunk, final position, success) to this JSON file")
    c.set_defaults(func=_mpc_cmd)

    x = sub.add_parser("explore", help="the self-supervised loop (choose, simulate, retrain)",
                       description="The self-supervised loop: each round, choose actions by a strategy, simulate "
                       "them, retrain, and score on the fixed test sets.")
    x.add_argument("--env", required=True, choices=SCENE_NAMES, help="the scene")
    x.add_argument("--strategy", required=True, choices=STRATEGY_NAMES, help="how each round's actions are chosen")
    x.add_argument("--out", required=True, help="run directory (resumed when it holds the same run)")
    x.add_argument("--seed", type=int, default=0, help="seed of the data, layouts, planners and training")
    x.add_argument("--rounds", type=_positive, help=f"rounds after the initial random data (default {explored.rounds})")
    x.add_argument("--per-round", type=_positive, help=f"scenarios added per round (default {explored.per_round})")
    x.add_argument("--initial", type=_positive, help=f"random scenarios of round 0 (default {explored.initial})")
    x.add_argument("--steps", type=_positive, help=f"dynamics optimiser steps per round (default {explored.steps})")
    x.add_argument("--curiosity-steps", type=_positive,
                   help=f"curiosity optimiser steps per round (default {explored.curiosity_steps})")
    x.add_argument("--budget", type=_positive, help="model transitions per decision (default 256 candidates' worth)")
    x.add_argument("--model", choices=MODEL_KINDS, help=f"dynamics model kind (default {explored.model})")
    x.add_argument("--test-n", type=_positive, help=f"cases per fixed test set (default {explored.test_n})")
    x.set_defaults(func=_explore_cmd)

    w = sub.add_parser("sweep", help="explore runs of scenes x strategies x seeds, local or on Ray",
                       description="A grid of explore runs (every --env x strategy x seed), each into its "
                       "directory under ROOT (as `mpcu bench --section explore` lays them out and reads them; "
                       "finished runs are kept, partial ones resume), in local processes or one Ray task per run. "
                       "A failed run is retried, then reported; the others go on. Ends with the explore table per "
                       "scene and ROOT/manifest.json (every run: config, status, error, attempts, node, wall time); "
                       "exit status 1 if a run failed. On Ray, ROOT must be a path every node sees (shared storage).")
    w.add_argument("--env", required=True, action="append", choices=SCENE_NAMES, help="a scene; repeatable")
    w.add_argument("--strategies", type=_strategy_list, metavar="A,B,...",
                   help=f"comma-separated strategies (default: all: {','.join(STRATEGY_NAMES)})")
    w.add_argument("--seeds", type=_positive, default=5, metavar="N", help="seeds 0..N-1 per strategy")
    w.add_argument("--out", required=True, metavar="ROOT", help="root of the run directories (resumed)")
    w.add_argument("--rounds", type=_positive, help=f"rounds after the initial random data (default {explored.rounds})")
    w.add_argument("--per-round", type=_positive, help=f"scenarios added per round (default {explored.per_round})")
    w.add_argument("--initial", type=_positive, help=f"random scenarios of round 0 (default {explored.initial})")
    w.add_argument("--steps", type=_positive, help=f"dynamics optimiser steps per round (default {explored.steps})")
    w.add_argument("--curiosity-steps", type=_positive,
                   help=f"curiosity optimiser steps per round (default {explored.curiosity_steps})")
    w.add_argument("--budget", type=_positive, help="model transitions per decision (default 256 candidates' worth)")
    w.add_argument("--model", choices=MODEL_KINDS, help=f"dynamics model kind (default {explored.model})")
    w.add_argument("--test-n", type=_positive, help=f"cases per fixed test set (default {explored.test_n})")
    w.add_argument("--ray", nargs="?", const="", metavar="ADDRESS", help="run each as a Ray task on the cluster at "
                   "ADDRESS (HOST:PORT, or auto); bare --ray: a private Ray on this machine's cores")
    w.add_argument("--ray-cpus", type=_positive, default=1, help="--ray: CPUs each run's task needs")
    w.add_argument("--workers", type=_positive, default=2, help="local runs at once (without --ray)")
    w.add_argument("--retries", type=_non_negative, default=2, help="retries of a failed run (a lost worker or "
                   "node, or an exception), then it is reported failed")
    w.set_defaults(func=_sweep_cmd)

    d = sub.add_parser("demo", help="short end-to-end run: generate, train, evaluate",
                       description="A short end-to-end run in a temporary folder: simulate scenarios in MuJoCo, "
                       "train a dynamics and a curiosity model on them, then compare the interaction rates of random "
                       "actions and MPCu's on held-out layouts, with this model and the shipped one. A few minutes.")
    d.add_argument("--env", choices=ENV_NAMES, default="tower2d", help="the scene")
    d.add_argument("--n", type=_positive, default=6000, help="scenarios to generate")
    d.add_argument("--steps", type=_positive, default=3000, help="dynamics optimiser steps; the curiosity model "
                   "trains half as many, at least 500")
    d.add_argument("--episodes", type=_positive, default=200, help="held-out layouts each planner is judged on")
    d.set_defaults(func=_demo_cmd)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mpcu`` console script."""
    from mpcu.evaluate import CasesError
    from mpcu.storage import CheckpointError, DatasetError

    args = build_parser().parse_args(argv)
    try:
        status = args.func(args)  # None, or a command's own exit status (sweep: 1 if a run failed)
    except (CliError, CasesError, CheckpointError, DatasetError, ValueError, OSError, ImportError) as exc:
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        sys.stderr.write(f"mpcu: error: {message}\n")
        return EXIT_USAGE
    except KeyboardInterrupt:
        sys.stderr.write("mpcu: interrupted\n")
        return 130
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
