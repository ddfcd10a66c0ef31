"""The transformer's building blocks (:mod:`mpcu.learn.transformer`): the attention block over object tokens with
relation-shifted keys and values, its distance envelope, and the per-category normaliser. Torch only."""

from __future__ import annotations

import math

import torch
from torch import nn

HEADS = 4
"""Attention heads of every block (the width must be a multiple)."""
RELATION_FEATURES = 10
"""``p_j - p_i (3), v_j - v_i (3), |p_j - p_i|``, and ``p_j - p_i`` in ``i``'s body frame (3)."""
SIGMOID_BIAS = -2.0
"""Added to every sigmoid-attention logit: each pair's gate starts near 0.12, so summed messages start small."""
ENVELOPE_FLAT = 0.75
"""The neighbour envelope (:func:`neighbour_envelope`) is 1 up to this fraction of the radius, then falls to 0."""


def neighbour_envelope(model_state: torch.Tensor, radius: float, lookahead: float) -> torch.Tensor:
    """``[B, N (i), N (j)]`` weights of each pair by distance (:attr:`ModelConfig.neighbour_radius`): 1 within
    ``ENVELOPE_FLAT * radius``, a half cosine down to 0 at ``radius`` (smooth, so planners' gradients stay finite),
    the distance being the pair's closest approach over ``lookahead`` seconds at its relative velocity. All ones
    when ``radius`` is 0."""
    b, n = model_state.shape[:2]
    if radius <= 0:
        return model_state.new_ones(b, n, n)
    pos, vel = model_state[..., 0:3], model_state[..., 3:6]
    dpos = pos.unsqueeze(1) - pos.unsqueeze(2)
    dvel = vel.unsqueeze(1) - vel.unsqueeze(2)
    t = (-(dpos * dvel).sum(-1, keepdim=True) / ((dvel**2).sum(-1, keepdim=True) + 1e-9)).clamp(0.0, lookahead)
    closest = torch.sqrt(((dpos + dvel * t) ** 2).sum(-1) + 1e-12)
    x = ((closest / radius - ENVELOPE_FLAT) / (1 - ENVELOPE_FLAT)).clamp(0.0, 1.0)
    return 0.5 * (1 + torch.cos(math.pi * x))


class CategoryNormaliser(nn.Module):
    """Fixed affine normalisation per category and feature, ``[C, F]``, fitted once on training data.

    A feature constant in the training data (``y`` in a planar scene, a joint row's unused slots) keeps
    unit scale going in and is held at its mean coming out (:meth:`inverse`): its predicted change is
    exactly the one seen, never a drift. (Measured: without this, a planar tower's boxes drifted 1-2 mm
    per step in ``y``, more than their whole one-step error in ``x`` and ``z``, since the unit-scale loss
    barely sees metres-sized errors of a feature that never moves.)
    """

    mean: torch.Tensor
    std: torch.Tensor
    varies: torch.Tensor

    def __init__(self, n_categories: int, size: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(n_categories, size))
        self.register_buffer("std", torch.ones(n_categories, size))
        self.register_buffer("varies", torch.ones(n_categories, size))

    def fit(self, x: torch.Tensor, slots: torch.Tensor) -> None:
        """Fit on rows ``x [..., N, F]`` whose category slots are ``slots [N]`` (rows of a category pooled)."""
        flat = x.reshape(-1, *x.shape[-2:]).double()
        for k in range(self.mean.shape[0]):
            rows = flat[:, slots == k].reshape(-1, x.shape[-1])
            if len(rows) < 2:
                continue
            self.mean[k] = rows.mean(0).float()
            # Constant features (y in a planar scene) keep unit scale instead of dividing by ~0.
            std = rows.std(0).float()
            self.std[k] = torch.where(std > 1e-6, std, torch.ones_like(std))
            self.varies[k] = (std > 1e-6).float()

    def forward(self, x: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        return (x - self.mean[slots]) / self.std[slots]

    def inverse(self, y: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        return y * (self.std * self.varies)[slots] + self.mean[slots]


class RelationBlock(nn.Module):
    """Pre-norm self-attention over object tokens with relation-shifted keys and values, then a feed-forward."""

    def __init__(self, width: int, heads: int, relation_width: int, attention: str = "softmax") -> None:
        super().__init__()
        self.heads = heads
        self.attention = attention
        self.norm_attend = nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.relation = nn.Linear(relation_width, 2 * width)
        self.out = nn.Linear(width, width)
        self.norm_feed = nn.LayerNorm(width)
        self.feed = nn.Sequential(nn.Linear(width, 2 * width), nn.SiLU(), nn.Linear(2 * width, width))
        # Per-head decay of attention with distance (ALiBi, Press et al. 2022), learned: softplus of these,
        # per metre; heads start from a short to a long reach.
        self.decay = nn.Parameter(torch.log(torch.expm1(torch.logspace(math.log10(40.0), math.log10(5.0), heads))))

    def forward(self, tokens: torch.Tensor, relations: torch.Tensor, distance: torch.Tensor,
                envelope: torch.Tensor) -> torch.Tensor:
        """Tokens ``[B, N, D]`` updated by attention, given relation embeddings ``[B, N (i), N (j), R]``, the pairs'
        distances and their :func:`neighbour_envelope` ``[B, N, N]``."""
        b, n, d = tokens.shape
        h, dh = self.heads, d // self.heads
        q, k, v = self.qkv(self.norm_attend(tokens)).chunk(3, dim=-1)
        rk, rv = self.relation(relations).chunk(2, dim=-1)
        keys = k.view(b, 1, n, h, dh) + rk.view(b, n, n, h, dh)
        values = v.view(b, 1, n, h, dh) + rv.view(b, n, n, h, dh)
        logits = (q.view(b, n, 1, h, dh) * keys).sum(-1) / math.sqrt(dh)  # [B, N, N, H]
        logits = logits - nn.functional.softplus(self.decay) * distance.unsqueeze(-1)
        if self.attention == "sigmoid":
            others = ~torch.eye(n, dtype=torch.bool, device=tokens.device)
            weights = torch.sigmoid(logits + SIGMOID_BIAS) * (others * envelope).unsqueeze(-1)
        else:
            # Weights proportional to envelope * exp(logit): a pair outside the radius gets exactly 0 (its logit
            # -inf, a constant: no gradient through log 0); each object always has itself, so no row is empty.
            near = envelope.unsqueeze(-1)
            logits = logits + torch.where(near > 0, torch.log(near.clamp_min(1e-30)), float("-inf"))
            weights = torch.softmax(logits, dim=2)
        message = (weights.unsqueeze(-1) * values).sum(2).reshape(b, n, d)
        tokens = tokens + self.out(message)
        return tokens + self.feed(self.norm_feed(tokens))  # type: ignore[no-any-return]
