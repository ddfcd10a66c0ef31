"""The paper's object-centric dynamics model (Figure 2): per-category encoders, attention between objects, decoders.

Each object is a token, so one model takes any number of objects ``N``: trained on a tower of three
boxes it predicts a tower of five. One control step, for model states ``[B, N, 15]`` and an action ``[B, A]``:

1. **encode**: each row's state (horizontal position relative to row 0 on the scene's ``translation_dims``,
   as :func:`mpcu.learn.models.relative_inputs`; height softly capped at ``config.height_cap``, so the
   floor acts only on what is near it), normalised per category and feature, is concatenated with the
   scaled action and embedded by its category's MLP (one per category: ball, box, joint...). The action
   enters every token, and each category's encoder learns what it does to that kind of object (a push
   moves the ball; a box feels it only through the ball), or only the tokens of ``config.action_categories``
   (the actuated rows': the others see zeros).
2. **interact**: ``config.layers`` pre-norm transformer blocks (:class:`mpcu.learn.attention.RelationBlock`,
   applied ``config.passes`` times in turn, the same weights each time) of multi-head self-attention over the
   ``N`` tokens, where object ``i`` attends to every ``j`` with keys and values shifted by an embedding of their
   relation (:data:`mpcu.learn.attention.RELATION_FEATURES`; relative-position attention, Shaw et al. 2018) and
   logits decaying with their distance at a learned rate per head (ALiBi, Press et al. 2022): contact
   depends on where objects are relative to each other, and far objects matter less, however many.
   The logits become weights by a softmax over ``j`` or, with ``config.attention == "sigmoid"``, by a
   sigmoid per pair over the other objects, whose messages then add up (:attr:`ModelConfig.attention`).
3. **decode**: each token's category MLP outputs its row's normalised state change (a residual, like
   :class:`mpcu.learn.models.DynamicsModel`), un-normalised per category (features constant in the training
   data stay constant: :class:`mpcu.learn.attention.CategoryNormaliser`). With ``config.kinematic_dt`` the
   position change is the trapezoid of the row's velocity and its predicted next velocity plus a decoded
   residual, so positions follow velocities by construction; the residual is normalised by the whole position
   change's spread, so the loss weighs a position error as it does when positions are learned. With
   ``config.pair_forces`` the velocity change is made of forces instead: the row's own term, the floor's under
   what touches it, and antisymmetric pair forces over a mass per category
   (:meth:`TransformerDynamics.velocity_terms`).

Every weight and normaliser is per category or shared, none per row, so which rows a model predicts is
only a binding (:meth:`TransformerDynamics.bind_rows`), not part of its weights. The action embedding
is shared by all tokens of a category, so it suits one actuated object (the towers' ball); an arm's
joints, one torque each, are told apart only by their states. Torch only.
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import nn

from mpcu.learn.attention import (
    HEADS,
    RELATION_FEATURES,
    SIGMOID_BIAS,
    CategoryNormaliser,
    RelationBlock,
    neighbour_envelope,
)
from mpcu.learn.kinematics import joint_places
from mpcu.learn.model_config import MODEL_FEATURES, ModelConfig
from mpcu.learn.models import Dynamics, Normaliser, _mlp


@dataclasses.dataclass(frozen=True)
class _Encoded:
    own: torch.Tensor
    """With pair forces, ``[B, N, 15 - translation_dims + A]`` each row's own inputs (no horizontal position: it is
    relative to row 0); else the normalised inputs, unused."""
    tokens: torch.Tensor
    """``[B, N, D]`` after the attention blocks and the output norm."""
    relations: torch.Tensor
    envelope: torch.Tensor


@dataclasses.dataclass(frozen=True)
class VelocityTerms:
    """A pair-force transformer's velocity change per row, ``[B, N, 3]`` each in m/s (:attr:`ModelConfig.pair_forces`):
    the sum of the three is the prediction (features constant in training, ``y`` in a planar scene, held at 0)."""

    own: torch.Tensor
    """From the row's own state and the action: gravity, the push."""
    floor: torch.Tensor
    """The floor's force over the row's mass (0 off the floor: :meth:`TransformerDynamics.floor_gate`)."""
    pairs: torch.Tensor
    """The other objects' forces over the row's mass: ``sum_i mass_i * pairs_i`` is 0."""
    mass: torch.Tensor
    """``[B, N]`` each row's mass (its category's, learned, times its factor: :attr:`ModelConfig.mass_feature`), in
    the units that make the pair forces balance."""


class TransformerDynamics(Dynamics):
    """The object-centric model (the module docstring): ``config.hidden`` wide, ``config.layers`` attention blocks.

    ``inputs`` and ``deltas`` normalise per category and feature (``[C, 15]``) and ``relations`` per relation
    feature, so they hold for any ``N``; :attr:`category_ids` lists the categories it has encoders for.
    """

    kind = "transformer"
    category_ids: torch.Tensor
    row_slots: torch.Tensor
    row_action: torch.Tensor
    force_unit: torch.Tensor
    rest_height: torch.Tensor

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        if config.hidden % HEADS:
            raise ValueError(f"hidden must be a multiple of {HEADS} (the attention heads), got {config.hidden}")
        self.config = config
        ids = sorted(set(config.categories))
        width, n_in = config.hidden, MODEL_FEATURES + config.action_dim
        self.register_buffer("category_ids", torch.tensor(ids, dtype=torch.long))
        self.register_buffer("action_scale", torch.tensor(config.action_scale, dtype=torch.float32))
        self.inputs = CategoryNormaliser(len(ids), MODEL_FEATURES)
        self.deltas = CategoryNormaliser(len(ids), MODEL_FEATURES)
        self.relations = Normaliser(RELATION_FEATURES)
        self.encoders = nn.ModuleList(_mlp(n_in, width, width, 1) for _ in ids)
        # Pairs outnumber tokens (N^2 vs N): a narrower relation embedding keeps them from dominating the cost.
        relation_width = max(8, width // 2)
        self.relation_encoder = _mlp(RELATION_FEATURES, relation_width, relation_width, 1)
        self.blocks = nn.ModuleList(RelationBlock(width, HEADS, relation_width, config.attention)
                                    for _ in range(config.layers))
        self.norm_out = nn.LayerNorm(width)
        self.decoders = nn.ModuleList(_mlp(width, MODEL_FEATURES, width, 1) for _ in ids)
        if config.pair_forces:  # ModelConfig.pair_forces: the velocity change as forces (the parts' docstrings)
            # Its own state less the horizontal position (relative to row 0: where the others are), and the action.
            self.own = nn.ModuleList(_mlp(n_in - config.translation_dims, 3, width, 1) for _ in ids)
            self.floor = nn.ModuleList(_mlp(width, 3, width, 1) for _ in ids)
            self.pair = _mlp(2 * width + relation_width, 4, width, 1)
            self.log_inverse_mass = nn.Parameter(torch.zeros(len(ids)))
            self.register_buffer("force_unit", torch.ones(()))
            self.register_buffer("rest_height", torch.zeros(len(ids)))  # per category: where its centre rests
        self._bind(config)

    def _bind(self, config: ModelConfig) -> None:
        """Predict the rows ``config.categories`` names with the encoders of :attr:`category_ids`."""
        known = [int(c) for c in self.category_ids]
        self.config = config
        # Which encoder each row uses: a binding to the scene's rows, not a weight (see bind_rows).
        self.register_buffer("row_slots", torch.tensor([known.index(c) for c in config.categories]), persistent=False)
        # Rows grouped by category, and the permutation back to row order.
        self._groups = [torch.nonzero(self.row_slots == k).flatten() for k in range(len(known))]
        # Which rows' tokens see the action (ModelConfig.action_categories): a per-row 0/1, not a weight.
        sees = [not config.action_categories or c in config.action_categories for c in config.categories]
        self.register_buffer("row_action", torch.tensor(sees, dtype=torch.float32)[:, None], persistent=False)
        self._order = torch.argsort(torch.cat(self._groups))

    def bind_rows(self, categories: tuple[int, ...], length_scales: tuple[float, ...]) -> TransformerDynamics:
        """The same model (the very same parameter tensors) predicting rows of these categories and units.

        Raises:
            ValueError: a category it has no encoder for, or one length unit per row missing.
        """
        known = [int(c) for c in self.category_ids]
        unknown = sorted(set(categories) - set(known))
        if unknown:
            raise ValueError(f"the transformer has no encoder for categories {unknown} (it knows {known})")
        if len(length_scales) != len(categories):
            raise ValueError(f"length_scales must give one unit per row, got {len(length_scales)} for "
                             f"{len(categories)} rows")
        bound = TransformerDynamics(self.config)  # the same modules, then the same tensors in them
        bound.load_state_dict(self.state_dict(), assign=True)
        bound._bind(dataclasses.replace(self.config, n_objects=len(categories), categories=tuple(categories),
                                        length_scales=tuple(length_scales)))
        return bound.train(self.training)

    def _check_rows(self, model_state: torch.Tensor) -> None:
        n = model_state.shape[-2]
        if n != len(self.row_slots):
            raise ValueError(f"the transformer is bound to {len(self.row_slots)} rows, got {n}: bind it to the "
                             "scene's rows first (mpcu.learn.models.adapt_to_scene)")

    def _per_category(self, nets: nn.ModuleList, x: torch.Tensor) -> torch.Tensor:
        """Apply each category's net to its rows of ``x [B, N, *]``, in row order."""
        parts = [net(x[:, rows.to(x.device)]) for net, rows in zip(nets, self._groups, strict=True) if len(rows)]
        return torch.cat(parts, dim=1)[:, self._order.to(x.device)]

    def _relation_features(self, model_state: torch.Tensor) -> torch.Tensor:
        """``[B, N (i), N (j), 10]``: where ``j`` is and how it moves relative to ``i`` (:data:`RELATION_FEATURES`); a
        joint row at the middle of its link with :attr:`ModelConfig.joint_kinematics`."""
        if self.config.joint_kinematics:
            pos, vel = joint_places(self.config.joint_kinematics, model_state)
        else:
            pos, vel = model_state[..., 0:3], model_state[..., 3:6]
        dpos = pos.unsqueeze(1) - pos.unsqueeze(2)
        dvel = vel.unsqueeze(1) - vel.unsqueeze(2)
        dist = torch.sqrt((dpos**2).sum(-1, keepdim=True) + 1e-12)
        # Which face of box i that j is near: the offset along i's own axes (R_i^T dp), the columns of R_i
        # being the rot6d features and their cross product.
        col0, col1 = model_state[..., 6:9], model_state[..., 9:12]
        axes = torch.stack([col0, col1, torch.linalg.cross(col0, col1)], dim=-2)  # [B, N, 3 (axis), 3]
        body = torch.einsum("biac,bijc->bija", axes, dpos)
        return torch.cat([dpos, dvel, dist, body], dim=-1)

    def _relative(self, model_state: torch.Tensor) -> torch.Tensor:
        d = self.config.translation_dims
        out = model_state
        if d:
            ref = model_state[..., :1, :d]
            out = torch.cat([model_state[..., :d] - ref, model_state[..., d:]], dim=-1)
        cap = self.config.height_cap
        if cap > 0:
            # A smooth min(z, cap), soft over the last 15% of it: gradients stay continuous for the planners.
            soft = 0.15 * cap
            z = out[..., 2:3]
            if self.config.height_lookahead > 0:
                z = z + self.config.height_lookahead * out[..., 5:6].clamp(max=0.0)  # the lowest over the lookahead
            z = cap - soft * nn.functional.softplus((cap - z) / soft)
            out = torch.cat([out[..., :2], z, out[..., 3:]], dim=-1)
        return out

    def _encoded(self, model_state: torch.Tensor, action: torch.Tensor) -> _Encoded:
        self._check_rows(model_state)
        x = self._scale(self.inputs(self._relative(model_state), self.row_slots))
        scaled = (action / self.action_scale).unsqueeze(1) * self.row_action  # [B, N, A]: 0 where a row sees none
        tokens = self._per_category(self.encoders, torch.cat([x, scaled], dim=-1))
        features = self._relation_features(model_state)
        relations = self.relation_encoder(self._scale(self.relations(features)))
        envelope = neighbour_envelope(model_state, self.config.neighbour_radius, self.config.lookahead)
        for _ in range(self.config.passes):
            for block in self.blocks:
                tokens = block(tokens, relations, features[..., 6], envelope)
        # Only pair forces use the rows' own inputs: no work for them on every other transformer's hot path.
        own = torch.cat([x[..., self.config.translation_dims:], scaled], dim=-1) if self.config.pair_forces else x
        return _Encoded(own=own, tokens=self.norm_out(tokens), relations=relations, envelope=envelope)

    def forward(self, model_state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Normalised predicted change ``[B, N * 15]`` for states ``[B, N, 15]``, actions ``[B, A]``.

        Raises:
            ValueError: ``N`` is not the number of rows the model is bound to (:meth:`bind_rows`).
        """
        encoded = self._encoded(model_state, action)
        out = self._per_category(self.decoders, encoded.tokens)
        if self.config.pair_forces:
            terms = self._velocity_terms(model_state, encoded)
            change = (terms.own + terms.floor + terms.pairs) * self.deltas.varies[self.row_slots][:, 3:6]
            slots = self.row_slots
            normalised = (change - self.deltas.mean[slots][:, 3:6]) / self.deltas.std[slots][:, 3:6]
            out = torch.cat([out[..., :3], normalised, out[..., 6:]], dim=-1)
        return out.flatten(start_dim=-2)

    def velocity_terms(self, model_state: torch.Tensor, action: torch.Tensor) -> VelocityTerms:
        """What makes up each row's predicted velocity change (:attr:`ModelConfig.pair_forces`).

        Raises:
            ValueError: the model has no pair forces.
        """
        if not self.config.pair_forces:
            raise ValueError("this transformer decodes its velocity changes (ModelConfig.pair_forces is off)")
        return self._velocity_terms(model_state, self._encoded(model_state, action))

    def _velocity_terms(self, model_state: torch.Tensor, encoded: _Encoded) -> VelocityTerms:
        unit = self.force_unit
        inverse_mass = torch.exp(self.log_inverse_mass)[self.row_slots].expand(*model_state.shape[:-1])  # [B, N]
        if self.config.mass_feature >= 0:  # ModelConfig.mass_feature: each row's log mass factor
            inverse_mass = inverse_mass * torch.exp(-model_state[..., self.config.mass_feature])
        inverse_mass = inverse_mass.unsqueeze(-1)
        floor = self._per_category(self.floor, encoded.tokens) * self.floor_gate(model_state).unsqueeze(-1)
        pushed = self.pair_forces(encoded.tokens, encoded.relations, encoded.envelope).sum(2)
        return VelocityTerms(own=unit * self._per_category(self.own, encoded.own), floor=unit * inverse_mass * floor,
                             pairs=unit * inverse_mass * pushed, mass=1.0 / inverse_mass[..., 0])

    def floor_gate(self, model_state: torch.Tensor) -> torch.Tensor:
        """``[B, N]``: 1 for a row whose centre is within 0.1 of its height of resting on the floor (over one control
        step of its downward velocity), falling smoothly to 0 at half a height above that: a box on another box, a
        height up, gets no floor force (:attr:`ModelConfig.pair_forces`). A category's resting centre is the 1%
        quantile of its rows' heights in the training data (:attr:`rest_height`), its height twice that."""
        rest = self.rest_height[self.row_slots].clamp_min(1e-6)
        z = model_state[..., 2] + self.config.kinematic_dt * model_state[..., 5].clamp(max=0.0)
        x = (((z - rest) / (2 * rest) - 0.1) / 0.4).clamp(0.0, 1.0)
        return 0.5 * (1 + torch.cos(math.pi * x))

    def pair_forces(self, tokens: torch.Tensor, relations: torch.Tensor, envelope: torch.Tensor) -> torch.Tensor:
        """``[B, N (i), N (j), 3]``: the force on ``i`` from ``j`` in units of :attr:`force_unit`, ``f_ij = -f_ji``:
        ``g_ij (p_ij - p_ji)``, ``p_ij`` decoded from ``i``'s and ``j``'s tokens and ``j``'s relation to ``i``, the
        gate ``g_ij`` a sigmoid of both orders' logits (symmetric); 0 on the diagonal."""
        b, n, w = tokens.shape
        both = torch.cat([tokens.unsqueeze(2).expand(b, n, n, w), tokens.unsqueeze(1).expand(b, n, n, w), relations],
                         dim=-1)
        raw: torch.Tensor = self.pair(both)
        swapped = raw.transpose(1, 2)
        others = ~torch.eye(n, dtype=torch.bool, device=tokens.device)
        gate = torch.sigmoid(raw[..., 3] + swapped[..., 3] + SIGMOID_BIAS) * others * envelope
        return gate.unsqueeze(-1) * (raw[..., :3] - swapped[..., :3])

    def _scale(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised inputs as the encoders see them (:attr:`ModelConfig.input_scale`)."""
        return torch.asinh(x) if self.config.input_scale == "asinh" else x

    def _follow(self, model_state: torch.Tensor, next_velocity: torch.Tensor) -> torch.Tensor:
        """The position change ``[..., N, 3]`` a row's velocities imply over one control step (the trapezoid, in the
        state's units: metres, or radians for a joint row, whose velocity is in the same slot)."""
        return 0.5 * self.config.kinematic_dt * (model_state[..., 3:6] + next_velocity)

    def _change(self, model_state: torch.Tensor, next_state: torch.Tensor) -> torch.Tensor:
        """What the decoders learn, un-normalised: the state change, positions less what velocities imply
        (:attr:`ModelConfig.kinematic_dt`)."""
        change = next_state - model_state
        if self.config.kinematic_dt > 0:
            residual = change[..., 0:3] - self._follow(model_state, next_state[..., 3:6])
            change = torch.cat([residual, change[..., 3:]], dim=-1)
        return change

    def normalised_delta(self, model_state: torch.Tensor, next_state: torch.Tensor) -> torch.Tensor:
        delta: torch.Tensor = self.deltas(self._change(model_state, next_state), self.row_slots)
        return delta.flatten(start_dim=-2)

    def integrate(self, model_state: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        change = self.deltas.inverse(delta.view(model_state.shape), self.row_slots)
        if self.config.kinematic_dt > 0:
            follow = self._follow(model_state, model_state[..., 3:6] + change[..., 3:6])
            change = torch.cat([change[..., 0:3] + follow, change[..., 3:]], dim=-1)
        return model_state + change

    def fit_normalisers(self, model_state: torch.Tensor, next_state: torch.Tensor) -> None:
        self._check_rows(model_state)
        self.inputs.fit(self._relative(model_state), self.row_slots)
        self.deltas.fit(self._change(model_state, next_state), self.row_slots)
        if self.config.kinematic_dt > 0:
            # The residual is scaled as the whole position change is, so the loss weighs a position error as
            # learned positions do, not by the (far smaller) residual's spread.
            whole = CategoryNormaliser(*self.deltas.std.shape)
            whole.fit(next_state - model_state, self.row_slots)
            self.deltas.std[:, 0:3] = torch.where(self.deltas.varies[:, 0:3] > 0, whole.std[:, 0:3],
                                                  self.deltas.std[:, 0:3])
        n = model_state.shape[-2]
        pairs = self._relation_features(model_state)[:, ~torch.eye(n, dtype=torch.bool)]  # i != j
        self.relations.fit(pairs)
        if self.config.pair_forces:
            # One unit for every row's forces (a per-category unit would break f_ij = -f_ji): the spread of the
            # velocity changes of every row and feature that varies.
            moving = self.deltas.varies[self.row_slots][:, 3:6] > 0
            spread = (next_state - model_state)[..., 3:6][..., moving].double().std()
            self.force_unit.fill_(float(spread) if torch.isfinite(spread) and spread > 0 else 1.0)
            for k in range(len(self.rest_height)):  # 1% of a category's centres are lower (a landing's overlap)
                rows = model_state[:, self.row_slots == k, 2].flatten()[: 1 << 24].float()
                if rows.numel():
                    self.rest_height[k] = torch.quantile(rows, 0.01)
