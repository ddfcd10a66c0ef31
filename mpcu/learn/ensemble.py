"""A dynamics-model ensemble run as one network: ``E`` members trained and rolled out together (torch only).

The disagreement strategies (:mod:`mpcu.explore.strategies`) roll ``E`` dynamics models out over the same
candidates and train ``E - 1`` of them on the same data. :class:`StackedMLP` holds the members' weights as
``[E, in, out]`` tensors and runs every layer of every member as one ``torch.baddbmm``: one call a step instead
of ``E``, which saves the per-model Python, dispatch and optimiser overhead but not the arithmetic, and at the
explore loop's sizes the arithmetic dominates (one core, tower2d, width 128, batch 256: a training step of 4
stacked members took 7.5-9 ms, against 2.5 ms for one model and ~10 ms for the four one after the other). It
computes what its :class:`mpcu.learn.models.DynamicsModel` members compute (to float rounding). Another
architecture (the transformer) runs member by member (:class:`MemberLoop`) behind the same face, so every kind
trains and plans the same way, only slower. :class:`MeanDynamics` (:func:`mean_of`) is the other use of several
models: trained runs scored as one, each step the mean of their predictions (``mpcu error --run A --run B``).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator, Sequence

import torch
from torch import nn

from mpcu.checks import NonFiniteError
from mpcu.learn.model_config import ModelConfig
from mpcu.learn.models import Dynamics, DynamicsModel, TrainedModels, relative_inputs
from mpcu.learn.targets import Transitions
from mpcu.learn.train import lr_at


class Ensemble:
    """``E`` dynamics models behind one face: states ``[E, B, N, 15]`` (or ``[B, N, 15]``, shared) in,
    ``[E, B, ...]`` out, member ``e`` predicting slice ``e``."""

    config: ModelConfig
    """The members' config (member 0's, for a :class:`MemberLoop`)."""

    def __len__(self) -> int:
        raise NotImplementedError

    def __call__(self, model_state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Normalised predicted changes ``[E, B, N * 15]`` for states and actions ``[E, B, A]`` (or ``[B, A]``)."""
        raise NotImplementedError

    def normalised_delta(self, model_state: torch.Tensor, next_state: torch.Tensor) -> torch.Tensor:
        """Each member's :meth:`mpcu.learn.models.Dynamics.normalised_delta`, ``[E, B, N * 15]``."""
        raise NotImplementedError

    def integrate(self, model_state: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        """Each member's next state ``[E, B, N, 15]`` from its normalised change ``delta [E, B, N * 15]``."""
        raise NotImplementedError

    def parameters(self) -> Iterator[nn.Parameter]:
        raise NotImplementedError

    def members(self) -> tuple[Dynamics, ...]:
        """The members as :class:`mpcu.learn.models.Dynamics` models, holding the ensemble's current weights."""
        raise NotImplementedError

    def rollout(self, model_state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Every member's open-loop prediction ``[E, B, T + 1, N, 15]`` (t = 0 first) from one state
        ``[B, N, 15]`` under actions ``[B, T, A]`` (:meth:`mpcu.learn.models.Dynamics.rollout`, batched)."""
        state = model_state.expand(len(self), *model_state.shape)
        out = [state]
        for t in range(actions.shape[1]):
            out.append(self.integrate(out[-1], self(out[-1], actions[:, t])))
        return torch.stack(out, dim=2)


class MemberLoop(Ensemble):
    """Any :class:`mpcu.learn.models.Dynamics` models, run one after the other (``trainable``: copies of them
    in training mode, the caller's untouched)."""

    def __init__(self, members: Sequence[Dynamics], *, trainable: bool = False) -> None:
        if not members:
            raise ValueError("an ensemble needs at least one member")
        if trainable:
            copies = []
            for m in members:
                c = copy.deepcopy(m)
                for p in c.parameters():
                    p.requires_grad_(True)
                copies.append(c.train())
            members = copies
        self._members = tuple(members)
        self.config = self._members[0].config

    def __len__(self) -> int:
        return len(self._members)

    def _each(self, x: torch.Tensor, state_dims: int) -> list[torch.Tensor]:
        e = len(self._members)
        return list(x) if x.dim() == state_dims + 1 else [x] * e

    def __call__(self, model_state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.stack([m(s, a) for m, s, a in zip(self._members, self._each(model_state, 3),
                                                       self._each(action, 2), strict=True)])

    def normalised_delta(self, model_state: torch.Tensor, next_state: torch.Tensor) -> torch.Tensor:
        return torch.stack([m.normalised_delta(s, n) for m, s, n in zip(self._members, self._each(model_state, 3),
                                                                        self._each(next_state, 3), strict=True)])

    def integrate(self, model_state: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        return torch.stack([m.integrate(s, d) for m, s, d in zip(self._members, self._each(model_state, 3),
                                                                 self._each(delta, 2), strict=True)])

    def parameters(self) -> Iterator[nn.Parameter]:
        for m in self._members:
            yield from m.parameters()

    def members(self) -> tuple[Dynamics, ...]:
        return self._members


class StackedMLP(Ensemble):
    """``E`` :class:`mpcu.learn.models.DynamicsModel` members as one network: layer ``l``'s weights ``[E, in, out]``
    and biases ``[E, 1, out]``, every member's normalisers ``[E, 1, D]``; one ``baddbmm`` a layer.

    Built from members (their weights copied, theirs untouched); ``trainable`` makes the stacked weights
    leaves that take gradients. :meth:`members` writes them back into copies of the members' modules.
    """

    def __init__(self, members: Sequence[DynamicsModel], *, trainable: bool = False) -> None:
        if not members:
            raise ValueError("an ensemble needs at least one member")
        self._template = tuple(members)
        config = members[0].config
        if any(m.config != config for m in members):
            raise ValueError("stacked members must share one config")
        self.config = config
        linears = [[layer for layer in m.net if isinstance(layer, nn.Linear)] for m in members]
        with torch.no_grad():
            self.weights = [nn.Parameter(torch.stack([ls[i].weight.T for ls in linears]).contiguous(),
                                         requires_grad=trainable) for i in range(len(linears[0]))]
            self.biases = [nn.Parameter(torch.stack([ls[i].bias[None] for ls in linears]).contiguous(),
                                        requires_grad=trainable) for i in range(len(linears[0]))]
            self.in_mean = torch.stack([m.inputs.mean[None] for m in members])
            self.in_std = torch.stack([m.inputs.std[None] for m in members])
            self.d_mean = torch.stack([m.deltas.mean[None] for m in members])
            self.d_std = torch.stack([m.deltas.std[None] for m in members])
        self.action_scale = members[0].action_scale.clone()

    def __len__(self) -> int:
        return len(self._template)

    def __call__(self, model_state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        e = len(self)
        x = (relative_inputs(model_state, self.config.translation_dims) - self.in_mean) / self.in_std
        a = (action / self.action_scale).expand(e, *action.shape[-2:])
        h = torch.cat([x.expand(e, *x.shape[-2:]), a], dim=-1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = nn.functional.silu(h)
        return h

    def normalised_delta(self, model_state: torch.Tensor, next_state: torch.Tensor) -> torch.Tensor:
        return ((next_state - model_state).flatten(start_dim=-2) - self.d_mean) / self.d_std

    def integrate(self, model_state: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        change = delta * self.d_std + self.d_mean
        return model_state + change.reshape(*change.shape[:-1], *model_state.shape[-2:])

    def parameters(self) -> Iterator[nn.Parameter]:
        yield from self.weights
        yield from self.biases

    def members(self) -> tuple[Dynamics, ...]:
        out: list[Dynamics] = []
        for e, template in enumerate(self._template):
            member = DynamicsModel(template.config)
            member.load_state_dict(template.state_dict())
            with torch.no_grad():
                linears = [layer for layer in member.net if isinstance(layer, nn.Linear)]
                for layer, w, b in zip(linears, self.weights, self.biases, strict=True):
                    layer.weight.copy_(w[e].T)
                    layer.bias.copy_(b[e, 0])
            out.append(member.eval())
        return tuple(out)


class MeanDynamics(Dynamics):
    """Several trained dynamics models as one: its next state is the mean of theirs (rotation features too, so a
    mean of nearby rotations sits between them), each step from its own last state in a rollout. Scored only
    (``mpcu error --run A --run B``): it has no weights of its own and trains nothing. The members are of one
    kind; :attr:`config` is the first one's."""

    def __init__(self, members: Sequence[Dynamics]) -> None:
        super().__init__()
        if not members:
            raise ValueError("an ensemble needs at least one member")
        self.members = nn.ModuleList(members)
        self.kind = members[0].kind  # type: ignore[misc]
        self.config = members[0].config

    def step(self, model_state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.stack([m.step(model_state, action) for m in self._each()]).mean(0)

    def bind_rows(self, categories: tuple[int, ...], length_scales: tuple[float, ...]) -> MeanDynamics:
        return MeanDynamics([m.bind_rows(categories, length_scales) for m in self._each()])

    def _each(self) -> tuple[Dynamics, ...]:
        return tuple(m for m in self.members if isinstance(m, Dynamics))


def mean_of(runs: Sequence[TrainedModels]) -> TrainedModels:
    """Trained runs of one scene and model kind as one (:class:`MeanDynamics`; the first run's curiosity model and
    provenance, with the members counted in ``meta["ensemble"]``); one run is itself.

    Raises:
        ValueError: no runs, or runs of different scenes or model kinds.
    """
    if not runs:
        raise ValueError("give at least one run")
    if len(runs) == 1:
        return runs[0]
    scenes, kinds = sorted({r.env for r in runs}), sorted({r.dynamics.kind for r in runs})
    if len(scenes) > 1:
        raise ValueError(f"the runs were trained on different scenes: {', '.join(scenes)}")
    if len(kinds) > 1:
        raise ValueError(f"the runs are of different model kinds: {', '.join(kinds)}")
    first = runs[0]
    return TrainedModels(dynamics=MeanDynamics([r.dynamics for r in runs]), curiosity=first.curiosity, env=first.env,
                         meta={**first.meta, "ensemble": len(runs)})


def stack(members: Sequence[Dynamics], *, trainable: bool = False) -> Ensemble:
    """``members`` as one :class:`Ensemble`: a :class:`StackedMLP` when all are MLPs, else a :class:`MemberLoop`."""
    mlps = [m for m in members if isinstance(m, DynamicsModel)]
    if len(mlps) == len(members):
        return StackedMLP(mlps, trainable=trainable)
    return MemberLoop(members, trainable=trainable)


def train_ensemble(members: Sequence[Dynamics], data: Transitions, *, generators: Sequence[torch.Generator],
                   steps: int, batch_size: int, lr: float) -> tuple[Dynamics, ...]:
    """Train initialised, normalised ``members`` on ``data``'s transitions at once; trained copies, in order.

    Each member does exactly what :func:`mpcu.learn.train.train`'s dynamics phase does with one model: ``steps``
    Adam steps on the normalised one-step MSE of its own batches of ``batch_size`` transitions (drawn from its
    entry of ``generators``), the same warm-up and cosine decay from ``lr``. Adam acts per
    weight and the loss is the sum of the members' own means, so training them stacked (:func:`stack`) is
    training each alone, in one batched call per step.

    Raises:
        NonFiniteError: a member's loss diverged.
    """
    if len(generators) != len(members):
        raise ValueError(f"one generator per member: got {len(generators)} for {len(members)}")
    ensemble = stack(members, trainable=True)
    opt = torch.optim.Adam(ensemble.parameters(), lr=lr)
    n = len(data.state)
    for step in range(steps):
        for group in opt.param_groups:
            group["lr"] = lr_at(step, steps, lr)
        idx = torch.stack([torch.randint(n, (batch_size,), generator=g) for g in generators])  # [E, B]
        state, action, after = data.state[idx], data.action[idx], data.next_state[idx]
        per_member = ((ensemble(state, action) - ensemble.normalised_delta(state, after)) ** 2).mean((1, 2))
        loss = per_member.sum()
        if not math.isfinite(float(loss.detach())):
            raise NonFiniteError(f"an ensemble member's dynamics loss became {float(loss.detach())} at step "
                                 f"{step + 1}: training diverged (lr {lr:g}; try a smaller one)")
        opt.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
    out = ensemble.members()
    for m in out:
        m.eval()
    return out
