"""The ``mpcu`` command line: env, generate, train, evaluate, error, mpc, explore, sweep, bench, demo.

Every failure the user can cause ends as one line on stderr (``mpcu: error: ...``) and exit
status 2; files are written atomically, so a failed command leaves no partial output. The commands live in
:mod:`mpcu.cli.commands` and :mod:`mpcu.cli.sweep`; what they share (errors, help, progress bars, the options
several commands take) in :mod:`mpcu.cli.common`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from mpcu.cli import commands
from mpcu.cli.common import (
    EXIT_USAGE,
    CliError,
    HelpFormatter,
    Parser,
    add_options,
    explore_options,
    model_options,
    positive,
    progress_bar,
    resources,
    scene_steps,
    train_options,
)
from mpcu.cli.sweep import add_parser as sweep_parser
from mpcu.envs import ENV_NAMES, SCENE_NAMES
from mpcu.explore.config import STRATEGY_NAMES

__all__ = ["EXIT_USAGE", "CliError", "HelpFormatter", "build_parser", "main", "progress_bar"]


def build_parser() -> argparse.ArgumentParser:
    from mpcu.explore.config import ExploreConfig

    explored = ExploreConfig()
    p = Parser(prog="mpcu", description="Model Predictive Curiosity lab (MuJoCo + torch). `mpcu COMMAND --help` "
                "shows a command's options and their defaults.")
    # Each command's help is its one line in `mpcu --help` (app/cli.py adds `serve`); its description, its page.
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser, metavar="COMMAND", title="commands")

    e = sub.add_parser("env", help="list, export or measure the scenes",
                       description="List the scenes, export one scene's MJCF and every constant a plain-MuJoCo "
                       "replay needs, or measure what random actions do in a scene.")
    esub = e.add_subparsers(dest="env_command", required=True, parser_class=Parser, metavar="ACTION",
                            help="list, export or rates")
    esub.add_parser("list", help="every scene: the main ones, then the research variants",
                    description="Every scene: the main ones, then the research variants (no shipped model).")
    ex = esub.add_parser("export", help="the scene's MJCF and every constant a plain-MuJoCo replay needs",
                         description="The scene's MJCF and every constant a plain-MuJoCo replay needs.")
    ex.add_argument("env", choices=SCENE_NAMES, help="the scene")
    ex.add_argument("--json", action="store_true", help="print one JSON object")
    er = esub.add_parser("rates", help="what random actions do in a scene, and how fast it simulates",
                         description="What the scene's random actions do (the share that touch an object, topple, "
                         "...) and how fast it simulates: every core, and one thread in C.")
    er.add_argument("--env", action="append", choices=SCENE_NAMES, help="repeatable; default: every main scene")
    er.add_argument("--n", type=positive, default=2000, help="random scenarios per scene")
    er.add_argument("--seed", type=int, default=0, help="seed of the layouts and actions")
    er.add_argument("--json", action="store_true", help="print one JSON object per scene")
    e.set_defaults(func=commands.env_cmd)

    g = sub.add_parser("generate", help="simulate random layouts x random actions",
                       description="Simulate random layouts x random actions in MuJoCo; write a dataset (.npz).")
    g.add_argument("--env", required=True, choices=SCENE_NAMES, help="the scene")
    g.add_argument("--n", type=positive, required=True, help="scenarios")
    g.add_argument("--seed", type=int, default=0, help="seed of the layouts and actions")
    g.add_argument("--out", required=True, help="output .npz file")
    g.add_argument("--chunk", type=positive, default=2048, help="scenarios per simulated chunk")
    g.add_argument("--ray", nargs="?", const="", metavar="ADDRESS", help="simulate the chunks as Ray tasks on the "
                   "cluster at ADDRESS (HOST:PORT, or auto); bare --ray: a private Ray on this machine's cores. "
                   "Same file as without")
    g.add_argument("--ray-cpus", type=positive, default=1, help="--ray: CPUs (MuJoCo threads) per task")
    g.add_argument("--ray-resources", type=resources, metavar="JSON", help="--ray: custom resources each task needs, "
                   "e.g. '{\"worker\": 1}' (only nodes that offer them simulate)")
    g.set_defaults(func=commands.generate_cmd)

    t = sub.add_parser("train", help="train the dynamics and curiosity models",
                       description="Train the dynamics model on 70% of a dataset, the curiosity model on its "
                       "errors on 20% it never saw, and check both on the last 10%; write a run directory.")
    t.add_argument("--data", help="dataset from `mpcu generate`")
    t.add_argument("--out", help="run directory to write (--preset default without --out: the shipped model's "
                   "folder)")
    t.add_argument("--preset", choices=["default"], help="make the shipped default model (50,000 scenarios)")
    t.add_argument("--env", choices=SCENE_NAMES, help="scene (with --preset default; else checks the dataset's)")
    add_options(t, train_options())
    t.set_defaults(func=commands.train_cmd)

    v = sub.add_parser("evaluate", help="plan actions and measure interaction in MuJoCo",
                       description="Plan each case's action with a planner over the curiosity objective, simulate "
                       "it in MuJoCo and report interaction rates before and after planning.")
    model_options(v, ENV_NAMES, planner=True)
    v.add_argument("--cases", help='JSON file {"env": ..., "cases": [{<layout arrays>, "action": [H][A]}, ...]}; '
                   "format with an example per scene in mpcu/evaluate.py's docstring")
    v.add_argument("--episodes", type=positive, help="random held-out cases (default 200)")
    v.add_argument("--seed", type=int, default=0, help="seed of the random cases and the planner")
    v.add_argument("--budget", type=positive, help="model transitions per decision (a backward pass counts as "
                   "two; default: 1024 candidates' worth, 1024 on the towers, 20480 on the arms)")
    v.add_argument("--horizon", type=positive, help="action steps of the scene variant (arms; default: the scene's)")
    v.add_argument("--json", action="store_true", help="print the summary as JSON")
    v.add_argument("--export", help="write per-case qpos, qvel, actions, displacements, events to this JSON file")
    v.set_defaults(func=commands.evaluate_cmd)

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
    b.add_argument("--seeds", type=positive, default=5, help="explore: seeds per strategy")
    b.add_argument("--workers", type=positive, default=2, help="explore: runs at once")
    b.add_argument("--rounds", type=positive, help=f"explore: rounds per run (default {explored.rounds})")
    b.add_argument("--steps", type=positive, help=f"explore: every run's dynamics steps a round (default: the "
                   f"scene's, {scene_steps()})")
    b.add_argument("--long-rounds", type=positive, help="explore: also run the baselines among the strategies "
                   "(random, privileged) for this many rounds under RUNS/long, and set every strategy against them "
                   "at equal wall time")
    b.add_argument("--long-steps", type=positive, help="explore: the long runs' dynamics steps a round (default: "
                   "the runs' own), so a baseline may spend its seconds on training too")
    b.add_argument("--episodes", type=positive, default=500, help="cases per figure")
    b.add_argument("--data", help="dataset directory for the train section (default: generate)")
    b.add_argument("--plot", help="PNG the dimension section writes, and PNG.json with every cell (default "
                   "bench-dimension.png); explore: its learning curves (default bench-explore.png)")
    b.set_defaults(func=commands.bench_cmd)

    r = sub.add_parser("error", help="a model's one-step and rollout errors vs MuJoCo",
                       description="A dynamics model's one-step and open-loop rollout errors against MuJoCo on "
                       "given cases, held-out episodes or a fixed test set; of several runs' mean with --run "
                       "repeated.")
    model_options(r, SCENE_NAMES, planner=False, ensemble=True)
    r.add_argument("--cases", help="cases file, as for evaluate (each case's action is simulated and predicted)")
    r.add_argument("--episodes", type=positive, help="random held-out cases (default 200)")
    r.add_argument("--seed", type=int, default=0, help="seed of the random held-out cases")
    r.add_argument("--testset", choices=["uniform", "aimed"], help="the project's fixed test set of the scene "
                   "(mpcu/learn/testsets.py: random actions, or interaction-rich ones aimed at the objects)")
    r.add_argument("--n", type=positive, default=1000, help="cases of the test set (default 1000)")
    r.add_argument("--json", action="store_true", help="print the errors as JSON")
    r.set_defaults(func=commands.error_cmd)

    c = sub.add_parser("mpc", help="goal-reaching MPC in closed loop",
                       description="Goal-reaching MPC in closed loop: plan with the dynamics model, act k steps in "
                       "MuJoCo, re-plan from the true state; success is judged in MuJoCo.")
    model_options(c, ENV_NAMES, planner=True)
    c.add_argument("--episodes", type=positive, help="random reachable goals (default 100)")
    c.add_argument("--seed", type=int, default=0, help="seed of the goals and the planner")
    c.add_argument("--budget", type=positive, help="model transitions per re-plan (one candidate costs T = 20; "
                   "a backward pass counts as two; default 20480)")
    c.add_argument("--object", help="row to bring to the goal (arm3d: sphere, box0, cylinder; default: the sphere, "
                   "the ball)")
    c.add_argument("--goals", help='JSON file {"env": ..., "cases": [{<layout arrays>, "goal": [x, y(, z)]}, ...]}; '
                   "format in mpcu/plan/goals.py's docstring")
    c.add_argument("--replan-every", type=positive, help="control steps executed per plan (default: 5 on the "
                   "arms, 20 = one push on the towers)")
    c.add_argument("--time-limit", type=positive, help="control steps per episode (default 60 = 3 s)")
    c.add_argument("--running", type=float, help="weight of the squared distance along the predicted rollout "
                   "(default 0)")
    c.add_argument("--effort", type=float, help="weight of the mean squared action in bound units (default 0.01)")
    c.add_argument("--json", action="store_true", help="print the summary as JSON")
    c.add_argument("--export", help="write every episode (layout, initial qpos/qvel, goal, executed controls, "
                   "qpos after each chunk, final position, success) to this JSON file")
    c.set_defaults(func=commands.mpc_cmd)

    x = sub.add_parser("explore", help="the self-supervised loop (choose, simulate, retrain)",
                       description="The self-supervised loop: each round, choose actions by a strategy, simulate "
                       "them, retrain, and score on the fixed test sets.")
    x.add_argument("--env", required=True, choices=SCENE_NAMES, help="the scene")
    x.add_argument("--strategy", required=True, choices=STRATEGY_NAMES, help="how each round's actions are chosen")
    x.add_argument("--out", required=True, help="run directory (resumed when it holds the same run)")
    x.add_argument("--seed", type=int, default=0, help="seed of the data, layouts, planners and training")
    add_options(x, explore_options())
    x.set_defaults(func=commands.explore_cmd)

    sweep_parser(sub)

    d = sub.add_parser("demo", help="short end-to-end run: generate, train, evaluate",
                       description="A short end-to-end run in a temporary folder: simulate scenarios in MuJoCo, "
                       "train a dynamics and a curiosity model on them, then compare the interaction rates of random "
                       "actions and MPCu's on held-out layouts, with this model and the shipped one. A few minutes.")
    d.add_argument("--env", choices=ENV_NAMES, default="tower2d", help="the scene")
    d.add_argument("--n", type=positive, default=6000, help="scenarios to generate")
    d.add_argument("--steps", type=positive, default=3000, help="dynamics optimiser steps; the curiosity model "
                   "trains half as many, at least 500")
    d.add_argument("--episodes", type=positive, default=200, help="held-out layouts each planner is judged on")
    d.set_defaults(func=commands.demo_cmd)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mpcu`` console script."""
    args = build_parser().parse_args(argv)
    try:
        status = args.func(args)  # None, or a command's own exit status (sweep: 1 if a run failed)
    except KeyboardInterrupt:
        sys.stderr.write("mpcu: interrupted\n")
        return 130
    except Exception as exc:
        if not isinstance(exc, _user_errors()):
            raise
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        sys.stderr.write(f"mpcu: error: {message}\n")
        return EXIT_USAGE
    return int(status or 0)


def _user_errors() -> tuple[type[Exception], ...]:
    """What a user's input can cause, so one line on stderr and not a traceback. Imported once a command has
    failed (by then it has imported them): the parser, and so ``mpcu --help``, start without torch."""
    from mpcu.evaluate import CasesError
    from mpcu.storage import CheckpointError, DatasetError

    return (CliError, CasesError, CheckpointError, DatasetError, ValueError, OSError, ImportError)


if __name__ == "__main__":
    sys.exit(main())
