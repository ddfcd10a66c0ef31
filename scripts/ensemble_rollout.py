"""Several trained runs as one model: each step the mean of their predicted next states, scored against MuJoCo.

For runs of one scene (the seeds of a train sweep: ``DIR/*/transformer-s*``), on the fixed interaction-rich test set
(:func:`mpcu.learn.testsets.fixed_cases`, ``aimed``) of each scene named, the 20-step rollout errors (box edges and
radians, as ``mpcu error``) of every run alone, their mean, and of the ensemble
(:func:`mpcu.learn.ensemble.mean_of`, what ``mpcu error --run A --run B`` scores): a rollout whose next state is the
mean of the runs' predictions from the ensemble's own last state. A transformer trained on three boxes is bound to a
taller tower's rows as ``mpcu error`` binds it; an MLP scores only on a scene with its rows. The growth is each
scene's error over the first scene's. The ensemble costs its size times one run's training, so compare it with an
ensemble of the other model, not with one run.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/ensemble_rollout.py RUN [RUN ...] \
        [--scenes tower2d,tower2d-boxes4,tower2d-boxes5] [--n 300] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from mpcu.envs import make_env
from mpcu.learn.ensemble import mean_of
from mpcu.learn.errors import score_errors, simulate_cases
from mpcu.learn.models import TrainedModels, adapt_to_scene
from mpcu.learn.testsets import fixed_cases
from mpcu.storage import load_run


def _scores(models: TrainedModels, scenes: Sequence[str], n: int) -> dict[str, dict[str, float]]:
    out = {}
    for name in scenes:
        env = make_env(name)
        adapt_to_scene(models, env)  # refused before MuJoCo runs
        summary = score_errors(models, env, simulate_cases(env, fixed_cases(env, "aimed", n), nthread=1)).summary()
        out[name] = {k: float(summary[k]) for k in ("rollout_position", "rollout_rotation")}
    return out


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="run directories (mpcu train --out, a sweep's run folders)")
    p.add_argument("--scenes", default="tower2d,tower2d-boxes4,tower2d-boxes5", help="comma-separated scenes")
    p.add_argument("--n", type=int, default=300, help="cases of each scene's aimed test set")
    p.add_argument("--json", type=Path, help="write the figures here as well")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    scenes = args.scenes.split(",")
    try:
        runs = [load_run(r) for r in args.runs]
        mean = mean_of(runs)  # refuses runs of different scenes or kinds
        members = {str(r): _scores(m, scenes, args.n) for r, m in zip(args.runs, runs, strict=True)}
        ensemble = _scores(mean, scenes, args.n)
    except (OSError, ValueError) as exc:
        sys.exit(f"error: {exc}")
    result: dict[str, Any] = {"runs": members, "ensemble": ensemble, "scenes": scenes, "n": args.n,
                              "trained_on": runs[0].env}
    first = scenes[0]
    for name in scenes:
        alone = [r[name]["rollout_position"] for r in members.values()]
        line = (f"{name}: runs {' '.join(f'{x:.3f}' for x in alone)} (mean {statistics.mean(alone):.3f}), "
                f"ensemble {ensemble[name]['rollout_position']:.3f} position, "
                f"{ensemble[name]['rollout_rotation']:.3f} rotation")
        if name != first:
            growth = {k: ensemble[name][k] / ensemble[first][k] for k in ("rollout_position", "rollout_rotation")}
            result.setdefault("growth", {})[name] = growth
            line += f"; growth {growth['rollout_position']:.2f}x / {growth['rollout_rotation']:.2f}x"
        print(line)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
