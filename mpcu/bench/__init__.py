"""``mpcu bench``: the figures the core promises, measured and printed side by side.

Sections (each prints a table and the target it is held to):

* ``planners``: every planner on held-out layouts with the shipped model, per scene, and the
  scene's targets (towers: the first release's; arms: MPCu >= 0.9 and >= 3x random torques).
* ``calibration``: the shipped curiosity model against the truth on fresh held-out scenarios.
* ``scenes``: random-action interaction rates of each scene (a scene must not be luck: <= 0.3 for arms).
* ``budget``: ``gradient`` vs ``sampling`` interaction rate over model-evaluation budgets.
* ``trap``: is MPCu's choice driven by interaction or by sheer force? (one-step force scenes)
* ``generate``: scenarios/s of ``generate`` vs MuJoCo's own multi-threaded rollout, and peak memory.
* ``train``: wall time and held-out loss plateau of training on 50,000 scenarios.
* ``dimension``: gradient vs sampling, CEM, MPPI and iCEM as the action grows (:mod:`mpcu.bench.dimension`).
* ``mpc``: closed-loop goal reaching with every planner on the same goals (:mod:`mpcu.bench.mpc`).
* ``privileged``: the scripted heuristic with the true geometry, the yardstick for interaction
  (:mod:`mpcu.bench.privileged`).
* ``ray``: generation on Ray vs in this process, one vs two nodes, per-task overhead and a throughput model
  (:mod:`mpcu.bench.ray`; tower3d, once whatever the scenes).
"""

from __future__ import annotations

import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import mujoco
import mujoco.rollout
import numpy as np
import torch

from mpcu.data import GenerateConfig, generate, sample_actions
from mpcu.envs import make_env
from mpcu.evaluate import EvalConfig, evaluate, held_out_cases, measure
from mpcu.learn.models import to_model_state
from mpcu.learn.targets import heldout_calibration
from mpcu.learn.train import default_preset, train
from mpcu.plan.objectives import curiosity_cost
from mpcu.plan.planners import PLANNERS
from mpcu.sim import Simulator, default_threads, engine_scenario_rate, simulate
from mpcu.storage import default_run_dir, load_dataset, load_run

Printer = Callable[[str], None]
DEFAULT_SECTIONS = ("planners", "calibration", "scenes", "budget", "trap")


def _check(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def _table(out: Printer, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    cells = [[str(h) for h in header]] + [[f"{v:.3f}" if isinstance(v, float) else str(v) for v in r] for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(header))]
    for j, row in enumerate(cells):
        out("  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)))
        if j == 0:
            out("  ".join("-" * w for w in widths))


def bench_planners(env_name: str, episodes: int, out: Printer) -> dict[str, dict[str, Any]]:
    """Every planner at the default budget (1024 candidates' worth) on the same held-out cases."""
    models = load_run(default_run_dir(env_name))
    env = make_env(env_name)
    results = {}
    for name in PLANNERS:
        results[name] = evaluate(EvalConfig(env=env_name, planner=name, episodes=episodes, seed=1), models).summary
    budget = results["gradient"]["budget"]
    out(f"\n## planners on {episodes} held-out {env_name} layouts (shipped model, budget {budget} model transitions, "
        f"action {env.action_space.horizon} x {env.action_space.dim} = {env.action_space.size} numbers)")
    keys = [k for k in results["gradient"] if k.endswith("_rate") and not k.startswith("pre_")]
    keys += ["pre_interaction_rate", "objective_mean", "model_evaluations", "decision_ms_median",
             "action_fraction_mean"]
    _table(out, ["planner", *keys], [[n, *(r[k] for k in keys)] for n, r in results.items()])
    g, r = results["gradient"], results["random"]
    out(f"gradient interaction >= 0.9: {g['interaction_rate']:.3f} {_check(g['interaction_rate'] >= 0.9)}")
    triple = 3 * r["interaction_rate"]
    out(f"gradient >= 3x random ({triple:.3f}): {_check(g['interaction_rate'] >= triple)}")
    best = max((n for n in results if n != "random"), key=lambda n: results[n]["objective_mean"])
    out(f"highest objective: {best} ({results[best]['objective_mean']:.3f}; gradient {g['objective_mean']:.3f})")
    if env.action_space.horizon == 1:
        out(f"gradient >= pre-MPCu + 0.5 ({g['pre_interaction_rate'] + 0.5:.3f}): "
            f"{_check(g['interaction_rate'] >= g['pre_interaction_rate'] + 0.5)}")
        out(f"gradient multi-interaction >= 0.6: {g['multi_interaction_rate']:.3f} "
            f"{_check(g['multi_interaction_rate'] >= 0.6)}")
        out(f"gradient decision < 50 ms median: {g['decision_ms_median']:.1f} ms "
            f"{_check(g['decision_ms_median'] < 50)}")
        out(f"gradient >= sampling at {budget}: {g['interaction_rate']:.3f} vs "
            f"{results['sampling']['interaction_rate']:.3f} "
            f"{_check(g['interaction_rate'] >= results['sampling']['interaction_rate'])}")
    if env_name == "arm3d":
        out(f"gradient multi-object interaction >= 0.5: {g['multi_interaction_rate']:.3f} "
            f"{_check(g['multi_interaction_rate'] >= 0.5)}")
    if env_name == "arm2d":
        out(f"gradient decision < 300 ms median: {g['decision_ms_median']:.1f} ms "
            f"{_check(g['decision_ms_median'] < 300)}")
    return results


def bench_calibration(env_name: str, n: int, out: Printer) -> dict[str, float]:
    """The shipped curiosity objective against the dynamics model's actual error, on fresh scenarios."""
    env = make_env(env_name)
    models = load_run(default_run_dir(env_name))
    rng = np.random.default_rng([99, 0xCA1])
    layout = env.sample_layouts(n, generator=rng)
    action = sample_actions(n, env, generator=torch.Generator().manual_seed(99))
    qpos, qvel = env.initial_qpos_qvel(layout)
    rollouts = simulate(env, qpos, qvel, action)
    states = to_model_state(torch.from_numpy(rollouts.states).float())
    calib = heldout_calibration(models, env, states, torch.from_numpy(action).float(), rollouts.states)
    hits = float(env.measure(rollouts.states, rollouts.qpos).interacted.mean())
    out(f"\n## curiosity calibration on {n} fresh random {env_name} scenarios ({hits:.3f} of them hits)")
    _table(out, ["scenarios", "Spearman", "bias (log units, predicted - actual)"],
           [[name or "all", calib[f"curiosity_spearman{name and '_' + name}"],
             calib[f"curiosity_bias{name and '_' + name}"]] for name in ("", "hits", "misses")])
    return calib


def bench_scenes(env_name: str, n: int, out: Printer) -> dict[str, float]:
    """What random actions do in the scene: it must not make exploration a matter of luck."""
    env = make_env(env_name)
    rng = np.random.default_rng(0)
    layout = env.sample_layouts(n, generator=rng)
    action = sample_actions(n, env, generator=torch.Generator().manual_seed(0))
    qpos, qvel = env.initial_qpos_qvel(layout)
    with Simulator(env) as sim:
        rates = measure(env, sim, qpos, qvel, action).rates()
    out(f"\n## random actions in {env_name} ({n} scenarios, the scene's own sampler)")
    _table(out, list(rates), [list(rates.values())])
    if env.action_space.horizon > 1:
        out(f"random interaction <= 0.30: {rates['interaction_rate']:.3f} {_check(rates['interaction_rate'] <= 0.3)}")
    return rates


def bench_budget(env_name: str, episodes: int, out: Printer) -> None:
    """The interaction-rate curve over budgets (in candidates' worth of model transitions), gradient vs sampling."""
    models = load_run(default_run_dir(env_name))
    cost = curiosity_cost(make_env(env_name).action_space)
    budgets = tuple(b * cost for b in (16, 32, 64, 128, 256, 512, 1024))
    rows = []
    for b in budgets:
        row: list[Any] = [b]
        for name in ("gradient", "sampling", "cem"):
            s = evaluate(EvalConfig(env=env_name, planner=name, episodes=episodes, seed=1, budget=b), models).summary
            row += [s["interaction_rate"]]
        rows.append(row)
    out(f"\n## interaction rate over budget (model transitions; one candidate costs {cost}) on {episodes} "
        f"held-out {env_name} layouts")
    _table(out, ["budget", "gradient", "sampling", "cem"], rows)


def bench_trap(env_name: str, episodes: int, out: Printer) -> None:
    """Separates 'curious about interaction' from 'curious about speed'.

    If curiosity rewarded sheer force, MPCu would do no better than a full-force push in a
    random direction, and the curiosity model would score full-force misses as high as hits.
    """
    env = make_env(env_name)
    models = load_run(default_run_dir(env_name))
    space = env.action_space
    cases = held_out_cases(env, episodes, seed=1)
    qpos, qvel = env.initial_qpos_qvel(cases.layout)
    full = sample_actions(episodes, env, generator=torch.Generator().manual_seed(7))
    full *= space.limit[0] / np.linalg.norm(full, axis=-1, keepdims=True)
    weak = full * 0.5
    with Simulator(env) as sim:
        out_full = measure(env, sim, qpos, qvel, full)
        out_weak = measure(env, sim, qpos, qvel, weak)
    states = to_model_state(torch.from_numpy(env.object_states(qpos, qvel)).float())
    with torch.no_grad():
        score_full = models.curiosity.log_loss(states, torch.from_numpy(full[:, 0]).float()).numpy()
        score_weak = models.curiosity.log_loss(states, torch.from_numpy(weak[:, 0]).float()).numpy()
    hit, miss = out_full.moved.any(-1), ~out_full.moved.any(-1)
    grad_result = evaluate(EvalConfig(env=env_name, planner="gradient", episodes=episodes, seed=1), models, cases)
    grad = grad_result.summary
    # Aim: angle between MPCu's horizontal force and the ball-to-tower direction.
    d = cases.layout["ball"].shape[1]
    horiz = np.asarray(grad_result.action[:, 0] @ np.asarray(env.view.action_axes))[:, :: 2 if d == 1 else 1][:, :d]
    to_tower = cases.layout["tower"] - cases.layout["ball"]
    cos = (horiz * to_tower).sum(-1) / np.maximum(np.linalg.norm(horiz, axis=-1) * np.linalg.norm(to_tower, axis=-1),
                                                  1e-12)
    aim_deg = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    out(f"\n## the force trap on {episodes} held-out {env_name} layouts")
    _table(out, ["forces", "interaction_rate", "mean curiosity (log err)"], [
        ["random direction, |f| = max", float(hit.mean()), float(score_full.mean())],
        ["  of which hit the tower", 1.0, float(score_full[hit].mean()) if hit.any() else float("nan")],
        ["  of which missed", 0.0, float(score_full[miss].mean()) if miss.any() else float("nan")],
        ["random direction, |f| = max/2", float(out_weak.moved.any(-1).mean()), float(score_weak.mean())],
        ["gradient (MPCu)", grad["interaction_rate"], float("nan")],
    ])
    # Among misses, does the score grow with force? Compare full- vs half-force misses.
    both_miss = miss & ~out_weak.moved.any(-1)
    gap = float(score_full[hit].mean() - score_full[miss].mean()) if hit.any() and miss.any() else float("nan")
    speed = float((score_full[both_miss] - score_weak[both_miss]).mean()) if both_miss.any() else float("nan")
    out(f"curiosity gap hit - miss at full force: {gap:+.3f} log units; "
        f"full - half force on misses: {speed:+.3f} log units")
    out(f"MPCu: mean |f|/max_force {grad['action_fraction_mean']:.3f}, horizontal aim off the ball-to-tower line "
        f"median {np.median(aim_deg):.1f} deg, 90th percentile {np.percentile(aim_deg, 90):.1f} deg")
    ratio = gap / abs(speed) if speed else float("inf")
    out(f"interaction {grad['interaction_rate']:.3f} vs full-force random {float(hit.mean()):.3f} "
        f"(>= 2x: {_check(grad['interaction_rate'] >= 2 * float(hit.mean()))}); hitting the tower moves the "
        f"curiosity {ratio:.1f}x more than doubling the force of a miss (> 2x: {_check(ratio > 2)})")


def _mujoco_rollout_rate(env_name: str, n: int) -> float:
    """Scenarios/s of MuJoCo's own multi-threaded ``rollout`` on generation's scenarios, every core, no Python
    in the loop (the controls and states prepared beforehand): the engine's limit for ``generate``."""
    env = make_env(env_name)
    rng = np.random.default_rng(0)
    layout = env.sample_layouts(n, generator=rng)
    qpos, qvel = env.initial_qpos_qvel(layout)
    ctrl = env.to_ctrl(sample_actions(n, env, generator=torch.Generator().manual_seed(0)))
    m, cores = env.model, default_threads()
    full = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
    off = mujoco.mj_stateSize(m, int(mujoco.mjtState.mjSTATE_TIME))
    state = np.zeros((n, mujoco.mj_stateSize(m, full)))
    state[:, off : off + m.nq], state[:, off + m.nq : off + m.nq + m.nv] = qpos, qvel
    datas = [mujoco.MjData(m) for _ in range(cores)]
    with mujoco.rollout.Rollout(nthread=cores) as pool:
        start = time.perf_counter()
        for lo in range(0, n, 512):
            pool.rollout(m, datas, state[lo : lo + 512], ctrl[lo : lo + 512])
        return n / (time.perf_counter() - start)


def bench_generate(env_name: str, n: int, out: Printer) -> dict[str, float]:
    """``generate`` throughput vs MuJoCo's own multi-threaded rollout on the same kind of scenarios."""
    env = make_env(env_name)
    rng = np.random.default_rng(0)
    layout = env.sample_layouts(512, generator=rng)
    qpos, qvel = env.initial_qpos_qvel(layout)
    single = engine_scenario_rate(env, qpos, qvel, sample_actions(512, env, generator=torch.Generator().manual_seed(0)))
    engine = _mujoco_rollout_rate(env_name, 4096)
    cores = default_threads()
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "mpcu", "generate", "--env", env_name, "--n", str(n), "--seed", "0",
             "--out", str(Path(tmp) / "bench.npz")],
            check=True, stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
        )
        elapsed = time.perf_counter() - start
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    rate = n / elapsed
    out(f"\n## generate {n} {env_name} scenarios on {cores} cores")
    _table(out, ["single-thread engine scen/s", "cores x single", "mujoco.rollout scen/s (all cores)",
                 "generate scen/s", "ratio to mujoco.rollout", "wall s (incl. start-up)", "peak RSS MB"],
           [[single, cores * single, engine, rate, rate / engine, elapsed, peak_mb]])
    out(f"ratio >= 0.85: {_check(rate / engine >= 0.85)}; peak memory < 2048 MB: {_check(peak_mb < 2048)}")
    return {"single": single, "engine": engine, "rate": rate, "peak_mb": peak_mb}


def bench_train(env_name: str, data: str | None, out: Printer) -> None:
    """Train the default preset on 50,000 scenarios; report wall time and held-out plateau."""
    with tempfile.TemporaryDirectory() as tmp:
        path = data and str(Path(data) / f"{env_name}-50k.npz")
        if not path or not Path(path).exists():
            path = str(Path(tmp) / "train.npz")
            generate(GenerateConfig(env=env_name, n=50_000, seed=0), path)
        dataset = load_dataset(path)
    torch.set_num_threads(default_threads())
    result = train(dataset, default_preset(env_name))
    hist = [r for r in result.history if "heldout_dynamics_loss" in r]
    cur = [r for r in result.history if "heldout_curiosity_loss" in r]
    out(f"\n## train the default preset on {len(dataset)} {env_name} scenarios")
    _table(out, ["step", "elapsed s", "held-out dynamics loss", "held-out pose error"],
           [[int(r["step"]), r["elapsed_s"], r["heldout_dynamics_loss"], r["heldout_dynamics_pose_error"]]
            for r in hist[:: max(1, len(hist) // 8)] + hist[-1:]])
    _table(out, ["step", "elapsed s", "held-out curiosity loss"],
           [[int(r["step"]), r["elapsed_s"], r["heldout_curiosity_loss"]]
            for r in cur[:: max(1, len(cur) // 4)] + cur[-1:]])
    tail = [r["heldout_dynamics_loss"] for r in hist[-max(2, len(hist) // 5):]]
    change = (tail[0] - tail[-1]) / tail[0]
    secs = result.summary["train_seconds"]
    limit = 900 if make_env(env_name).action_space.horizon > 1 else 300
    out(f"wall {secs:.0f} s < {limit} s: {_check(secs < limit)}; held-out dynamics loss over the last 20% of steps "
        f"changed {100 * change:.1f}% (flat: < 5%) {_check(abs(change) < 0.05)}")


def run(*, sections: Sequence[str] | None, episodes: int, envs: Sequence[str], data: str | None, out: Printer,
        plot: str | None = "bench-dimension.png") -> None:
    """Run the chosen sections for every scene in ``envs``."""
    chosen = list(sections or DEFAULT_SECTIONS)
    torch.set_num_threads(default_threads())
    if "dimension" in chosen:
        from mpcu.bench.dimension import bench_dimension

        bench_dimension(envs, episodes, out, plot_path=plot)
    if "ray" in chosen:
        from mpcu.bench.ray import bench_ray

        bench_ray(out)
    for env_name in envs:
        if "mpc" in chosen:
            from mpcu.bench.mpc import bench_mpc

            bench_mpc(env_name, min(episodes, 100), out)  # 12 re-plans an episode: 100 goals take ~10 min
        if "privileged" in chosen:
            from mpcu.bench.privileged import bench_privileged

            bench_privileged(env_name, episodes, out)
        force_scene = make_env(env_name).view.initial_action == "force"
        if "planners" in chosen:
            bench_planners(env_name, episodes, out)
        if "calibration" in chosen:
            bench_calibration(env_name, 2000, out)
        if "scenes" in chosen:
            bench_scenes(env_name, 2000, out)
        if "budget" in chosen:
            bench_budget(env_name, min(episodes, 300), out)
        if "trap" in chosen and force_scene:
            bench_trap(env_name, episodes, out)
        if "generate" in chosen:
            bench_generate(env_name, 50_000, out)
        if "train" in chosen:
            bench_train(env_name, data, out)


__all__ = ["run"]
