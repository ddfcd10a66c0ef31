"""``mpcu sweep [explore|train|evaluate]``: a grid of runs, local or on Ray (:mod:`mpcu.cluster.sweep`).

Each kind has its axis (``--strategies``, ``--models``, ``--planners``) and the options of the command it repeats;
an option of another kind is refused with one line naming it, before anything runs.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

from mpcu.cli.common import (
    CliError,
    Option,
    add_options,
    explore_options,
    given,
    name_list,
    non_negative,
    positive,
    progress_bar,
    resources,
    train_options,
)
from mpcu.cluster.axes import AXIS_NAMES
from mpcu.envs import SCENE_NAMES

AXES = {"explore": "--strategies", "train": "--models", "evaluate": "--planners"}
"""Each kind's axis flag (its values: :data:`mpcu.cluster.axes.AXIS_NAMES`)."""


def kind_options() -> dict[str, list[Option]]:
    """The options each kind of sweep takes (besides the axis, scenes, seeds and where it runs)."""
    from mpcu.learn.train import TrainJobConfig

    j = TrainJobConfig()
    evaluate = [
        Option("--run", "the run directory to evaluate (every node must see it; default: the shipped "
               "model)"),
        Option("--episodes", "random held-out cases per run (default 200)", positive),
        Option("--budget", "model transitions per decision (default 1024 candidates' worth)", positive),
        Option("--horizon", "action steps of the scene variant (arms; default: the scene's)", positive),
    ]
    train = [
        Option("--n", f"scenarios each run generates with its seed, as a lab train job (default {j.n})",
               positive),
        Option("--data", "a dataset (.npz) every run trains on instead (every node must see it)"),
        *train_options(axis=False),
        Option("--test-n", "cases per fixed test set (default 200)", positive),
        Option("--score-envs", "other scenes whose fixed test sets score each model too, comma-separated (e.g. "
               "tower2d-boxes4,tower2d-boxes5: how a transformer of three boxes does on taller towers; the MLP "
               "refuses another number of objects, and the table says so)", name_list(SCENE_NAMES)),
    ]
    return {"explore": explore_options(), "train": train, "evaluate": evaluate}


def add_parser(sub: Any) -> None:
    """The ``sweep`` command's parser."""
    w = sub.add_parser("sweep", help="grids of explore, train or evaluate runs, local or on Ray",
                       description="A grid of runs of one kind, each into ROOT/ENV/NAME-sSEED: explore (every --env "
                       "x strategy x seed, as `mpcu bench --section explore` lays them out and reads them), train "
                       "(x model kind: a run directory `mpcu evaluate --run` takes, scored on the fixed test sets) "
                       "or evaluate (x planner). Finished runs are kept, partial explore runs resume; runs go in "
                       "local processes or one Ray task per run. A failed run is retried, then reported; the others "
                       "go on. Ends with the kind's table per scene (mean and 95%% interval over seeds) and "
                       "ROOT/manifest.json (every run: config, status, error, attempts, node, wall time); exit status "
                       "1 if a run failed. On Ray, ROOT must be a path every node sees (shared storage).")
    w.add_argument("kind", nargs="?", choices=list(AXIS_NAMES), default="explore", help="what each run is")
    w.add_argument("--env", required=True, action="append", choices=SCENE_NAMES, help="a scene; repeatable")
    for kind, flag in AXES.items():
        names = AXIS_NAMES[kind]
        default = "mlp" if kind == "train" else "all"
        w.add_argument(flag, type=name_list(names), metavar="A,B,...",
                       help=f"{kind}: comma-separated {flag[2:]} (default {default}: {','.join(names)})")
    w.add_argument("--for", dest="per_name", action="append", metavar="NAME:OPTION=VALUE[,OPTION=VALUE...]",
                   help="options for one name's runs only, on top of the others (repeatable): e.g. `--for "
                   "mlp:hidden=256,layers=3 --for transformer:hidden=64,layers=2,rollout-steps=4`, each model at "
                   "its own width in one train sweep")
    w.add_argument("--seeds", type=positive, default=5, metavar="N", help="seeds 0..N-1 per name")
    w.add_argument("--out", required=True, metavar="ROOT", help="root of the run directories (resumed)")
    by_dest: dict[str, list[tuple[str, Option]]] = {}
    for kind, options in kind_options().items():
        for o in options:
            by_dest.setdefault(o.dest, []).append((kind, o))
    # Each option once, its help naming the kinds it is for (a shared one, --steps: each kind's meaning and default).
    add_options(w, [dataclasses.replace(pairs[0][1], help="; ".join(f"{k}: {o.help}" for k, o in pairs))
                    for pairs in by_dest.values()])
    w.add_argument("--ray", nargs="?", const="", metavar="ADDRESS", help="run each as a Ray task on the cluster at "
                   "ADDRESS (HOST:PORT, or auto); bare --ray: a private Ray on this machine's cores")
    w.add_argument("--ray-cpus", type=positive, default=1, help="--ray: CPUs each run's task needs")
    w.add_argument("--ray-resources", type=resources, metavar="JSON", help="--ray: custom resources each run's task "
                   "needs, e.g. '{\"worker\": 1}' (only nodes that offer them run it)")
    w.add_argument("--workers", type=positive, default=2, help="local runs at once (without --ray)")
    w.add_argument("--retries", type=non_negative, default=2, help="retries of a failed run (a lost worker or "
                   "node, or an exception), then it is reported failed")
    w.set_defaults(func=sweep_cmd)


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The kind's options given; :class:`CliError` naming the first option (or axis) of another kind."""
    options = kind_options()
    for kind, flag in AXES.items():
        if kind != args.kind and getattr(args, flag[2:]) is not None:
            raise CliError(f"{flag} is for {kind} sweeps, not {args.kind} (`mpcu sweep {kind} ...`)")
    mine = {o.dest for o in options[args.kind]}
    for kind, others in options.items():
        for o in others:
            if o.dest not in mine and getattr(args, o.dest, None) is not None:
                raise CliError(f"{o.flag} is for {kind} sweeps, not {args.kind} (`mpcu sweep {kind} ...`)")
    overrides = given(args, options[args.kind])
    _check_paths(overrides)
    return overrides


def _check_paths(values: dict[str, Any]) -> None:
    """Paths every node must see: the driver is one of them, so a wrong one fails here, before anything runs."""
    if "run" in values and not (Path(values["run"]) / "config.json").is_file():
        raise CliError(f"--run {values['run']} is not a run directory (no config.json)")
    if "data" in values and not Path(values["data"]).is_file():
        raise CliError(f"--data {values['data']} is not a file")


def _per_name(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """The ``--for NAME:OPTION=VALUE,...`` given, as overrides per name, each value read as its flag reads it;
    :class:`CliError` naming the ``--for`` of a malformed one, an option not of the kind, or a name given twice."""
    by_dest = {o.dest: o for o in kind_options()[args.kind]}
    out: dict[str, dict[str, Any]] = {}
    for given_for in args.per_name or []:
        name, sep, rest = given_for.partition(":")
        if not sep or not name or not rest:
            raise CliError(f"--for {given_for}: expected NAME:OPTION=VALUE[,OPTION=VALUE...]")
        if name in out:
            raise CliError(f"--for {given_for}: {name} has its --for already (give it once, its options together)")
        values: dict[str, Any] = {}
        for pair in rest.split(","):
            key, eq, raw = pair.partition("=")
            option = by_dest.get(key.removeprefix("--").replace("-", "_"))
            if not eq or option is None:
                raise CliError(f"--for {given_for}: {pair!r} is not OPTION=VALUE with an option of {args.kind} sweeps")
            try:
                value = option.type(raw) if option.type is not None else raw
            except (argparse.ArgumentTypeError, ValueError) as exc:
                raise CliError(f"--for {given_for}: {option.flag}: {exc}") from exc
            if option.choices is not None and value not in option.choices:
                raise CliError(f"--for {given_for}: {option.flag} must be one of {', '.join(option.choices)}")
            values[option.dest] = value
        _check_paths(values)
        out[name] = values
    return out


def sweep_cmd(args: argparse.Namespace) -> int:
    from mpcu.cluster.executors import Executor, LocalExecutor, RayExecutor
    from mpcu.cluster.ray import RayUnavailable
    from mpcu.cluster.sweep import grid, sweep

    overrides = _overrides(args)
    if args.ray is None and args.ray_resources is not None:
        raise CliError("--ray-resources needs --ray")
    names = getattr(args, AXES[args.kind][2:]) or (["mlp"] if args.kind == "train" else AXIS_NAMES[args.kind])
    specs = grid(args.out, args.env, names, args.seeds, kind=args.kind, per_name=_per_name(args),
                 **overrides)  # checked, none run
    executor: Executor
    if args.ray is None:
        executor = LocalExecutor(args.workers)
    else:
        try:
            executor = RayExecutor(args.ray or None, num_cpus=args.ray_cpus, resources=args.ray_resources)
        except RayUnavailable as exc:
            raise CliError(str(exc)) from exc
    with progress_bar(f"sweep {args.kind}", unit="run") as on_progress:
        result = sweep(args.out, specs, executor, max_retries=args.retries, on_progress=on_progress)
    for line in result.tables:
        print(line)
    ran = [r for r in result.records if not r.reused]
    nodes = {r.attempts[-1].node for r in ran if r.attempts and r.attempts[-1].node}
    print(f"\nsweep of {len(specs)} {args.kind} runs ({executor.backend}): {len(specs) - len(result.failed)} "
          f"succeeded ({len(specs) - len(ran)} already finished), {len(result.failed)} failed, in "
          f"{result.wall_s:.0f} s on {len(nodes)} node{'s' if len(nodes) != 1 else ''}")
    for r in result.failed:
        print(f"  failed {r.spec.key} after {len(r.attempts)} attempts: {r.error}")
    print(f"wrote {result.manifest}")
    return 1 if result.failed else 0
