"""``mpcu bench --section explore``: which exploration strategy trains the better dynamics model per scenario.

Every strategy x seed runs ``mpcu explore`` (:mod:`mpcu.explore.loop`) into ``RUNS/ENV/STRATEGY-sSEED``;
runs already finished are read back and unfinished ones resume, so the benchmark can run in parts and
``python -m mpcu.bench.explore RUNS`` rebuilds every table and plot from the run directories alone.

The figures, each a mean over seeds with its 95% interval:

* **sample efficiency** on the interaction-rich (``aimed``) test set: the scenarios ``random`` needs to
  reach its final one-step pose error (its first crossing, linear between rounds), divided by what a
  strategy needs to reach the same error (a curve that never reaches it needs ``final + per_round``, and
  scores below 1). Target: >= 2 for the best curiosity strategy.
* **uniform** test set: each strategy's error over ``random``'s at equal scenarios, at the end and at
  worst along the curve. Target: <= 1.10 for that strategy.
* **calibration**: the curiosity's held-out Spearman, its minimum over rounds. Target: >= 0.6 in every round.
* **distractor** (a scene with a white-noise distractor): the share of chosen actions that touched it (and
  that were aimed at it: half of random pushes by symmetry). Target: the shipped strategy's touch share within
  2x ``random``'s.
* **equal wall time**, where the baselines also ran longer (``--long-rounds N``): each strategy's final error over
  a baseline's after as many seconds of learning (:mod:`mpcu.bench.explore_wall`).

Where the runs live and the mean with its interval: :mod:`mpcu.bench.explore_runs`.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mpcu.bench.explore_runs import (
    BASELINES,
    CURVE_METRICS,
    LONG,
    PRIMARY,
    Printer,
    Runs,
    fmt_ci,
    load_runs,
    mean_ci,
    table,
)
from mpcu.bench.explore_wall import plot_wall, report_equal_time
from mpcu.explore.config import STRATEGY_NAMES, ExploreConfig
from mpcu.progress import ProgressFn

SEEDS = 5
SHIPPED = "progress"
"""The strategy this lab ships as its answer (the distractor target is held to it)."""


def run_all(root: str | Path, env: str, strategies: Sequence[str], seeds: int, *, workers: int = 1,
            out: Printer = print, on_progress: ProgressFn | None = None, **overrides: Any) -> None:
    """Run (or resume) every strategy x seed of ``env`` under ``root``, ``workers`` processes at once (the grid
    runner of ``mpcu sweep``, :func:`mpcu.cluster.sweep.run_grid`, on local processes; ``on_progress`` gets its
    reports: finished runs, and notes of the runs under way). A run that still fails after its retries is reported,
    and the others go on."""
    from mpcu.cluster.executors import LocalExecutor
    from mpcu.cluster.sweep import RunRecord, finished, grid, run_grid

    specs = grid(root, [env], strategies, seeds, **overrides)
    todo = sum(not finished(s) for s in specs)
    out(f"explore runs of {env}: {len(specs) - todo} finished, {todo} to run ({workers} at once)")

    def ended(record: RunRecord | None, _: list[RunRecord]) -> None:
        if record is None:
            return
        if record.status == "succeeded" and not record.reused:
            out(f"  done {record.spec.out}")
        elif record.status == "failed":
            out(f"  failed {record.spec.out} after {len(record.attempts)} attempts: {record.error}")

    run_grid(specs, LocalExecutor(workers), on_change=ended, on_progress=on_progress)



def scenarios_to_reach(rows: list[dict[str, Any]], target: float, metric: str = PRIMARY) -> float:
    """Scenarios at which the curve first reaches ``target`` (linear between rounds); ``inf`` if never."""
    xs = [float(r["scenarios"]) for r in rows]
    ys = [float(r[metric]) for r in rows]
    if ys[0] <= target:
        return xs[0]
    for (x0, y0), (x1, y1) in zip(zip(xs, ys, strict=True), zip(xs[1:], ys[1:], strict=True), strict=False):
        if y1 <= target:
            return x0 + (x1 - x0) * (y0 - target) / (y0 - y1)
    return math.inf


def efficiency(runs: Runs, strategy: str, metric: str = PRIMARY) -> list[float]:
    """Per seed: the scenarios ``random`` needs to reach its final error over those ``strategy`` needs for it.

    ``random`` needs its final count unless its curve got there earlier (a curve that flattens: the models'
    training budget, not the data, limits it); a strategy that never gets there needs ``final + per_round``.
    """
    out = []
    for seed, rows in runs.curves.get(strategy, {}).items():
        base = runs.curves.get("random", {}).get(seed)
        if base is None:
            continue
        final = float(base[-1]["scenarios"])
        target = float(base[-1][metric])
        step = float(rows[-1]["scenarios"] - rows[-2]["scenarios"]) if len(rows) > 1 else final
        needed = scenarios_to_reach(rows, target, metric)
        out.append(scenarios_to_reach(base, target, metric) / (needed if math.isfinite(needed) else final + step))
    return out


def uniform_ratio(runs: Runs, strategy: str, metric: str = "uniform_one_step_pose") -> tuple[list[float], list[float]]:
    """Per seed: ``strategy``'s error over ``random``'s at the final round, and the worst over rounds 1..R."""
    final, worst = [], []
    for seed, rows in runs.curves.get(strategy, {}).items():
        base = runs.curves.get("random", {}).get(seed)
        if base is None:
            continue
        ratios = [float(a[metric]) / float(b[metric]) for a, b in zip(rows[1:], base[1:], strict=True)]
        final.append(ratios[-1])
        worst.append(max(ratios))
    return final, worst



def report(runs: Runs, out: Printer, long: Runs | None = None) -> dict[str, Any]:
    """Print the tables of one scene's runs (and, given the baselines' ``long`` runs, the equal-wall-time table:
    :func:`report_equal_time`, its figures under each strategy's ``equal_time``); returns the figures."""
    strategies = [s for s in STRATEGY_NAMES if s in runs.curves]
    seeds = {s: len(runs.curves[s]) for s in strategies}
    out(f"\n## explore on {runs.env}: {', '.join(f'{s} ({n} seeds)' for s, n in seeds.items())}")
    figures: dict[str, Any] = {}
    header = ["strategy", "aimed one-step @end", "aimed rollout @end", "uniform one-step @end", "uniform rollout @end",
              "efficiency (aimed)", "uniform / random @end", "uniform / random worst", "min Spearman",
              "collected interaction", "wall s"]
    rows = []
    for s in strategies:
        per_seed = list(runs.curves[s].values())
        last = [r[-1] for r in per_seed]
        eff = efficiency(runs, s)
        fin, worst = uniform_ratio(runs, s)
        min_sp = [min(float(x["curiosity_spearman"]) for x in r) for r in per_seed]
        collected = [float(np.mean([x["collected_interaction_rate"] for x in r[1:]])) for r in per_seed]
        wall = [float(r[-1]["elapsed_s"]) for r in per_seed]
        figures[s] = {"efficiency": mean_ci(eff), "uniform_final": mean_ci(fin), "uniform_worst": mean_ci(worst),
                      "min_spearman": mean_ci(min_sp), "min_spearman_any_seed": min(min_sp),
                      "collected_interaction": mean_ci(collected), "wall_s": mean_ci(wall),
                      **{k: mean_ci([float(x[k]) for x in last]) for k in CURVE_METRICS}}
        if "collected_aimed_at_distractor" in per_seed[0][-1]:
            for key in ("collected_aimed_at_distractor", "collected_distractor_rate"):
                if key in per_seed[0][-1]:
                    figures[s][key] = mean_ci([float(np.mean([x[key] for x in r[1:]])) for r in per_seed])
        f = figures[s]
        rows.append([s, fmt_ci(f["aimed_one_step_pose"], 4), fmt_ci(f["aimed_rollout_position"]),
                     fmt_ci(f["uniform_one_step_pose"], 4), fmt_ci(f["uniform_rollout_position"]),
                     fmt_ci(f["efficiency"], 2), fmt_ci(f["uniform_final"]), fmt_ci(f["uniform_worst"]),
                     fmt_ci(f["min_spearman"]), fmt_ci(f["collected_interaction"], 2), fmt_ci(f["wall_s"], 0)])
    table(out, header, rows)
    curious = [s for s in strategies if s not in BASELINES]
    if curious and "random" in figures:
        best = max(curious, key=lambda s: figures[s]["efficiency"][0])
        eff, uni = figures[best]["efficiency"][0], figures[best]["uniform_final"][0]
        out(f"best curiosity strategy by sample efficiency: {best} ({eff:.2f}x random): target >= 2 "
            f"{_pass(eff >= 2)}; uniform at equal samples {uni:.3f} x random: target <= 1.10 {_pass(uni <= 1.10)}")
        if SHIPPED in figures:
            eff, uni = figures[SHIPPED]["efficiency"][0], figures[SHIPPED]["uniform_final"][0]
            out(f"shipped strategy {SHIPPED}: {eff:.2f}x random: target >= 2 {_pass(eff >= 2)}; uniform at equal "
                f"samples {uni:.3f} x random: target <= 1.10 {_pass(uni <= 1.10)}")
        if "privileged" in figures:
            ref = figures["privileged"]
            out(f"privileged heuristic: {ref['efficiency'][0]:.2f}x random on the aimed test set, uniform "
                f"{ref['uniform_final'][0]:.3f} x random; the best curiosity strategy ({best}) is "
                f"{figures[best]['aimed_one_step_pose'][0] / ref['aimed_one_step_pose'][0]:.3f} x its aimed error "
                f"and {figures[best]['uniform_one_step_pose'][0] / ref['uniform_one_step_pose'][0]:.3f} x its "
                "uniform error at the end")
    for s in [*curious, *(b for b in BASELINES if b in figures and b != "random")]:
        # every run trains a curiosity model, whether or not its strategy uses it
        sp = figures[s]["min_spearman_any_seed"]
        out(f"calibration {s}: lowest held-out Spearman over every round and seed {sp:.3f}: target >= 0.6 "
            f"{_pass(sp >= 0.6)}")
    if "random" in figures and "collected_distractor_rate" in figures["random"]:
        # Aimed (the push points at it) is half of random pushes by symmetry; touched is the stricter share.
        base = figures["random"]["collected_distractor_rate"][0]
        out("distractor: share of chosen actions that touched it (and that were aimed at it), rounds 1..R "
            f"(random touched {base:.3f}; target for {SHIPPED}: <= {2 * base:.3f})")
        for s in strategies:
            share = figures[s]["collected_distractor_rate"][0]
            aimed = figures[s].get("collected_aimed_at_distractor", (math.nan, math.nan))
            out(f"  {s:18s} touched {fmt_ci(figures[s]['collected_distractor_rate'])}  aimed {fmt_ci(aimed)}  "
                f"{share / base:.2f}x random" + (f" {_pass(share <= 2 * base)}" if s == SHIPPED else ""))
    if long is not None:
        for s, against in report_equal_time(runs, long, out).items():
            figures[s]["equal_time"] = against
    return figures


def _pass(ok: bool) -> str:
    return "PASS" if ok else "FAIL"



def plot(runs: Runs, path: str | Path) -> None:
    """Learning curves of every strategy, mean over seeds with a 95% band, one panel per metric."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    for ax, metric in zip(axes.flat, CURVE_METRICS, strict=True):
        for s in (s for s in STRATEGY_NAMES if s in runs.curves):
            per_seed = list(runs.curves[s].values())
            xs = np.asarray([r["scenarios"] for r in per_seed[0]], dtype=float)
            ys = np.asarray([[float(r[metric]) for r in rows] for rows in per_seed])
            mean = ys.mean(0)
            half = 1.96 * ys.std(0, ddof=1) / math.sqrt(len(ys)) if len(ys) > 1 else np.zeros_like(mean)
            line = ax.plot(xs, mean, marker="o", ms=3, label=s)[0]
            ax.fill_between(xs, mean - half, mean + half, color=line.get_color(), alpha=0.15)
        ax.set_title(metric.replace("_", " "))
        ax.set_xlabel("scenarios collected")
        if "pose" in metric or "position" in metric:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes.flat[0].legend()
    fig.suptitle(f"explore on {runs.env}: learning curves, mean and 95% band over seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)



def _plots(runs: Runs, long: Runs | None, path: Path, out: Printer) -> None:
    plot(runs, path)
    out(f"learning curves: {path}")
    if long is not None and long.curves:
        wall = path.with_name(f"{path.stem}-wall{path.suffix}")
        plot_wall(runs, long, wall)
        out(f"at equal wall time: {wall}")


def bench_explore(envs: Sequence[str], out: Printer, *, root: str | Path = "bench-explore",
                  strategies: Sequence[str] = STRATEGY_NAMES, seeds: int = SEEDS, workers: int = 2,
                  plot_path: str | None = "bench-explore.png", rounds: int | None = None,
                  long_rounds: int | None = None, long_steps: int | None = None,
                  on_progress: ProgressFn | None = None, **config: Any) -> None:
    """Run or resume every strategy x seed of each scene (``rounds``: the config's unless given; ``config``: other
    fields of every run's :class:`~mpcu.explore.config.ExploreConfig`), and with ``long_rounds`` the baselines among
    them for that many rounds under ``ROOT/long`` (the equal-wall-time comparison; ``long_steps``: their dynamics
    steps a round, if not the runs' own, so a baseline may spend its seconds on training as well as on data), then
    print and plot them. ``on_progress`` gets the finished runs of every grid of the call out of one total."""
    overrides = {**config, **({} if rounds is None else {"rounds": rounds})}
    baselines = [s for s in strategies if s in BASELINES]
    if long_steps is not None and long_rounds is None:
        raise ValueError("long_steps needs long_rounds (they are the long runs' steps)")
    if long_rounds is not None:
        if not baselines:
            raise ValueError(f"long_rounds needs a baseline among the strategies ({', '.join(BASELINES)})")
        short = ExploreConfig().rounds if rounds is None else rounds
        if long_rounds <= short:
            raise ValueError(f"long_rounds must be more than the runs' {short} rounds, got {long_rounds}")
    per_env = len(strategies) * seeds + (len(baselines) * seeds if long_rounds is not None else 0)
    offset = [0]  # runs of the grids before this one: one bar over the bench's every grid

    def grid_progress(runs_in_grid: int) -> ProgressFn | None:
        if on_progress is None:
            return None
        report_to, before = on_progress, offset[0]
        offset[0] += runs_in_grid
        return lambda p: report_to(dataclasses.replace(p, step=before + p.step, total=len(envs) * per_env))

    for env in envs:
        run_all(root, env, strategies, seeds, workers=workers, out=out,
                on_progress=grid_progress(len(strategies) * seeds), **overrides)
        long = None
        if long_rounds is not None:
            run_all(Path(root) / LONG, env, baselines, seeds, workers=workers, out=out,
                    on_progress=grid_progress(len(baselines) * seeds),
                    **{**overrides, "rounds": long_rounds, **({} if long_steps is None else {"steps": long_steps})})
            long = load_runs(Path(root) / LONG, env)
        runs = load_runs(root, env)
        report(runs, out, long)
        if plot_path:
            path = Path(plot_path)
            _plots(runs, long, path if len(envs) == 1 else path.with_name(f"{path.stem}-{env}{path.suffix}"), out)


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m mpcu.bench.explore RUNS [--env ENV] [--plot FILE] [--json FILE] [--kept FILE]``: the tables (and
    plots) from run directories, the baselines' long runs under ``RUNS/long`` included."""
    parser = argparse.ArgumentParser(prog="python -m mpcu.bench.explore")
    parser.add_argument("root")
    parser.add_argument("--env", action="append")
    parser.add_argument("--plot")
    parser.add_argument("--json", help="also write every finished run's curves (the rows per round) to this file")
    parser.add_argument("--kept", help="curves a --json wrote before (docs/bench-explore.json): their runs count too, "
                        "unless a run directory of the same strategy and seed replaces them (the baselines' long "
                        "runs under its 'long' key, and under RUNS/long)")
    args = parser.parse_args(argv)
    kept: dict[str, Any] = {}
    if args.kept:
        import json

        try:
            kept = json.loads(Path(args.kept).read_text())
        except (OSError, ValueError) as exc:
            parser.error(f"--kept {args.kept}: {exc}")
    root = Path(args.root)
    found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name != LONG) if root.is_dir() else []
    envs = args.env or sorted({*found, *kept} - {LONG})
    kept_long = kept.get(LONG, {})
    curves: dict[str, Any] = {}
    for env in envs:
        runs = load_runs(args.root, env, kept.get(env))
        long = load_runs(root / LONG, env, kept_long.get(env))
        curves[env] = runs.curves
        if long.curves:
            curves.setdefault(LONG, {})[env] = long.curves
        report(runs, print, long if long.curves else None)
        if args.plot:
            plot_path = Path(args.plot)
            target = plot_path if len(envs) == 1 else plot_path.with_name(f"{plot_path.stem}-{env}.png")
            _plots(runs, long if long.curves else None, target, print)
    if args.json:
        from mpcu.storage import write_json

        write_json(args.json, curves)


if __name__ == "__main__":
    main(sys.argv[1:])
