"""The explore bench at equal wall time: each strategy's final error over a baseline's after as many seconds of
learning, read off the baseline's longer run (``mpcu bench --section explore --long-rounds N``: ``random`` and
``privileged`` for ``N`` rounds under ``RUNS/long``, the same layouts and draws as their short runs, so their first
rounds are the short runs' rounds).

Seconds of learning are :func:`learning_seconds`: choosing, simulating and training; the test sets' scoring is the
bench's, not the loop's. A cheap baseline spends the time a strategy spends choosing on more data (and, with
``--long-steps``, on more training). Wall times are only comparable between runs made under like loads: the long
run's seconds are put on the short grid's load by :func:`time_scale` (its first rounds are the short run's, so what
the short run took over what they took is the ratio of the two loads).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from mpcu.bench.explore_runs import BASELINES, PRIMARY, Printer, Runs, fmt_ci, mean_ci, table
from mpcu.explore.config import STRATEGY_NAMES


def learning_seconds(rows: list[dict[str, Any]]) -> list[float]:
    """Cumulative seconds of learning after each round: choosing, simulating and training (not the test sets'
    scoring, which only the bench does)."""
    return [float(x) for x in np.cumsum([r["choose_s"] + r["simulate_s"] + r["train_s"] for r in rows])]


def at_seconds(rows: list[dict[str, Any]], seconds: float, metric: str) -> tuple[float, float]:
    """``(metric, scenarios)`` of a curve after ``seconds`` of learning, linear between rounds; NaN past its end
    (and, before its first round ends, its first round's figures: nothing is learned sooner)."""
    xs = learning_seconds(rows)
    if seconds > xs[-1]:
        return math.nan, math.nan
    ys = [float(r[metric]) for r in rows]
    ns = [float(r["scenarios"]) for r in rows]
    return float(np.interp(seconds, xs, ys)), float(np.interp(seconds, xs, ns))


def time_scale(short: list[dict[str, Any]] | None, long: list[dict[str, Any]]) -> float:
    """How much longer the rounds of ``short`` took than the same rounds of ``long`` (a baseline's short and long run
    of a seed: the same layouts, actions and models, round for round), so that ``long``'s seconds times this are
    seconds under the load the short grid ran beside the other strategies; 1 without a short run, or when the two
    do not share their first rounds (a long run of other steps a round: its seconds then count as they ran)."""
    if short is None or len(short) > len(long):
        return 1.0
    if any(a["scenarios"] != b["scenarios"] or a[PRIMARY] != b[PRIMARY] for a, b in zip(short, long, strict=False)):
        return 1.0
    return learning_seconds(short)[-1] / learning_seconds(long)[len(short) - 1]


def equal_time(runs: Runs, long: Runs, strategy: str, baseline: str,
               metric: str) -> tuple[list[float], list[float], list[float]]:
    """Per seed with a long run of ``baseline``: ``strategy``'s final ``metric`` over the baseline's after as many
    seconds of learning, the scenarios the baseline had collected by then (both NaN where its long run ended
    sooner), and the :func:`time_scale` the long run's seconds were put on the short grid's load with."""
    ratios, scenarios, scales = [], [], []
    for seed, rows in runs.curves.get(strategy, {}).items():
        base = long.curves.get(baseline, {}).get(seed)
        if base is None:
            continue
        scale = time_scale(runs.curves.get(baseline, {}).get(seed), base)
        value, n = at_seconds(base, learning_seconds(rows)[-1] / scale, metric)
        ratios.append(float(rows[-1][metric]) / value)
        scenarios.append(n)
        scales.append(scale)
    return ratios, scenarios, scales


def report_equal_time(runs: Runs, long: Runs, out: Printer) -> dict[str, Any]:
    """The table of every strategy against each long baseline at equal seconds of learning; returns its figures
    (``{strategy: {baseline: {...}}}``)."""
    bases = [b for b in BASELINES if b in long.curves]
    strategies = [s for s in STRATEGY_NAMES if s in runs.curves]
    if not bases or not strategies:
        return {}
    lengths = {b: max(len(rows) - 1 for rows in long.curves[b].values()) for b in bases}
    out(f"\nat equal wall time on {runs.env}: each strategy's error at its end over a baseline's after as many "
        "seconds of learning (choose + simulate + train), read off the baseline's longer run ("
        + ", ".join(f"{b}: {n} rounds, {len(long.curves[b])} seeds" for b, n in lengths.items())
        + "), its seconds put on this grid's load by its time scale (what the baseline's short run took over what "
        "the same rounds of its long run took)")
    figures: dict[str, Any] = {}
    rows = []
    for s in strategies:
        seconds = mean_ci([learning_seconds(r)[-1] for r in runs.curves[s].values()])
        for b in (b for b in bases if b != s):  # a baseline against its own long run is 1 by construction
            aimed, n, scales = equal_time(runs, long, s, b, PRIMARY)
            uniform, _, _ = equal_time(runs, long, s, b, "uniform_one_step_pose")
            if not aimed:
                continue
            short = sum(math.isnan(x) for x in aimed)
            figures.setdefault(s, {})[b] = {"seconds": seconds, "baseline_scenarios": mean_ci(n),
                                            "aimed_ratio": mean_ci(aimed), "uniform_ratio": mean_ci(uniform),
                                            "time_scale": mean_ci(scales), "seeds": len(aimed),
                                            "seeds_past_the_long_run": short}
            f = figures[s][b]
            rows.append([s, b, fmt_ci(seconds, 0), fmt_ci(f["baseline_scenarios"], 0), fmt_ci(f["aimed_ratio"]),
                         fmt_ci(f["uniform_ratio"]), fmt_ci(f["time_scale"], 2), f"{len(aimed) - short}/{len(aimed)}"])
    table(out, ["strategy", "against", "learning s", "its scenarios then", "aimed one-step / its",
                 "uniform one-step / its", "its time scale", "seeds within its run"], rows)
    return figures


def other_steps_note(runs: Runs, long: Runs, strategy: str) -> str:
    """``", N steps a round"`` when the long runs of ``strategy`` trained other steps a round than the short grid's
    runs (``--long-steps``), so the legend says what the seconds bought; ``""`` otherwise or when unknown."""
    theirs = set(long.steps.get(strategy, {}).values())
    short = {n for seeds in runs.steps.values() for n in seeds.values()}
    if not theirs or theirs == short:
        return ""
    return f", {'/'.join(str(n) for n in sorted(theirs))} steps a round"


def plot_wall(runs: Runs, long: Runs, path: str | Path) -> None:
    """The one-step errors against seconds of learning (:func:`learning_seconds`): every strategy's curve and the
    baselines' long ones (dashed, their seconds put on the short grid's load by :func:`time_scale`; the legend names
    their rounds, and their steps a round where they differ from the grid's), each the mean over seeds of the rounds'
    times and errors."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, metric in zip(axes, (PRIMARY, "uniform_one_step_pose"), strict=True):
        for source, style in ((runs, "-"), (long, "--")):
            for s in (s for s in STRATEGY_NAMES if s in source.curves):
                per_seed = list(source.curves[s].values())
                rounds = min(len(rows) for rows in per_seed)
                # A long run's seconds on the short grid's load, as the table reads them (time_scale).
                scales = [time_scale(runs.curves.get(s, {}).get(seed), rows) if source is long else 1.0
                          for seed, rows in source.curves[s].items()]
                xs = np.mean([np.asarray(learning_seconds(rows)[:rounds]) * scale
                              for rows, scale in zip(per_seed, scales, strict=True)], axis=0)
                ys = np.mean([[float(r[metric]) for r in rows[:rounds]] for rows in per_seed], axis=0)
                label = f"{s} ({rounds - 1} rounds{other_steps_note(runs, long, s)})" if source is long else s
                ax.plot(xs, ys, style, marker="o", ms=3, label=label, color=f"C{STRATEGY_NAMES.index(s)}")
        ax.set_title(metric.replace("_", " "))
        ax.set_xlabel("seconds of learning (choose + simulate + train)")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"explore on {runs.env} at equal wall time: mean over seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
