"""A pilot, not a feature: do three-box towers whose boxes differ in mass teach a transformer taller towers' loads?

A box of a three-box tower never carries more than two boxes; the bottom box of five carries four. Here each
scenario of ``tower2d-lift`` gets its own box masses, each box's the nominal times a factor log-uniform in ``[LOW,
HIGH]`` (inertia scaled with it), simulated with one model per scenario (:meth:`mpcu.sim.Simulator.run`'s
``models``). The model must know the masses, and the state layout has no mass feature: the pilot writes each box's
log factor into its row's ``wx`` (:data:`mpcu.state.ANGVEL`'s first slot), which a planar scene never moves (the
script checks it is 0 before writing), so the dataset needs no new contract. The project's fixed test sets have
nominal masses, hence ``wx = 0 = log 1`` as MuJoCo records it, and score the model unchanged.

It writes one dataset per seed where a train sweep looks for it (``ROOT/tower2d-lift/transformer-sSEED/dataset.npz``,
the same scenarios, actions and seed as the sweep's own ``tower2d-lift`` data, only the masses differ); the sweep
then trains on it:

    .venv/bin/python scripts/tower_mass_pilot.py ROOT --seeds 2 [--low 0.5 --high 3.0] [--n 4000]
    .venv/bin/mpcu sweep train --env tower2d-lift --models transformer --seeds 2 --n 4000 --steps 3000 \\
        --curiosity-steps 200 --batch-size 512 --hidden 64 --layers 2 --rollout-steps 4 --attention sigmoid \\
        --test-n 300 --score-envs tower2d,tower2d-boxes4,tower2d-boxes5 --workers 2 --out ROOT
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path

import mujoco
import numpy as np
import torch
from tqdm import tqdm

from mpcu.data import GenerateConfig, dataset_meta, sample_actions
from mpcu.envs import make_env
from mpcu.envs.base import Env, Layout
from mpcu.sim import Simulator
from mpcu.state import ANGVEL, FloatArray
from mpcu.storage import LAYOUT_PREFIX, DatasetWriter

ENV = "tower2d-lift"
MASS_SLOT = ANGVEL.start
"""``wx``: never moved by a planar scene's hinge about ``y``."""


def mass_models(env: Env, boxes: list[int], factor: FloatArray) -> list[mujoco.MjModel]:
    """One model per scenario, its boxes' masses and inertias times ``factor [S, boxes]``."""
    ids = [mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, env.rows[i].body) for i in boxes]
    out = []
    for row in factor:
        m = copy.copy(env.model)
        for body, f in zip(ids, row, strict=True):
            m.body_mass[body] = env.model.body_mass[body] * f
            m.body_inertia[body] = env.model.body_inertia[body] * f
        out.append(m)
    return out


def write(path: Path, seed: int, n: int, low: float, high: float) -> None:
    env = make_env(ENV)
    # mpcu.data.generate's sampling, chunk by chunk, with the same seed: the sweep's own layouts and actions.
    rng, gen, chunk = np.random.default_rng(seed), torch.Generator().manual_seed(seed), GenerateConfig().chunk
    parts = [(env.sample_layouts(k, generator=rng), sample_actions(k, env, generator=gen))
             for k in (min(chunk, n - lo) for lo in range(0, n, chunk))]
    layout = Layout({f: np.concatenate([p[0][f] for p in parts]) for f in env.layout_fields})
    action = np.concatenate([p[1] for p in parts])
    boxes = [i for i, r in enumerate(env.rows) if r.name.startswith("box")]
    factor = np.exp(np.random.default_rng([seed, 99]).uniform(np.log(low), np.log(high), size=(n, len(boxes))))
    qpos, qvel = env.initial_qpos_qvel(layout)
    with Simulator(env) as sim:
        states = sim.run(qpos, qvel, action, models=mass_models(env, boxes, factor)).states
    moved = float(np.abs(states[..., MASS_SLOT]).max())
    if moved > 1e-9:
        raise SystemExit(f"error: {ENV}'s wx moved ({moved:.3g}): the slot is not free for the mass")
    states[:, :, boxes, MASS_SLOT] = np.log(factor)[:, None, :]
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = DatasetWriter(path)
    try:
        writer.append("states", states.astype(np.float32))
        writer.append("action", action.astype(np.float32))
        for field in env.layout_fields:
            writer.append(LAYOUT_PREFIX + field, layout[field])
        writer.finish({**dataset_meta(env), "n": n, "seed": seed,
                       "pilot": {"box_mass_factor": [low, high], "mass_slot": MASS_SLOT}})
    except BaseException:
        writer.abort()
        raise


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", type=Path, help="the train sweep's --out")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--n", type=int, default=4000)
    parser.add_argument("--low", type=float, default=0.5, help="smallest mass factor (default 0.5)")
    parser.add_argument("--high", type=float, default=3.0, help="largest mass factor (default 3.0)")
    args = parser.parse_args()
    if not 0 < args.low <= args.high:
        raise SystemExit(f"error: need 0 < --low <= --high, got {args.low} and {args.high}")
    if args.seeds <= 0 or args.n <= 0:
        raise SystemExit(f"error: --seeds and --n must be positive, got {args.seeds} and {args.n}")
    for seed in tqdm(range(args.seeds), desc="seeds", unit="seed"):
        write(args.root / ENV / f"transformer-s{seed}" / "dataset.npz", seed, args.n, args.low, args.high)


if __name__ == "__main__":
    main()
