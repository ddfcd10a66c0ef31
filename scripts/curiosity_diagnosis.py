"""What ranks a scene's dynamics errors: the curiosity model's prediction beside simple features of the scenario.

For one trained run (a run directory, or an explore round's ``round-K/models``) on a scene's two fixed test sets
(:func:`mpcu.learn.testsets.fixed_cases`), the Spearman rank correlation of the error the curiosity predicts,
measured on MuJoCo's trajectory (:func:`mpcu.learn.targets.curiosity_errors`, its log), with:

* **curiosity**: what MPCu ascends (:func:`mpcu.plan.objectives.predicted_log_error`), the calibration figure;
* **hit**: whether the action moved an object (MuJoCo's outcome, privileged);
* **object displacement**: how far MuJoCo moved the objects in all, first state to last (privileged);
* **predicted object path**: how far the dynamics model's own open-loop rollout moves them (no privilege: a
  curiosity could be given it);
* **action size**: the norm of the normalised action.

A privileged feature that ranks the errors far better than the curiosity does says what the curiosity fails to
foresee; the predicted path says whether the dynamics model itself foresees it. Also the mean log error on hits and
misses apart, and the curiosity's Spearman within each.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/curiosity_diagnosis.py RUN [--env arm3d] [--n 600] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import torch

from mpcu.envs import make_env
from mpcu.learn.errors import simulate_cases
from mpcu.learn.models import M_POS, adapt_to_scene
from mpcu.learn.targets import curiosity_errors, spearman
from mpcu.learn.testsets import TESTSET_KINDS, fixed_cases
from mpcu.plan.objectives import predicted_log_error
from mpcu.storage import load_run


def _binary_spearman(flag: torch.Tensor, values: torch.Tensor) -> float:
    """Spearman of a 0/1 feature with ``values``, ties ranked alike (the mean rank, affine in the flag itself)."""
    ranks = torch.argsort(torch.argsort(values)).double()
    return float(torch.corrcoef(torch.stack([flag.double(), ranks]))[0, 1])


def diagnose(run: Path, env_name: str, n: int) -> dict[str, Any]:
    """Per test set: the Spearman of the measured log error with each feature (the module docstring)."""
    env = make_env(env_name)
    models = adapt_to_scene(load_run(run), env)
    space = env.action_space
    bodies = [i for i, r in enumerate(env.rows) if r.kind == "body"]
    out: dict[str, Any] = {}
    for kind in TESTSET_KINDS:
        cases = simulate_cases(env, fixed_cases(env, kind, n))
        with torch.no_grad():
            actual = torch.log(curiosity_errors(models, space, cases.true, cases.action))
            curiosity = predicted_log_error(models, space, cases.true[:, 0], cases.action)
            rollout = models.dynamics.rollout(cases.true[:, 0], space.per_step(cases.action))
        hit = torch.from_numpy(cases.hit)
        position = cases.true[..., M_POS]
        displacement = (position[:, -1, bodies] - position[:, 0, bodies]).norm(dim=-1).sum(-1)
        predicted_path = (rollout[:, 1:, bodies][..., M_POS] - rollout[:, :-1, bodies][..., M_POS]).norm(dim=-1)
        size = (cases.action / torch.as_tensor(space.scale, dtype=torch.float32)).flatten(1).norm(dim=-1)
        out[kind] = {
            "cases": len(hit), "hit_share": float(hit.float().mean()),
            "spearman": {"curiosity": spearman(curiosity, actual), "hit": _binary_spearman(hit, actual),
                         "object_displacement": spearman(displacement, actual),
                         "predicted_object_path": spearman(predicted_path.sum(dim=(-1, -2)), actual),
                         "action_size": spearman(size, actual)},
            "mean_log_error": {"hits": float(actual[hit].mean()) if hit.any() else None,
                               "misses": float(actual[~hit].mean()) if (~hit).any() else None},
            "curiosity_spearman_within": {"hits": spearman(curiosity[hit], actual[hit]),
                                          "misses": spearman(curiosity[~hit], actual[~hit])},
        }
    return out


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--env", default="arm3d")
    parser.add_argument("--n", type=int, default=600, help="cases per test set")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args()
    if not (args.run / "config.json").is_file():
        parser.error(f"{args.run} holds no trained run (no config.json)")
    figures = diagnose(args.run, args.env, args.n)
    for kind, f in figures.items():
        ranks = "  ".join(f"{k} {v:.3f}" for k, v in f["spearman"].items())
        within = f["curiosity_spearman_within"]
        print(f"{kind} ({f['cases']} cases, {f['hit_share']:.2f} hit): Spearman with the measured log error: {ranks}")
        hits, misses = (_fmt(f["mean_log_error"][k]) for k in ("hits", "misses"))
        print(f"  mean log error on hits {hits}, misses {misses}; curiosity's Spearman within hits "
              f"{_fmt(within['hits'])}, within misses {_fmt(within['misses'])}")
    if args.json:
        args.json.write_text(json.dumps({"run": str(args.run), "env": args.env, "figures": figures}, indent=2) + "\n")


if __name__ == "__main__":
    main()
