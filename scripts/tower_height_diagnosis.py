"""Where a tower2d transformer trained on three boxes goes wrong on taller towers, one step at a time.

For one trained run, on the fixed interaction-rich test set (:func:`mpcu.learn.testsets.fixed_cases`, ``aimed``) of
``tower2d``, ``tower2d-boxes4`` and ``tower2d-boxes5``, teacher-forced (each step from MuJoCo's true state):

* **by speed**: each box's mean one-step position error (box edges) in bins of its speed before the step, so a
  taller tower's boxes can be compared with three-box boxes at the same speed;
* **at rest**: each row's predicted speed and drift after one step from the standing tower at rest with the push
  zeroed (MuJoCo: nothing moves), i.e. what the model makes of a stack it never saw;
* **training speeds**: how often boxes move that fast in the run's own training data (``dataset.npz`` beside
  the model, as a train sweep writes it), and the spread the model normalises their velocities by.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/tower_height_diagnosis.py RUN [--n 300] [--json FILE]
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mpcu.envs import make_env
from mpcu.learn.errors import simulate_cases
from mpcu.learn.models import M_POS, adapt_to_scene
from mpcu.learn.testsets import fixed_cases
from mpcu.learn.transformer import TransformerDynamics
from mpcu.storage import load_run

SCENES = ("tower2d", "tower2d-boxes4", "tower2d-boxes5")
SPEED_BINS = (0.0, 0.05, 0.3, 1.0, 2.0, 10.0)
"""Box speeds (m/s) before the step."""


def by_speed(run: Path, n: int) -> dict[str, Any]:
    models = load_run(run)
    out: dict[str, Any] = {}
    for name in SCENES:
        env = make_env(name)
        cases = simulate_cases(env, fixed_cases(env, "aimed", n), nthread=1)
        dyn = adapt_to_scene(models, env).dynamics
        true, per_step = cases.true, env.action_space.per_step(cases.action)
        b, t = per_step.shape[:2]
        with torch.no_grad():
            one = dyn.step(true[:, :-1].flatten(0, 1), per_step.flatten(0, 1)).view(b, t, *true.shape[2:])
            rest = dyn.step(true[:, 0], torch.zeros_like(per_step[:, 0]))
        sizes = torch.tensor([r.size for r in env.rows])
        err = (one[..., M_POS] - true[:, 1:, :, M_POS]).norm(dim=-1) / sizes
        speed = true[:, :-1, :, 3:6].norm(dim=-1)
        rows: dict[str, Any] = {}
        for i in env.targets:
            e, s = err[:, :, i].flatten(), speed[:, :, i].flatten()
            bins = []
            for lo, hi in itertools.pairwise(SPEED_BINS):
                k = (s >= lo) & (s < hi)
                bins.append({"speed": [lo, hi], "n": int(k.sum()), "error": float(e[k].mean()) if k.any() else None})
            rows[env.rows[i].name] = {"error": float(e.mean()), "max_speed": float(s.max()), "bins": bins}
        drift = (rest[..., M_POS] - true[:, 0, :, M_POS]).norm(dim=-1) / sizes
        out[name] = {"rows": rows, "rest_speed": rest[..., 3:6].norm(dim=-1).mean(0).tolist(),
                     "rest_drift": drift.mean(0).tolist()}
    dyn0 = models.dynamics
    data = run / "dataset.npz"
    if data.exists():
        states = np.load(data)["states"]
        box = np.linalg.norm(states[:, :, 1:, 3:6], axis=-1)
        out["training"] = {"box_speed_quantiles": dict(zip(("0.5", "0.9", "0.99", "0.999"),
                                                           np.quantile(box, [0.5, 0.9, 0.99, 0.999]).tolist(),
                                                           strict=True)),
                           "box_share_above_1": float((box > 1).mean()), "box_max_speed": float(box.max())}
    if isinstance(dyn0, TransformerDynamics):
        out.setdefault("training", {})["box_velocity_spread"] = dyn0.inputs.std[1, 3:6].tolist()
    return out


def table(result: dict[str, Any]) -> str:
    lines = ["one-step position error (box edges) by the box's speed before the step, m/s:"]
    for name in SCENES:
        lines.append(f"{name}  (at rest, push zeroed: predicted speed per row "
                     + " ".join(f"{v:.3f}" for v in result[name]["rest_speed"]) + " m/s)")
        for row, r in result[name]["rows"].items():
            cells = [f"[{b['speed'][0]:g},{b['speed'][1]:g}) n={b['n']:5d} "
                     + (f"{b['error']:.3f}" if b["error"] is not None else "  -  ") for b in r["bins"]]
            lines.append(f"  {row:<5} {r['error']:.3f} max {r['max_speed']:.2f}  " + " | ".join(cells))
    if "training" in result:
        lines.append(f"training data: {json.dumps(result['training'])}")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run", type=Path, help="a tower2d run directory (model.pt, config.json, maybe dataset.npz)")
    p.add_argument("--n", type=int, default=300, help="cases per test set (default 300)")
    p.add_argument("--json", type=Path, help="also write the figures here")
    args = p.parse_args()
    torch.set_num_threads(1)
    result = by_speed(args.run, args.n)
    print(table(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
