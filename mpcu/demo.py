"""``mpcu demo``: the short end-to-end run (generate, train, evaluate) the README starts with."""

from __future__ import annotations

import dataclasses
import tempfile
from collections.abc import Callable
from pathlib import Path

from mpcu.data import GenerateConfig, generate
from mpcu.evaluate import EvalConfig, evaluate
from mpcu.learn.train import TrainConfig, train
from mpcu.storage import default_run_dir, load_dataset, load_run, save_run


def run(*, env: str, scenarios: int, steps: int, episodes: int, out: Callable[[str], None]) -> None:
    """Generate ``scenarios``, train ``steps``, then compare pre- and post-MPCu interaction rates."""
    with tempfile.TemporaryDirectory() as tmp:
        data_path = Path(tmp) / "demo.npz"
        out(f"[1/3] simulating {scenarios} {env} scenarios in MuJoCo ...")
        generate(GenerateConfig(env=env, n=scenarios, seed=0), data_path)
        out(f"[2/3] training the dynamics model ({steps} steps) and the curiosity model ...")
        config = dataclasses.replace(TrainConfig(), steps=steps, curiosity_steps=max(500, steps // 2))
        result = train(load_dataset(data_path), config)
        save_run(Path(tmp) / "run", result.models, history=result.history, summary=result.summary)
        s = result.summary
        out(f"      held-out dynamics loss {s['heldout_dynamics_loss']:.4f}, "
            f"curiosity loss {s['heldout_curiosity_loss']:.4f} ({s['train_seconds']:.0f} s)")
        out(f"[3/3] choosing actions on {episodes} held-out layouts; MuJoCo judges the outcome")
        rows = []
        for label, models in (("demo model", result.models), ("shipped model", load_run(default_run_dir(env)))):
            for planner in ("random", "gradient"):
                summary = evaluate(EvalConfig(env=env, planner=planner, episodes=episodes, seed=1), models).summary
                rows.append((label, planner, summary))
    out("")
    out(f"{'model':<14} {'planner':<9} {'pre-MPCu':>9} {'post':>6} {'multi':>6} {'contact':>8}")
    for label, planner, s in rows:
        out(f"{label:<14} {planner:<9} {s['pre_interaction_rate']:>9.3f} {s['interaction_rate']:>6.3f} "
            f"{s['multi_interaction_rate']:>6.3f} {s['contact_rate']:>8.3f}")
    out("(interaction rate: share of layouts where an object moved > 10% of its size)")
