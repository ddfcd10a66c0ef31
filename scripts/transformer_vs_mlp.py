"""The object-centric transformer against the MLP on tower2d, at an equal training budget; prints a table, writes JSON.

Every variant (``KIND[-ATTENTION]:ROLLOUT_STEPS[:NOISE]``: the model, the transformer's
``TrainConfig.attention``, ``TrainConfig.rollout_steps`` and ``TrainConfig.input_noise``) trains on the same
generated scenarios with the same optimiser steps and transitions per step (only the model, its width and
the rollout length differ), then is scored on the fixed interaction-rich test set
(:func:`mpcu.learn.testsets.fixed_cases`, ``aimed``) by :func:`mpcu.learn.errors.model_errors`: the
20-step open-loop rollout error and the one-step errors of the boxes. The transformer, trained on three
boxes, is also scored on towers of four and five boxes (the MLP refuses them: its input has a fixed size).
Each transformer is checked against the best MLP variant. ``--aimed-fraction F`` trains every model on data
whose last ``F`` of scenarios are aimed pushes instead of random ones (:func:`with_aimed`).

Two more figures say what a rollout error is worth on this chaotic test set: the error of every model at
``HORIZONS`` steps (the targets are at 20), and MuJoCo's own sensitivity (:func:`chaos_floor`): the same
scenarios simulated again with every force scaled by ``1 + eps * N(0, 1)``, scored against the originals
as if they were a model's rollout: one such draw (``chaos_floor``), and the mean state of :data:`CHAOS_DRAWS`
draws (``chaos_mean_floor``). A toppling tower's outcomes spread, and their mean is nearer the original than a
typical draw is, so a model that predicts the average outcome of a push it knows only to ``eps`` can score below
one draw: the mean is the lower of the two floors. ``--floor-only`` prints and writes them (``floors.json``) and
trains nothing.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/transformer_vs_mlp.py --out runs/transformer_vs_mlp
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mpcu.data import GenerateConfig, generate
from mpcu.envs import TowerConfig, TowerEnv, make_env
from mpcu.envs.base import Env, Layout
from mpcu.evaluate import Cases
from mpcu.learn.errors import SimulatedCases, _errors, score_errors, simulate_cases
from mpcu.learn.models import M_POS, M_ROT, TrainedModels, adapt_to_scene
from mpcu.learn.testsets import fixed_cases
from mpcu.learn.train import TrainConfig, train
from mpcu.sim import simulate
from mpcu.storage import Dataset, load_dataset, save_run

FIGURES = ("rollout_position", "rollout_rotation", "one_step_position", "one_step_rotation", "one_step_pose")
TARGET_ROLLOUT_RATIO = 0.5
"""The issue's target: the transformer's 20-step rollout error at most this times the MLP's (3 boxes)."""
TARGET_GROWTH = 2.0
"""The issue's target: trained on 3 boxes, its error on 4 and 5 boxes at most this times its error on 3."""
HORIZONS = (1, 5, 10, 20)
"""Open-loop steps at which the rollout errors are also reported (the scenarios have 20)."""
AIMED_TRAIN_SEED = 1000
"""``--aimed-fraction``'s aimed training pushes come from seed ``AIMED_TRAIN_SEED + --seed`` (the test set's is
:data:`mpcu.learn.testsets.TEST_SEED`)."""
CHAOS_EPS = (1e-4, 1e-3, 1e-2)
"""Relative force perturbations of :func:`chaos_floor`."""
CHAOS_DRAWS = 16
"""Perturbed reruns averaged by :func:`chaos_floor`'s ``mean`` (draw ``k`` from seed ``k``; draw 0 is ``one``)."""


def tower(boxes: int) -> Env:
    """The registered tower2d variant with ``boxes`` boxes, or one built here until it is registered."""
    if boxes == 3:
        return make_env("tower2d")
    name = f"tower2d-boxes{boxes}"
    try:
        return make_env(name)
    except ValueError:
        return TowerEnv(name, TowerConfig(dims=2, n_boxes=boxes))


def with_aimed(data: Dataset, env: Env, fraction: float, *, seed: int) -> Dataset:
    """``data`` with its last ``fraction`` of scenarios replaced by aimed pushes simulated in MuJoCo: the aimed test
    set's kind of case (:func:`mpcu.learn.testsets.fixed_cases`) from another seed, so none is a test case."""
    if not 0 < fraction <= 1:
        raise SystemExit(f"--aimed-fraction must be in (0, 1], got {fraction}")
    n = round(fraction * len(data))
    keep = len(data) - n
    aimed = fixed_cases(env, "aimed", n=n, seed=seed)
    qpos, qvel = env.initial_qpos_qvel(aimed.layout)
    action = env.action_space.project(torch.from_numpy(np.asarray(aimed.action, dtype=float))).numpy()
    states = simulate(env, qpos, qvel, action, nthread=1).states
    layout = Layout({f: np.concatenate([data.layout[f][:keep], aimed.layout[f]]) for f in env.layout_fields})
    return Dataset(states=np.concatenate([data.states[:keep], states.astype(data.states.dtype)]),
                   action=np.concatenate([data.action[:keep], action.astype(data.action.dtype)]),
                   layout=layout, meta={**data.meta, "aimed_fraction": fraction, "aimed_seed": seed})


def score(models: TrainedModels, env: Env, cases: SimulatedCases) -> dict[str, Any]:
    """``score_errors(...).summary()`` on the scene's simulated test cases, each target's rollout errors
    (``per_object``) and the errors at :data:`HORIZONS`,
    or why the model refused the scene."""
    try:
        errors = score_errors(models, env, cases)
        out = {**errors.summary(), "per_object": errors.per_object()}
        bound = adapt_to_scene(models, env).dynamics
    except ValueError as exc:
        return {"refused": str(exc)}
    with torch.no_grad():
        rolled = bound.rollout(cases.true[:, 0], env.action_space.per_step(cases.action))
    out["horizons"] = horizon_errors(env, rolled, cases.true)
    return out


def horizon_errors(env: Env, pred: torch.Tensor, true: torch.Tensor) -> dict[str, list[float]]:
    """Mean position (sizes) and rotation (rad) errors of the targets at :data:`HORIZONS` of ``[B, T + 1, N, 15]``."""
    targets = list(env.targets)
    sizes = torch.tensor([env.rows[i].size for i in targets], dtype=torch.float32)
    pos, rot = _errors(pred[:, list(HORIZONS)][:, :, targets], true[:, list(HORIZONS)][:, :, targets], sizes)
    return {"position": pos.mean((0, 2)).tolist(), "rotation": rot.mean((0, 2)).tolist()}


def chaos_floor(env: Env, cases: Cases, true: SimulatedCases, eps: float,
                draws: int = CHAOS_DRAWS) -> dict[str, dict[str, list[float]]]:
    """MuJoCo against itself: the cases rerun ``draws`` times with every force scaled by ``1 + eps * N(0, 1)``
    (draw ``k`` from seed ``k``), scored as a rollout: draw 0 alone (``one``) and the mean state of all draws
    (``mean``)."""
    action = np.asarray(cases.action, dtype=float)
    runs = []
    for k in range(draws):
        noise = np.random.default_rng(k).standard_normal(action.shape)
        runs.append(simulate_cases(env, dataclasses.replace(cases, action=action * (1 + eps * noise)), nthread=1).true)
    return {"one": horizon_errors(env, runs[0], true.true),
            "mean": horizon_errors(env, torch.stack(runs).mean(0), true.true)}


def stay_put(env: Env, cases: SimulatedCases) -> dict[str, float]:
    """The errors of predicting no motion at all (every box where it started): what a rollout error is worth."""
    true = cases.true
    targets = list(env.targets)
    sizes = torch.tensor([env.rows[i].size for i in targets])
    moved = true[:, -1, targets] - true[:, 0, targets]
    return {"rollout_position": float((moved[..., M_POS].norm(dim=-1) / sizes).mean()),
            "rollout_rotation": float(moved[..., M_ROT].norm(dim=-1).mean())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/transformer_vs_mlp", help="folder for the dataset, runs and results.json")
    p.add_argument("--n", type=int, default=4000, help="training scenarios to generate")
    p.add_argument("--steps", type=int, default=3000, help="dynamics optimiser steps (every model)")
    p.add_argument("--batch-size", type=int, default=512, help="transitions per step (every model)")
    p.add_argument("--variants", default="mlp:1,mlp:4,transformer:1,transformer:4,transformer-sigmoid:1,"
                   "transformer-sigmoid:4", help="comma-separated KIND[-ATTENTION]:ROLLOUT_STEPS[:NOISE] to train")
    p.add_argument("--mlp-hidden", type=int, default=256, help="the MLP's width (the shipped models': 256)")
    p.add_argument("--mlp-layers", type=int, default=3)
    p.add_argument("--hidden", type=int, default=64, help="the transformer's token width")
    p.add_argument("--layers", type=int, default=2, help="the transformer's attention blocks")
    p.add_argument("--neighbour-radius", type=float, default=0.0,
                   help="the transformer's interaction radius, box edges (TrainConfig.neighbour_radius; 0: all pairs)")
    p.add_argument("--aimed-fraction", type=float, default=0.0,
                   help="share of the training scenarios replaced by aimed pushes (the test set's kind, another seed)")
    p.add_argument("--cases", type=int, default=300, help="aimed test cases per scene")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--floor-only", action="store_true", help="score MuJoCo against itself only; train nothing")
    args = p.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    base = TrainConfig(steps=args.steps, curiosity_steps=200, batch_size=args.batch_size, seed=args.seed,
                       eval_every=max(1, args.steps // 5))
    sizes = {"mlp": (args.mlp_hidden, args.mlp_layers), "transformer": (args.hidden, args.layers)}
    scenes = {boxes: tower(boxes) for boxes in (3, 4, 5)}
    tests = {boxes: fixed_cases(env, "aimed", n=args.cases) for boxes, env in scenes.items()}
    simulated = {boxes: simulate_cases(env, tests[boxes], nthread=1) for boxes, env in scenes.items()}
    floors = {str(boxes): {f"{eps:g}": chaos_floor(env, tests[boxes], simulated[boxes], eps) for eps in CHAOS_EPS}
              for boxes, env in scenes.items()}
    still = {str(boxes): stay_put(env, simulated[boxes]) for boxes, env in scenes.items()}
    results: dict[str, Any] = {
        "args": vars(args), "models": {}, "stay_put": still, "chaos_draws": CHAOS_DRAWS,
        "chaos_floor": {b: {e: f["one"] for e, f in fs.items()} for b, fs in floors.items()},
        "chaos_mean_floor": {b: {e: f["mean"] for e, f in fs.items()} for b, fs in floors.items()},
    }
    if args.floor_only:
        out.mkdir(parents=True, exist_ok=True)
        print(table(results))
        (out / "floors.json").write_text(json.dumps(results, indent=2) + "\n")
        return
    data_path = out / f"tower2d-{args.n}-seed{args.seed}.npz"
    if not data_path.is_file():
        generate(GenerateConfig(env="tower2d", n=args.n, seed=args.seed), data_path, nthread=1)
    data = load_dataset(data_path)
    if args.aimed_fraction:
        data = with_aimed(data, tower(3), args.aimed_fraction, seed=AIMED_TRAIN_SEED + args.seed)
    for variant in args.variants.split(","):
        model, k, *rest = variant.split(":")
        kind, _, attention = model.partition("-")
        noise = float(rest[0]) if rest else 0.0
        hidden, layers = sizes[kind]
        config = dataclasses.replace(base, model=kind, hidden=hidden, layers=layers, rollout_steps=int(k),
                                     input_noise=noise, attention=attention or "softmax",
                                     neighbour_radius=args.neighbour_radius if kind == "transformer" else 0.0)
        t0 = time.perf_counter()
        trained = train(data, config)
        dyn_seconds = next(r["elapsed_s"] for r in trained.history if r["step"] == config.steps)
        label = f"{model} k={k}" + (f" noise={noise:g}" if noise else "")
        run_dir = out / (f"run-{model}-k{k}" + (f"-noise{noise:g}" if noise else ""))
        save_run(run_dir, trained.models, history=trained.history, summary=trained.summary)
        row: dict[str, Any] = {
            "kind": kind, "train_config": dataclasses.asdict(config), "dynamics_train_s": dyn_seconds,
            "train_s": time.perf_counter() - t0,
            "parameters": sum(q.numel() for q in trained.models.dynamics.parameters()),
            "heldout_dynamics_pose_error": trained.summary["heldout_dynamics_pose_error"],
        }
        row["scenes"] = {str(boxes): score(trained.models, env, simulated[boxes]) for boxes, env in scenes.items()}
        results["models"][label] = row
        (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    print(table(results))
    results["checks"] = checks(results)
    for line in results["checks"]["lines"]:
        print(line)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")


def table(results: dict[str, Any]) -> str:
    """One line per model and scene: the boxes' errors (positions in box edges, rotations in radians)."""
    head = f"{'model':<26}{'boxes':>6}{'params':>8}{'train_s':>8}" + "".join(f"{f:>18}" for f in FIGURES)
    lines = [head, "-" * len(head)]
    for label, row in results["models"].items():
        for boxes, s in row["scenes"].items():
            start = f"{label:<26}{boxes:>6}{row['parameters']:>8}{row['dynamics_train_s']:>8.0f}"
            if "refused" in s:
                lines.append(f"{start}  refused: {s['refused']}")
            else:
                lines.append(start + "".join(f"{s[f]:>18.4f}" for f in FIGURES))
    for boxes, s in results["stay_put"].items():
        lines.append(f"{'no motion':<26}{boxes:>6}{'':>16}" + "".join(f"{s[f]:>18.4f}" for f in FIGURES[:2]))
    steps = "/".join(str(h) for h in HORIZONS)
    lines += ["", f"rollout error after {steps} steps: position (sizes) | rotation (rad)"]
    for label, row in results["models"].items():
        for boxes, s in row["scenes"].items():
            if "horizons" in s:
                lines.append(f"{label:<26}{boxes:>3} boxes  " + _horizons(s["horizons"]))
    for key, what in (("chaos_floor", "one"), ("chaos_mean_floor", f"mean of {results.get('chaos_draws')}")):
        for boxes, floors in results.get(key, {}).items():
            for eps, h in floors.items():
                lines.append(f"{'MuJoCo x(1+' + eps + 'N), ' + what:<32}{boxes:>3} boxes  " + _horizons(h))
    return "\n".join(lines)


def _horizons(h: dict[str, list[float]]) -> str:
    return " ".join(f"{v:6.3f}" for v in h["position"]) + "  | " + " ".join(f"{v:6.3f}" for v in h["rotation"])


def checks(results: dict[str, Any]) -> dict[str, Any]:
    """The issue's two targets, as measured: each transformer against the best MLP (by 3-box rollout position)."""
    models = results["models"]
    out: dict[str, Any] = {"lines": []}
    mlps = [label for label, row in models.items() if row["kind"] == "mlp"]
    best = min(mlps, key=lambda label: models[label]["scenes"]["3"]["rollout_position"]) if mlps else None
    if best is not None:
        for f in ("position", "rotation"):
            goal = TARGET_ROLLOUT_RATIO * models[best]["scenes"]["3"][f"rollout_{f}"]
            floor = {eps: h[f][-1] for eps, h in results["chaos_floor"]["3"].items()}
            mean = {eps: h[f][-1] for eps, h in results.get("chaos_mean_floor", {}).get("3", {}).items()}
            out["lines"].append(f"the 0.5x target, 3 boxes, rollout {f}: {goal:.3f}; MuJoCo itself with its forces "
                                "off by " + ", ".join(f"{eps}: {v:.3f}" for eps, v in floor.items())
                                + "; the mean of its draws " + ", ".join(f"{eps}: {v:.3f}" for eps, v in mean.items()))
    for label, row in models.items():
        if row["kind"] != "transformer":
            continue
        scenes = row["scenes"]
        for f in ("rollout_position", "rollout_rotation"):
            if best is not None:
                ratio = scenes["3"][f] / models[best]["scenes"]["3"][f]
                out[f"{label}: {f} / {best}'s"] = ratio
                verdict = "met" if ratio <= TARGET_ROLLOUT_RATIO else "MISSED"
                out["lines"].append(f"{label} / {best}, 3 boxes, {f}: {ratio:.2f} "
                                    f"(target <= {TARGET_ROLLOUT_RATIO}): {verdict}")
            for boxes in ("4", "5"):
                if "refused" in scenes[boxes]:
                    out["lines"].append(f"{label} {boxes} boxes: refused ({scenes[boxes]['refused']})")
                    continue
                growth = scenes[boxes][f] / scenes["3"][f]
                out[f"{label}: {f}, {boxes} boxes / 3"] = growth
                verdict = "met" if growth <= TARGET_GROWTH else "MISSED"
                out["lines"].append(f"{label}, {boxes} boxes / 3 boxes, {f}: {growth:.2f} "
                                    f"(target <= {TARGET_GROWTH}): {verdict}")
    return out


if __name__ == "__main__":
    main()
