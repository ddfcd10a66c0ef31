"""Validation rules shared by the core's configs and results: one rule, one message naming the field."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

SEED_LIMIT = 2**32
"""Seeds are in ``[0, 2**32)``: what numpy, torch and MuJoCo all take without wrapping or failing."""
LR_LIMIT = 1.0
"""Largest learning rate a config accepts; Adam past it diverges on every model here."""


class NonFiniteError(ValueError):
    """A model or a loss produced a NaN or an infinity; the message says where."""


def check_seed(seed: int, field: str = "seed") -> None:
    """Raise ``ValueError`` naming ``field`` unless ``0 <= seed < 2**32``."""
    if not 0 <= seed < SEED_LIMIT:
        raise ValueError(f"{field} must be in [0, 2**32), got {seed}")


def check_positive(value: int, field: str) -> None:
    """Raise ``ValueError`` naming ``field`` unless ``value > 0``."""
    if value <= 0:
        raise ValueError(f"{field} must be positive, got {value}")


def check_choices(config: Any, choices: Mapping[str, Sequence[str]]) -> None:
    """Raise ``ValueError`` naming the first field of ``config`` whose value is not among its ``choices``."""
    for field, allowed in choices.items():
        value = getattr(config, field)
        if value not in allowed:
            raise ValueError(f"{field} must be one of {', '.join(allowed)}, got {value!r}")


def check_finite(value: float, where: str) -> float:
    """``value``, or :class:`NonFiniteError` saying ``where`` it became NaN or infinite."""
    if not math.isfinite(value):
        raise NonFiniteError(f"{where} is {value}")
    return value
