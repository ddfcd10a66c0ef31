"""Self-supervised training of the dynamics model, then of the curiosity model on its losses.

Paper, section 4: a dynamics model learns one control step of the objects' motion from
50,000 scenarios; a curiosity model learns to predict that model's loss (L2 pose error).
Here the curiosity model is fitted to the *trained* dynamics model's errors on scenarios it
never trained on (a share of the data kept from it), so what MPCu ascends is where the shipped
dynamics model is wrong on new data, not where it failed to fit its own training set. The
curiosity target is per action step (the mean one-step error over the control steps the step
covers, see :class:`mpcu.learn.models.CuriosityModel`); its calibration is reported on held-out data.

The dynamics model is the architecture ``TrainConfig.model`` names (:func:`mpcu.learn.models.make_dynamics`);
it learns single control steps, or ``rollout_steps``-step open-loop rollouts (:func:`rollout_loss`). A run
may start from trained models (``train(..., init=...)``: their weights and normalisers) instead of from scratch.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import torch

from mpcu.checks import LR_LIMIT, NonFiniteError, check_seed
from mpcu.envs import check_env_name, make_env
from mpcu.envs.base import Env
from mpcu.learn.models import (
    ATTENTIONS,
    MODEL_KINDS,
    CuriosityModel,
    Dynamics,
    ModelConfig,
    TrainedModels,
    make_dynamics,
    pose_error,
    relative_inputs,
    row_scales,
    to_model_state,
)
from mpcu.learn.targets import (
    HeldoutPairs,
    Transitions,
    calibration,
    heldout_pairs,
    planning_inputs,
    transitions,
    window_errors,
)
from mpcu.progress import Progress, ProgressFn, StopFn, never_stop
from mpcu.storage import Dataset


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """What ``mpcu train`` does; the defaults are the shipped ``default`` preset."""

    steps: int = 12000
    """Optimiser steps of the dynamics model."""
    curiosity_steps: int = 6000
    """Optimiser steps of the curiosity model."""
    batch_size: int = 1024
    """Transitions (dynamics) or scenarios (curiosity) per step."""
    lr: float = 2e-3
    """Peak learning rate of Adam; cosine decay to 5% of it."""
    holdout: float = 0.1
    """Fraction of scenarios held out from both models, for evaluation and calibration."""
    curiosity_fraction: float = 0.2
    """Fraction of scenarios kept from the dynamics model, on whose errors the curiosity model trains."""
    seed: int = 0
    """Seed of the split, initialisation and batches."""
    hidden: int = 256
    """Hidden width of the dynamics model (the transformer's token width: 64-128 is plenty)."""
    layers: int = 3
    """Hidden layers of the dynamics model (the transformer's attention blocks: 2-3)."""
    eval_every: int = 500
    """Steps between held-out evaluations."""
    model: str = "mlp"
    """The dynamics architecture: ``mlp`` (flattened state, a fixed ``N``) or ``transformer`` (tokens, any ``N``)."""
    rollout_steps: int = 1
    """Control steps of each training window: 1 learns single steps; ``k > 1`` learns ``k``-step open-loop
    rollouts from true states (each step's target: the change back to the true state; ``batch_size // k``
    windows per step, so each step still sees ``batch_size`` transitions)."""
    attention: str = "softmax"
    """The transformer's attention over the other objects, ``softmax`` or ``sigmoid``
    (:attr:`mpcu.learn.models.ModelConfig.attention`); the MLP has none."""
    neighbour_radius: float = 0.0
    """The transformer's interaction radius in sizes of the scene's largest body (1.9: a stacked box's neighbours
    are the boxes on and under it, not the ones beyond), at one control step's lookahead
    (:attr:`mpcu.learn.models.ModelConfig.neighbour_radius`); 0: every pair interacts. The MLP has none."""
    input_noise: float = 0.0
    """Noise injection (as GNS, Sanchez-Gonzalez et al. 2020): each training input state gets Gaussian noise of
    this many times each feature's per-step change (its std over the training transitions; features that never
    change get none), and the target is the change from the noisy state to the true next one, so the model
    learns to pull a drifting rollout back instead of compounding its own errors. 0: clean inputs."""

    def __post_init__(self) -> None:
        for name in ("steps", "curiosity_steps", "batch_size", "hidden", "layers", "eval_every", "rollout_steps"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.model not in MODEL_KINDS:
            raise ValueError(f"model must be one of {', '.join(MODEL_KINDS)}, got {self.model!r}")
        if self.attention not in ATTENTIONS:
            raise ValueError(f"attention must be one of {', '.join(ATTENTIONS)}, got {self.attention!r}")
        if not (math.isfinite(self.neighbour_radius) and self.neighbour_radius >= 0):
            raise ValueError(f"neighbour_radius must be >= 0 (body sizes), got {self.neighbour_radius}")
        if self.model == "transformer" and self.hidden % 4:
            raise ValueError(f"hidden must be a multiple of 4 for the transformer (its heads), got {self.hidden}")
        if not (0.0 < self.holdout < 1.0):
            raise ValueError(f"holdout must be in (0, 1), got {self.holdout}")
        if not (0.0 < self.curiosity_fraction < 1.0 - self.holdout):
            raise ValueError(f"curiosity_fraction must be in (0, 1 - holdout), got {self.curiosity_fraction}")
        if not (math.isfinite(self.lr) and 0 < self.lr <= LR_LIMIT):
            raise ValueError(f"lr must be in (0, {LR_LIMIT:g}], got {self.lr}")
        if not (math.isfinite(self.input_noise) and 0.0 <= self.input_noise <= 10.0):
            raise ValueError(f"input_noise must be in [0, 10], got {self.input_noise}")
        check_seed(self.seed)


PRESET_OVERRIDES: dict[str, dict[str, Any]] = {}
"""Per-scene changes to :class:`TrainConfig` for ``mpcu train --preset default`` (the shipped models)."""


def default_preset(env: str) -> TrainConfig:
    """The config the shipped model of scene ``env`` was trained with."""
    return dataclasses.replace(TrainConfig(), **PRESET_OVERRIDES.get(env, {}))


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainJobConfig(TrainConfig):
    """A training request as the lab takes it: where the data comes from, plus :class:`TrainConfig`."""

    env: str = "tower2d"
    """Registered scene name."""
    n: int = 5000
    """Scenarios to generate first (seed ``seed``) when ``data`` is not given."""
    data: str | None = None
    """A dataset to train on instead (in the lab: the id of a succeeded generate job)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_env_name(self.env)
        if self.n <= 0:
            raise ValueError(f"n must be positive, got {self.n}")

    def train_config(self) -> TrainConfig:
        """The :class:`TrainConfig` part."""
        return TrainConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(TrainConfig)})


PHASES = ("dynamics", "curiosity")
"""The phases :func:`train` reports through ``on_progress``, in order; each counts its own optimiser ``"steps"``."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainResult:
    """Trained models plus the loss histories (one row per evaluation)."""

    models: TrainedModels
    history: list[dict[str, float]]
    summary: dict[str, float]
    heldout: HeldoutPairs | None = None
    """The held-out calibration's pairs (``summary``'s ``heldout_curiosity_spearman`` and ``_bias`` are theirs)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainState:
    """Everything needed to continue a dynamics-phase training run where it stopped.

    Emitted at every held-out evaluation through ``on_checkpoint``; passed back as ``resume``.
    The curiosity phase is short (seconds) and reruns from its start on resume.
    """

    step: int
    """Dynamics optimiser steps done."""
    dynamics: dict[str, Any]
    """The dynamics model's ``state_dict()``."""
    optimizer: dict[str, Any]
    """The dynamics optimiser's ``state_dict()``."""
    rng: torch.Tensor
    """The batch generator's state."""
    history: list[dict[str, float]]
    """Rows reported so far."""


CheckpointFn = Callable[[TrainState], None]


HEIGHT_CAP_SIZES = 1.5
"""The transformer's height cap (:attr:`ModelConfig.height_cap`) in sizes of the scene's largest body: the floor
(``z = 0`` in every scene) touches a body, or is reached in one control step, only below about that."""


def model_config_for(env: Env, *, hidden: int, layers: int, kind: str = "mlp",
                     attention: str = "softmax", neighbour_radius: float = 0.0) -> ModelConfig:
    """The models' sizes and units for a scene (its rows, action scale, translation invariance); the
    transformer's ``neighbour_radius`` in sizes of its largest body (:attr:`TrainConfig.neighbour_radius`)."""
    transformer = kind == "transformer"
    bodies = [r.size for r in env.rows if r.kind == "body"]
    radius = neighbour_radius * max(bodies) if transformer and bodies else 0.0
    return ModelConfig(
        kind=kind, n_objects=env.n_objects, action_dim=env.action_space.dim, translation_dims=env.translation_dims,
        action_scale=tuple(float(v) for v in env.action_space.scale), length_scales=tuple(r.size for r in env.rows),
        hidden=hidden, layers=layers, categories=env.categories if transformer else (),
        height_cap=HEIGHT_CAP_SIZES * max(bodies) if transformer and bodies else 0.0,
        attention=attention if transformer else "softmax",
        neighbour_radius=radius, lookahead=env.control_dt if radius else 0.0,
    )


@dataclasses.dataclass(frozen=True)
class _Windows:
    """Every run of ``k`` consecutive control steps in scenarios ``[S, T + 1, N, 15]`` (actions ``[S, T, A]``)."""

    states: torch.Tensor
    actions: torch.Tensor
    k: int

    def sample(self, n: int, *, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """``n`` random windows: true states ``[n, k + 1, N, 15]`` and actions ``[n, k, A]``."""
        s, t = self.actions.shape[:2]
        starts = t - self.k + 1
        flat = torch.randint(s * starts, (n,), generator=generator)
        scenario, first = flat // starts, flat % starts
        steps = first[:, None] + torch.arange(self.k + 1)
        return (self.states[scenario[:, None], steps], self.actions[scenario[:, None], steps[:, :-1]])


def _change_scale(tr: Transitions) -> torch.Tensor:
    """``[N, 15]`` each feature's std of its one-step change over ``tr``; 0 where it never changes."""
    std = (tr.next_state - tr.state).double().std(0).float()
    return torch.where(std > 1e-6, std, torch.zeros_like(std))


def rollout_loss(dynamics: Dynamics, true: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Mean normalised squared error of an open-loop rollout from ``true[:, 0]`` under ``actions [B, k, A]``.

    At each step the target is the change that takes the model's own state back to the true one
    (``true [B, k + 1, N, 15]``), so the first step's term is the one-step loss and later ones teach it to
    correct its own drift; the gradient flows through the whole rollout.
    """
    state, total = true[:, 0], true.new_zeros(())
    for j in range(actions.shape[1]):
        out = dynamics(state, actions[:, j])
        total = total + ((out - dynamics.normalised_delta(state, true[:, j + 1])) ** 2).mean()
        state = dynamics.integrate(state, out)
    return total / actions.shape[1]


def _check_init(init: TrainedModels, env: Env, config: ModelConfig) -> None:
    """Raise ``ValueError`` unless ``init``'s models are the ones this run would make for ``env``."""
    if init.env != env.name:
        raise ValueError(f"init was trained on {init.env}, not on this data's {env.name}")
    for name, net in (("dynamics", init.dynamics.config), ("curiosity", init.curiosity.config)):
        differ = [f.name for f in dataclasses.fields(config) if getattr(net, f.name) != getattr(config, f.name)]
        if differ:
            raise ValueError(f"init's {name} model differs from this config's in {', '.join(differ)}")


_Net = TypeVar("_Net", bound=torch.nn.Module)


def _trainable_copy(net: _Net) -> _Net:
    """A copy of ``net`` to train (the caller's stays as it was, frozen or not)."""
    out = copy.deepcopy(net)
    for p in out.parameters():
        p.requires_grad_(True)
    return out.train()


def _check_loss(loss: torch.Tensor, phase: str, step: int, config: TrainConfig) -> None:
    """Stop a diverged run at once: a NaN loss would otherwise train to the end and "succeed"."""
    value = float(loss.detach())
    if not math.isfinite(value):
        raise NonFiniteError(f"the {phase} loss became {value} at step {step + 1}: training diverged "
                             f"(lr {config.lr:g}; try a smaller one)")


REPORT_POINTS = 200
"""About how many training-loss reports each phase sends through ``on_progress`` (besides its evaluations)."""


def report_every(steps: int) -> int:
    """Optimiser steps between two training-loss reports of a phase of ``steps`` steps (:data:`REPORT_POINTS`
    reports, or one per step in a shorter phase): a float of a loss already computed, so they cost nothing."""
    return max(1, steps // REPORT_POINTS)


def _lr_at(step: int, total: int, peak: float) -> float:
    warm = min(1.0, (step + 1) / 200)
    return peak * warm * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * step / total)))


def train(
    data: Dataset,
    config: TrainConfig,
    *,
    on_progress: ProgressFn | None = None,
    should_stop: StopFn = never_stop,
    on_checkpoint: CheckpointFn | None = None,
    resume: TrainState | None = None,
    init: TrainedModels | None = None,
    split: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
) -> TrainResult:
    """Train both models on a generated dataset.

    ``on_checkpoint`` receives a :class:`TrainState` at every dynamics evaluation; passing the
    last one back as ``resume`` (same data and config) continues from that step.

    ``init`` warm-starts both models from its weights and keeps its normalisers (refitting them would
    change what the weights mean); the rest runs as usual, ``config.steps`` and ``config.curiosity_steps``
    steps. It must be of the data's scene and of the architecture ``config`` makes.

    ``split`` fixes which scenarios are held out, train the curiosity model and train the dynamics
    model (three index tensors) instead of ``config.holdout``/``curiosity_fraction`` of a seeded
    shuffle: a warm-started loop (:mod:`mpcu.explore`) keeps every scenario in the split it joined.

    Raises:
        ValueError: the data does not match the scene, or ``init`` does not match the data or ``config``.

    Returns:
        :class:`TrainResult`; metrics also leave through ``on_progress`` as they are measured.

    Progress metrics (their names are stable: the lab plots and stores them). Every :func:`report_every` optimiser
    steps of a phase, a training report: ``dynamics_loss`` (the batch's loss) and ``lr``, then ``curiosity_loss``
    and ``lr``; at every ``eval_every`` steps and a phase's last step, an evaluation report instead, which adds the
    held-out figures: ``dynamics_pose_error``, ``heldout_dynamics_loss``, ``heldout_dynamics_pose_error``, then
    ``curiosity_val_loss``, ``heldout_curiosity_loss``. ``history`` keeps the evaluation reports only.
    """
    env = make_env(str(data.meta["env"]))
    space = env.action_space
    if data.meta.get("action_space") != space.describe():
        raise ValueError(f"dataset's action space {data.meta.get('action_space')} is not scene {env.name}'s "
                         f"{space.describe()}: regenerate it")
    gen = torch.Generator().manual_seed(config.seed)
    torch.manual_seed(config.seed)  # layer initialisation; the one global seed, at the edge
    model_cfg = model_config_for(env, hidden=config.hidden, layers=config.layers, kind=config.model,
                                 attention=config.attention, neighbour_radius=config.neighbour_radius)
    if init is not None:
        _check_init(init, env, model_cfg)
    if config.rollout_steps > space.steps:
        raise ValueError(f"rollout_steps must be at most the scenarios' {space.steps} control steps, "
                         f"got {config.rollout_steps}")
    scales = row_scales(model_cfg)
    states = to_model_state(torch.from_numpy(np.asarray(data.states, dtype=np.float32)))
    action = torch.from_numpy(np.asarray(data.action, dtype=np.float32))
    per_step = space.per_step(action)
    perm = torch.randperm(len(data), generator=gen)
    n_hold = max(1, round(config.holdout * len(data)))
    n_cur = max(1, round(config.curiosity_fraction * len(data)))
    hold_idx, cur_idx, train_idx = perm[:n_hold], perm[n_hold : n_hold + n_cur], perm[n_hold + n_cur :]
    if split is not None:
        hold_idx, cur_idx, train_idx = split
        if min(len(hold_idx), len(cur_idx)) == 0:
            raise ValueError("split needs at least one held-out and one curiosity scenario")
    if len(train_idx) == 0:
        raise ValueError("dataset too small: no scenarios left for training after the holdout")
    tr = transitions(states[train_idx], per_step[train_idx])
    ho = transitions(states[hold_idx], per_step[hold_idx])
    if init is None:
        dyn = make_dynamics(model_cfg)
        dyn.fit_normalisers(tr.state, tr.next_state)
    else:
        dyn = _trainable_copy(init.dynamics)
    windows = _Windows(states[train_idx], per_step[train_idx], config.rollout_steps)
    noise_scale = config.input_noise * _change_scale(tr)
    history: list[dict[str, float]] = []
    t0 = time.perf_counter()

    def report(step: int, phase: str, metrics: dict[str, float]) -> None:
        row = {"step": float(step), "elapsed_s": time.perf_counter() - t0, **metrics}
        history.append(row)
        if on_progress is not None:
            # History keeps one axis over both phases; progress counts each phase's own optimiser steps.
            done, of = (step, config.steps) if phase == "dynamics" else (step - config.steps, config.curiosity_steps)
            on_progress(Progress(step=done, total=of, metrics=metrics, phase=phase, unit="steps"))

    def report_training(done: int, phase: str, metrics: dict[str, float]) -> None:
        """A training-loss report between evaluations (``done``: the phase's own step; not kept in ``history``)."""
        if on_progress is not None:
            of = config.steps if phase == "dynamics" else config.curiosity_steps
            on_progress(Progress(step=done, total=of, metrics=metrics, phase=phase, unit="steps"))

    def dyn_loss(batch: Transitions) -> torch.Tensor:
        target = dyn.normalised_delta(batch.state, batch.next_state)
        mse: torch.Tensor = ((dyn(batch.state, batch.action) - target) ** 2).mean()
        return mse

    def dyn_pose(batch: Transitions) -> float:
        pred = dyn.step(batch.state, batch.action)
        return float(pose_error(pred, batch.next_state, length_scale=scales).mean())

    eval_n = min(len(ho.state), 50_000)
    ho_eval = Transitions(ho.state[:eval_n], ho.action[:eval_n], ho.next_state[:eval_n])
    opt = torch.optim.Adam(dyn.parameters(), lr=config.lr)
    first = 0
    if resume is not None:
        if not (0 <= resume.step <= config.steps):
            raise ValueError(f"resume step {resume.step} is outside this run's {config.steps} steps")
        dyn.load_state_dict(resume.dynamics)
        opt.load_state_dict(resume.optimizer)
        gen.set_state(resume.rng)
        history.extend(resume.history)
        first = resume.step
    for step in range(first, config.steps):
        if should_stop():
            raise InterruptedError("training stopped")
        for group in opt.param_groups:
            group["lr"] = _lr_at(step, config.steps, config.lr)
        if config.rollout_steps == 1:
            idx = torch.randint(len(tr.state), (config.batch_size,), generator=gen)
            batch = Transitions(tr.state[idx], tr.action[idx], tr.next_state[idx])
            if config.input_noise > 0:
                noisy = batch.state + torch.randn(batch.state.shape, generator=gen) * noise_scale
                loss = dyn_loss(Transitions(noisy, batch.action, batch.next_state))
            else:
                loss = dyn_loss(batch)
        else:
            true, acts = windows.sample(max(1, config.batch_size // config.rollout_steps), generator=gen)
            loss = rollout_loss(dyn, true, acts)
            batch = Transitions(true[:, 0], acts[:, 0], true[:, 1])
        _check_loss(loss, "dynamics", step, config)
        opt.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
        if (step + 1) % config.eval_every == 0 or step + 1 == config.steps:
            with torch.no_grad():
                metrics = {
                    "dynamics_loss": float(loss.detach()), "dynamics_pose_error": dyn_pose(batch),
                    "heldout_dynamics_loss": float(dyn_loss(ho_eval)), "heldout_dynamics_pose_error": dyn_pose(ho_eval),
                }
            report(step + 1, "dynamics", {
                **metrics,
                "lr": opt.param_groups[0]["lr"],
            })
            if on_checkpoint is not None:
                on_checkpoint(TrainState(step=step + 1, dynamics=dyn.state_dict(), optimizer=opt.state_dict(),
                                         rng=gen.get_state(), history=list(history)))
        elif (step + 1) % report_every(config.steps) == 0:
            report_training(step + 1, "dynamics", {"dynamics_loss": float(loss.detach()),
                                                   "lr": opt.param_groups[0]["lr"]})

    # Curiosity: regress log(mean one-step pose error per action step) of the trained dynamics model,
    # on scenarios it never saw; inputs are the states planning will give it (see planning_inputs).
    dyn.eval()
    log_err = torch.log(window_errors(dyn, space, states, action))  # [S, H]
    if not bool(torch.isfinite(log_err).all()):
        raise NonFiniteError("the trained dynamics model's errors are not finite: it cannot train a curiosity model")
    s_k = planning_inputs(dyn, space, states, per_step)  # [S, H, N, 15]
    if init is None:
        cur = CuriosityModel(model_cfg)
        cur.inputs.fit(relative_inputs(s_k[cur_idx].flatten(0, 1), model_cfg.translation_dims))
        cur.target.fit(log_err[cur_idx].reshape(-1, 1))
    else:
        cur = _trainable_copy(init.curiosity)
    y = cur.target(log_err.reshape(-1, 1)).reshape(log_err.shape)
    h = space.horizon
    # A tenth of the curiosity set (by scenario) picks the step to keep: with 20 action steps of a
    # 100-number torque sequence the regression overfits long before its last step (arm3d's held-out
    # loss rose from 0.58 at step 500 to 0.71 at 6000), and an overfit curiosity model is what
    # gradient ascent exploits.
    n_val = max(1, len(cur_idx) // 10)

    def pairs(scenarios: torch.Tensor) -> torch.Tensor:
        return (scenarios[:, None] * h + torch.arange(h)).flatten()  # (scenario, step) pairs, flat

    cur_samples, val_samples, hold_samples = pairs(cur_idx[n_val:]), pairs(cur_idx[:n_val]), pairs(hold_idx)
    flat_s, flat_a, flat_y = s_k.flatten(0, 1), action.flatten(0, 1), y.flatten()

    def cur_loss(samples: torch.Tensor) -> float:
        with torch.no_grad():
            ev = samples[:50_000]
            return float(((cur(flat_s[ev], flat_a[ev]) - flat_y[ev]) ** 2).mean())

    best_val, best_step, best_state = math.inf, 0, copy.deepcopy(cur.state_dict())
    opt_c = torch.optim.Adam(cur.parameters(), lr=config.lr)
    for step in range(config.curiosity_steps):
        if should_stop():
            raise InterruptedError("training stopped")
        idx = cur_samples[torch.randint(len(cur_samples), (config.batch_size,), generator=gen)]
        for group in opt_c.param_groups:
            group["lr"] = _lr_at(step, config.curiosity_steps, config.lr)
        loss = ((cur(flat_s[idx], flat_a[idx]) - flat_y[idx]) ** 2).mean()
        _check_loss(loss, "curiosity", step, config)
        opt_c.zero_grad(set_to_none=True)
        loss.backward()
        opt_c.step()
        if (step + 1) % config.eval_every == 0 or step + 1 == config.curiosity_steps:
            val = cur_loss(val_samples)
            if val < best_val:
                best_val, best_step, best_state = val, step + 1, copy.deepcopy(cur.state_dict())
            report(config.steps + step + 1, "curiosity", {
                "curiosity_loss": float(loss.detach()), "curiosity_val_loss": val,
                "heldout_curiosity_loss": cur_loss(hold_samples), "lr": opt_c.param_groups[0]["lr"],
            })
        elif (step + 1) % report_every(config.curiosity_steps) == 0:
            report_training(step + 1, "curiosity", {"curiosity_loss": float(loss.detach()),
                                                    "lr": opt_c.param_groups[0]["lr"]})
    cur.load_state_dict(best_state)
    cur.eval()
    models = TrainedModels(dynamics=dyn, curiosity=cur, env=env.name, meta={})
    heldout = heldout_pairs(models, env, states[hold_idx[:5000]], action[hold_idx[:5000]],
                            np.asarray(data.states)[hold_idx[:5000].numpy()])
    calib = calibration(heldout.predicted, heldout.actual, heldout.hit)
    last_dyn = next(r for r in reversed(history) if "heldout_dynamics_loss" in r)
    summary = {
        "train_seconds": time.perf_counter() - t0,
        "heldout_dynamics_loss": last_dyn["heldout_dynamics_loss"],
        "heldout_dynamics_pose_error": last_dyn["heldout_dynamics_pose_error"],
        "heldout_curiosity_loss": cur_loss(hold_samples),
        "curiosity_best_step": float(best_step),
        "train_scenarios": float(len(train_idx)),
        "curiosity_scenarios": float(len(cur_idx)),
        "heldout_scenarios": float(len(hold_idx)),
        **{f"heldout_{k}": v for k, v in calib.items()},
    }
    meta: dict[str, Any] = {"env": env.name, "dataset": dict(data.meta), "train": dataclasses.asdict(config)}
    return TrainResult(models=dataclasses.replace(models, meta=meta), history=history, summary=summary,
                       heldout=heldout)
