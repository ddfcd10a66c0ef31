"""``mpcu bench --section dimension``: MPCu's gradient against the sampling planners as the action grows.

The same learned objective (MPCu's multi-step curiosity, the shipped models) on the same held-out
layouts, at action dimensions 2 (tower2d), 3 (tower3d), and ``H x A`` for the arms at
``H in (5, 10, 20, 40)`` (arm2d: 2 torques per step, arm3d: 6). Every planner at every budget (model
transitions, :mod:`mpcu.plan.planners`' convention); the gradient planner also at a fifth of each
budget, for the "fewer evaluations" target. Each cell: the objective reached (mean, 95% CI), the
wall-clock per decision (median, one torch thread), and MuJoCo's interaction rate of the chosen action.

Objective ratios are taken on the linear scale: the objective is ``log`` of the predicted mean pose
error, so "95% of the best peer's objective" means ``exp(g) >= 0.95 exp(p)``, i.e. ``g >= p + log 0.95``.
A learned objective can be exploited (an ascent can reach predicted errors no real scenario has), so
each variant is also judged by MuJoCo's interaction rate, beside the privileged heuristic's
(:mod:`mpcu.plan.privileged`: true geometry, no model) on the same layouts.

``python -m mpcu.bench.dimension FILE.json`` prints the tables and redraws the plots from a saved sweep.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from mpcu.envs import make_env
from mpcu.evaluate import EvalConfig, evaluate, held_out_cases, mean_ci, measure
from mpcu.plan.objectives import curiosity_cost
from mpcu.plan.privileged import aim_actions
from mpcu.sim import Simulator
from mpcu.storage import default_run_dir, load_run, write_json

Printer = Callable[[str], None]
BUDGETS = (256, 1024, 4096, 16384)
HORIZONS = (5, 10, 20, 40)
PEERS = ("sampling", "cem", "mppi", "icem")
FEWER = 5
"""The gradient planner is also measured at ``budget // FEWER`` (the target: <= 20% of the peers' evaluations)."""
RATIO = math.log(0.95)
"""``log 0.95``: the objective margin of "95% of the best peer's"."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Cell:
    """One planner at one budget in one scene variant."""

    env: str
    horizon: int
    dim: int
    """``H x A``: numbers per action."""
    planner: str
    budget: int
    objective: float
    ci_low: float
    ci_high: float
    interaction: float
    ms: float
    """Median wall-clock per decision, milliseconds."""
    evaluations: float
    """Mean model transitions actually spent."""


def privileged_rate(env_name: str, horizon: int | None, episodes: int) -> float:
    """MuJoCo interaction rate of the privileged heuristic on the sweep's layouts of this variant."""
    env = make_env(env_name, horizon)
    cases = held_out_cases(env, episodes, seed=1)
    qpos, qvel = env.initial_qpos_qvel(cases.layout)
    with Simulator(env) as sim:
        return float(measure(env, sim, qpos, qvel, aim_actions(env, cases.layout)).interacted.mean())


def run_cells(env_name: str, horizon: int | None, episodes: int, budgets: Sequence[int],
              planners: Sequence[str], out: Printer) -> list[Cell]:
    """Every planner at every budget it can afford on the same ``episodes`` held-out layouts."""
    env = make_env(env_name, horizon)
    space = env.action_space
    models = load_run(default_run_dir(env_name))
    cases = held_out_cases(env, episodes, seed=1)
    cost = curiosity_cost(space)
    cells = []
    for name in planners:
        own = sorted({*budgets, *(b // FEWER for b in budgets)}) if name == "gradient" else sorted(budgets)
        for budget in own:
            if budget < cost:
                continue
            config = EvalConfig(env=env_name, planner=name, budget=budget, episodes=episodes, seed=1, horizon=horizon)
            result = evaluate(config, models, cases)
            s = result.summary
            lo, hi = mean_ci(result.scores)
            cells.append(Cell(env=env_name, horizon=space.horizon, dim=space.size, planner=name, budget=budget,
                              objective=s["objective_mean"], ci_low=lo, ci_high=hi,
                              interaction=s["interaction_rate"], ms=s["decision_ms_median"],
                              evaluations=s["model_evaluations"]))
            out(f"  {env_name} H={space.horizon} {name:>8s} budget {budget:>6d}: objective {s['objective_mean']:7.3f} "
                f"[{lo:.3f}, {hi:.3f}], interaction {s['interaction_rate']:.3f}, {s['decision_ms_median']:.1f} ms")
    return cells


def _at(cells: list[Cell], planner: str, budget: int) -> Cell | None:
    return next((c for c in cells if c.planner == planner and c.budget == budget), None)


def _interp_objective(cells: list[Cell], planner: str, ms: float) -> float | None:
    """The planner's objective at ``ms`` per decision, interpolated in log time between its measured
    budgets; ``None`` outside its measured range (never extrapolated)."""
    pts = sorted((c.ms, c.objective) for c in cells if c.planner == planner)
    if not pts or ms < pts[0][0] or ms > pts[-1][0]:
        return None
    for (t0, y0), (t1, y1) in itertools.pairwise(pts):
        if t0 <= ms <= t1:
            w = 0.0 if t1 == t0 else (math.log(ms) - math.log(t0)) / (math.log(t1) - math.log(t0))
            return y0 + w * (y1 - y0)
    return pts[-1][1]


def verdicts(cells: list[Cell], budgets: Sequence[int]) -> list[dict[str, Any]]:
    """Per budget: gradient at a fifth of it vs the best peer at it, and gradient vs peers at equal wall-clock."""
    rows = []
    peers = sorted({c.planner for c in cells} - {"gradient", "random"})
    for budget in budgets:
        peer_cells = [c for p in peers if (c := _at(cells, p, budget)) is not None]
        fewer = _at(cells, "gradient", budget // FEWER)
        same = _at(cells, "gradient", budget)
        if not peer_cells or same is None:
            continue
        best = max(peer_cells, key=lambda c: c.objective)
        hits = max(peer_cells, key=lambda c: c.interaction)
        row: dict[str, Any] = {"budget": budget, "best_peer": best.planner, "best_peer_objective": best.objective,
                               "gradient_objective": same.objective, "gradient_ms": same.ms,
                               "best_peer_interaction": hits.interaction, "best_interaction_peer": hits.planner,
                               "gradient_interaction": same.interaction}
        if fewer is not None:
            row["gradient_fifth_objective"] = fewer.objective
            row["fifth_within_95pct"] = fewer.objective >= best.objective + RATIO
            row["gradient_fifth_interaction"] = fewer.interaction
        # Equal wall-clock: each peer's objective at gradient's time per decision, where measured.
        ahead = []
        for p in peers:
            y = _interp_objective(cells, p, same.ms)
            if y is not None:
                ahead.append(same.objective > y)
        row["equal_time_peers_compared"] = len(ahead)
        row["ahead_at_equal_time"] = bool(ahead) and all(ahead)
        rows.append(row)
    return rows


def plot(cells: list[Cell], path: str | Path, *, metric: str = "objective",
         privileged: dict[str, float] | None = None) -> None:
    """``metric`` (``objective`` or ``interaction``) vs model transitions, one panel per scene variant, one
    line per planner (PNG); with ``interaction``, the privileged heuristic's rate as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = sorted({(c.dim, c.env, c.horizon) for c in cells})
    cols = min(4, len(variants))
    rows = math.ceil(len(variants) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.4 * rows), squeeze=False)
    for ax, (dim, env, h) in zip(axes.flat, variants, strict=False):
        mine = [c for c in cells if c.env == env and c.horizon == h]
        for planner in sorted({c.planner for c in mine}):
            pts = sorted((c.budget, c.objective, c.ci_low, c.ci_high, c.interaction) for c in mine
                         if c.planner == planner)
            x = [p[0] for p in pts]
            width = 2.2 if planner == "gradient" else 1.2
            if metric == "objective":
                ax.plot(x, [p[1] for p in pts], marker="o", lw=width, label=planner)
                ax.fill_between(x, [p[2] for p in pts], [p[3] for p in pts], alpha=0.15)
            else:
                ax.plot(x, [p[4] for p in pts], marker="o", lw=width, label=planner)
        key = f"{env}/{h}"
        if metric == "interaction" and privileged and key in privileged:
            ax.axhline(privileged[key], color="black", ls="--", lw=1, label="privileged heuristic")
        ax.set_xscale("log")
        ax.set_title(f"{env} H={h}: {dim} numbers")
        ax.set_xlabel("model transitions per decision")
        ax.set_ylabel("objective (predicted log error)" if metric == "objective" else "MuJoCo interaction rate")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(variants):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=8)
    fig.tight_layout()
    tmp = Path(str(path) + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)


def bench_dimension(envs: Sequence[str], episodes: int, out: Printer, *, budgets: Sequence[int] = BUDGETS,
                    horizons: Sequence[int] = HORIZONS, planners: Sequence[str] = ("gradient", *PEERS),
                    plot_path: str | Path | None = "bench-dimension.png") -> list[Cell]:
    """The sweep; prints the tables and the targets, writes the plots and ``<plot>.json`` with every cell."""
    cells: list[Cell] = []
    privileged: dict[str, float] = {}
    out(f"\n## dimension sweep: MPCu's curiosity objective on {episodes} held-out layouts per scene variant "
        f"(budgets in model transitions; gradient also at a fifth of each)")
    for env_name in envs:
        one_push = make_env(env_name).action_space.horizon == 1
        for h in [None] if one_push else horizons:
            cells += run_cells(env_name, h, episodes, budgets, planners, out)
            key = f"{env_name}/{make_env(env_name, h).action_space.horizon}"
            privileged[key] = privileged_rate(env_name, h, episodes)
    summary = report(cells, privileged, budgets, out, plot_path)
    if plot_path is not None:
        write_json(str(plot_path) + ".json", {"cells": [dataclasses.asdict(c) for c in cells], "verdicts": summary,
                                              "privileged": privileged, "budgets": list(budgets),
                                              "episodes": episodes})
        out(f"every cell: {plot_path}.json")
    return cells


def report(cells: list[Cell], privileged: dict[str, float], budgets: Sequence[int], out: Printer,
           plot_path: str | Path | None) -> list[dict[str, Any]]:
    """Print the sweep's table and its targets; draw the plots; return the verdict rows."""
    from mpcu.bench import _table

    out("")
    _table(out, ["scene", "H", "dim", "planner", "budget", "objective", "95% CI", "interaction", "ms/decision"],
           [[c.env, c.horizon, c.dim, c.planner, c.budget, c.objective, f"[{c.ci_low:.3f}, {c.ci_high:.3f}]",
             c.interaction, c.ms] for c in cells])
    out("\n### targets (dimension >= 40: gradient at a fifth of the budget >= 95% of the best peer; "
        "ahead at equal wall-clock); MuJoCo interaction beside them, and the privileged heuristic's")
    summary = []
    for key in sorted({(c.dim, c.env, c.horizon) for c in cells}):
        mine = [c for c in cells if (c.dim, c.env, c.horizon) == key]
        for v in verdicts(mine, budgets):
            summary.append({"env": key[1], "horizon": key[2], "dim": key[0], **v,
                            "privileged_interaction": privileged.get(f"{key[1]}/{key[2]}", math.nan)})
    _table(out, ["scene", "H", "dim", "budget", "best peer", "peer obj", "gradient obj", "gradient@1/5 obj",
                 ">=95% at 1/5", "ahead at equal time (peers)",
                 "interaction: best peer / gradient / @1/5 / privileged"],
           [[s["env"], s["horizon"], s["dim"], s["budget"], s["best_peer"], s["best_peer_objective"],
             s["gradient_objective"], s.get("gradient_fifth_objective", math.nan),
             _yes(s.get("fifth_within_95pct")), f"{_yes(s['ahead_at_equal_time'])} ({s['equal_time_peers_compared']})",
             f"{s['best_peer_interaction']:.2f} {s['best_interaction_peer']} / {s['gradient_interaction']:.2f} / "
             f"{s.get('gradient_fifth_interaction', math.nan):.2f} / {s['privileged_interaction']:.2f}"]
            for s in summary])
    high = [s for s in summary if s["dim"] >= 40]
    if high:
        fifth = all(s.get("fifth_within_95pct", False) for s in high)
        timed = all(s["ahead_at_equal_time"] for s in high if s["equal_time_peers_compared"])
        out(f"dimension >= 40, every budget: gradient at 1/5 >= 95% of the best peer: {_pass(fifth)}; "
            f"ahead at equal wall-clock where compared: {_pass(timed)}")
        for env_name in sorted({s["env"] for s in high}):
            scene_rows = [s for s in high if s["env"] == env_name]
            held = [f"H={s['horizon']} {s['budget']}" for s in scene_rows if s.get("fifth_within_95pct")]
            out(f"  {env_name}: 1/5 target held at {', '.join(held) or 'no budget'} of {len(scene_rows)} "
                "(H, budget) pairs")
    if plot_path is not None:
        plot(cells, plot_path)
        inter = Path(plot_path).with_name(Path(plot_path).stem + "-interaction.png")
        plot(cells, inter, metric="interaction", privileged=privileged)
        out(f"plots: {plot_path} (objective), {inter} (MuJoCo interaction)")
    return summary


def _yes(v: bool | None) -> str:
    return "-" if v is None else ("yes" if v else "no")


def _pass(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def load_cells(path: str | Path) -> list[Cell]:
    """Cells written by :func:`bench_dimension` (to rebuild the table or the plot)."""
    return [Cell(**c) for c in json.loads(Path(path).read_text())["cells"]]



def main(argv: Sequence[str] | None = None) -> None:
    """Reprint the tables and redraw the plots of a saved sweep (``FILE.json`` beside its PNG)."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m mpcu.bench.dimension", description=main.__doc__)
    p.add_argument("json", help="the sweep's <plot>.json")
    p.add_argument("--plot", help="PNG to draw (default: the JSON's name without .json)")
    args = p.parse_args(argv)
    saved = json.loads(Path(args.json).read_text())
    cells = [Cell(**c) for c in saved["cells"]]
    report(cells, saved.get("privileged", {}), saved.get("budgets", BUDGETS), print,
           args.plot or args.json.removesuffix(".json"))


if __name__ == "__main__":
    main()
