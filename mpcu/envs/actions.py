"""A scene's action space: what the agent controls, ``[B, H, A]``, its bounds, sampling and timing."""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from mpcu.state import FloatArray

if TYPE_CHECKING:  # the torch methods import it when called: a scene, its sampling and `mpcu --help` need no torch
    import torch


@dataclasses.dataclass(frozen=True, kw_only=True)
class ActionSpace:
    """What the agent controls: ``H`` action steps of ``A`` numbers each, ``[B, H, A]``.

    Action step ``k`` acts over control steps ``[k * hold, (k + 1) * hold)`` of the scenario's
    ``steps`` control steps; after the last action step the action is zero until the end.
    """

    horizon: int
    """``H``: action steps."""
    dim: int
    """``A``: numbers per action step."""
    hold: int
    """Control steps each action step lasts (zero-order hold)."""
    steps: int
    """``T``: control steps of a whole scenario (``>= horizon * hold``)."""
    shape: Literal["ball", "box"]
    """``ball``: each step's Euclidean norm is at most ``limit[0]``; ``box``: ``|a_i| <= limit[i]``."""
    limit: tuple[float, ...]
    """``(radius,)`` for a ball, ``[A]`` per-dimension bounds for a box."""
    names: tuple[str, ...]
    """``[A]`` what each dimension is (``fx``; ``shoulder``), for plots and exports."""
    unit: str
    """Physical unit of the numbers (``N``, ``N m``)."""
    noise_beta: float = 0.0
    """Random samples of a box are coloured noise along ``H`` with power ``~ 1/f^beta`` (0: white)."""
    noise_scale: float = 1.0
    """Standard deviation of a box's random samples, as a fraction of ``limit`` (then clipped)."""

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.dim < 1 or self.hold < 1 or self.steps < self.horizon * self.hold:
            raise ValueError("an action space needs H, A, hold >= 1 and steps >= H * hold")
        if len(self.names) != self.dim:
            raise ValueError(f"names has {len(self.names)} entries for {self.dim} dimensions")
        if len(self.limit) != (1 if self.shape == "ball" else self.dim) or min(self.limit) <= 0:
            raise ValueError("limit must be (radius,) for a ball and one positive bound per dimension for a box")

    @property
    def size(self) -> int:
        """Numbers per action, ``H * A``."""
        return self.horizon * self.dim

    @property
    def scale(self) -> torch.Tensor:
        """``[A]`` the natural unit of each dimension (the ball's radius; the box's bounds), float32."""
        import torch

        return self.bound(torch.float32)

    def bound(self, dtype: torch.dtype) -> torch.Tensor:
        """``[A]`` :attr:`scale` in ``dtype``, rounded from the exact limits (float64 stays exact)."""
        import torch

        bound = self.limit * self.dim if self.shape == "ball" else self.limit
        return torch.tensor(bound, dtype=dtype)

    @property
    def radius(self) -> float:
        """Radius of the whole action set in :attr:`scale` units: ``sqrt(H)`` (balls), ``sqrt(H * A)`` (a box).

        A planner's step sizes are fractions of this, so they mean the same in every scene.
        """
        return math.sqrt(self.horizon if self.shape == "ball" else self.size)

    def project(self, action: torch.Tensor) -> torch.Tensor:
        """The nearest feasible actions to ``action [..., H, A]`` (per step onto the ball; clip to the box)."""
        if self.shape == "ball":
            norm = action.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            projected: torch.Tensor = action * (self.limit[0] / norm).clamp(max=1.0)
            return projected
        import torch

        bound = self.bound(action.dtype)
        return torch.maximum(torch.minimum(action, bound), -bound)

    def sample(self, n: int, *, generator: torch.Generator, dtype: torch.dtype | None = None) -> torch.Tensor:
        """``n`` random feasible actions ``[n, H, A]``.

        A ball: every step uniform in the ball. A box: Gaussian coloured noise along ``H``
        (power spectrum ``~ 1/f^noise_beta``, as iCEM, Pinneri et al. 2020), unit variance,
        times ``noise_scale * limit``, clipped to the box: smooth torque sweeps, not jitter.
        """
        import torch

        dtype = torch.float32 if dtype is None else dtype
        shape = (n, self.horizon, self.dim)
        if n == 0:
            return torch.zeros(shape, dtype=dtype)
        if self.shape == "ball":
            direction = torch.randn(shape, generator=generator, dtype=torch.float64)
            direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            radius = torch.rand((n, self.horizon, 1), generator=generator, dtype=torch.float64) ** (1.0 / self.dim)
            ball: torch.Tensor = (direction * radius * self.limit[0]).to(dtype)
            return ball
        white = torch.randn(shape, generator=generator, dtype=torch.float64)
        if self.noise_beta > 0 and self.horizon > 1:
            freq = torch.fft.rfftfreq(self.horizon, dtype=torch.float64)
            gain = torch.where(freq > 0, freq.clamp_min(1e-12) ** (-self.noise_beta / 2), torch.zeros_like(freq))
            gain[0] = gain[1] if len(gain) > 1 else 1.0  # keep a constant component, as strong as the slowest wave
            coloured = torch.fft.irfft(torch.fft.rfft(white, dim=1) * gain[None, :, None], n=self.horizon, dim=1)
            white = coloured / coloured.std(dim=1, keepdim=True).clamp_min(1e-12)
        bound = self.bound(torch.float64)
        return torch.maximum(torch.minimum(white * self.noise_scale * bound, bound), -bound).to(dtype)

    def per_step(self, action: torch.Tensor) -> torch.Tensor:
        """The action at each control step, ``[B, T, A]``, from actions ``[B, H, A]`` (differentiable)."""
        import torch

        held = action.repeat_interleave(self.hold, dim=1)
        pad = self.steps - held.shape[1]
        if pad == 0:
            return held
        return torch.cat([held, held.new_zeros(held.shape[0], pad, held.shape[2])], dim=1)

    def windows(self) -> list[tuple[int, int]]:
        """Control steps ``[start, end)`` each action step accounts for: ``[k * hold, (k + 1) * hold)``,
        the last one until the scenario ends (a one-step push accounts for the whole scenario)."""
        bounds = [(k * self.hold, (k + 1) * self.hold) for k in range(self.horizon)]
        bounds[-1] = (bounds[-1][0], self.steps)
        return bounds

    def fraction(self, action: FloatArray) -> FloatArray:
        """How much of the bound each action uses, ``[B]`` in ``[0, 1]`` (norm / radius, or ``|a_i| / limit_i``)."""
        a = np.asarray(action, dtype=float)
        if self.shape == "ball":
            return np.asarray(np.linalg.norm(a, axis=-1).mean(-1) / self.limit[0])
        return np.asarray((np.abs(a) / np.asarray(self.limit)).mean(axis=(-2, -1)))

    def check(self, action: FloatArray, *, field: str = "action") -> None:
        """Raise ``ValueError`` naming ``field`` unless ``action [B, H, A]`` is finite, well shaped and feasible."""
        a = np.asarray(action, dtype=float)
        if a.ndim != 3 or a.shape[1:] != (self.horizon, self.dim):
            raise ValueError(f"{field} must have shape [H, A] = [{self.horizon}, {self.dim}], got {list(a.shape[1:])}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{field} has a non-finite number")
        if self.shape == "ball":
            norms = np.linalg.norm(a, axis=-1)
            i, k = np.unravel_index(int(np.argmax(norms)), norms.shape)
            if norms[i, k] > self.limit[0] * (1 + 1e-9):
                raise ValueError(f"{field} step {k} has norm {norms[i, k]:.4g} {self.unit}, "
                                 f"past the limit {self.limit[0]:g} {self.unit}")
            return
        over = np.abs(a) / np.asarray(self.limit) - 1
        i, k, j = np.unravel_index(int(np.argmax(over)), over.shape)
        if over[i, k, j] > 1e-9:
            raise ValueError(f"{field} step {k} {self.names[j]} is {a[i, k, j]:.4g} {self.unit}, "
                             f"past the limit {self.limit[j]:g} {self.unit}")

    def describe(self) -> dict[str, Any]:
        """JSON-ready facts (for datasets, checkpoints and ``env export``)."""
        return {"horizon": self.horizon, "dim": self.dim, "hold": self.hold, "steps": self.steps,
                "shape": self.shape, "limit": list(self.limit), "names": list(self.names), "unit": self.unit,
                "noise_beta": self.noise_beta, "noise_scale": self.noise_scale}


def held_ctrl(space: ActionSpace, action: FloatArray, steps_per_control: int) -> FloatArray:
    """Controls ``[B, T * steps_per_control, A]``: each control step's action held over its physics steps."""
    held = np.repeat(np.asarray(action, dtype=np.float64), space.hold, axis=1)  # as :meth:`ActionSpace.per_step`
    per_step = np.pad(held, ((0, 0), (0, space.steps - held.shape[1]), (0, 0)))
    return np.repeat(per_step, steps_per_control, axis=1)
