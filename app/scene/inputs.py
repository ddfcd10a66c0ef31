"""What a client may send the scene: the bounds of every numeric input and the names it may choose, checked.

A client can send any value for any input, whatever the slider's range says: viser applies it before our
callbacks run. The bounds below are the one definition the panel's sliders are built from and every value read is
checked against (:class:`~app.scene.panel.Panel` on viser's event loop, the session again on its own thread).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

from app.scene.draw import draggable, scene_envs
from mpcu.envs import ENV_NAMES, make_env


class InputError(ValueError):
    """A value from the client's GUI that the server refuses; the message names the input."""


@dataclasses.dataclass(frozen=True)
class Bounds:
    """The inclusive range of one numeric input, used for its slider and enforced on every value read."""

    label: str
    low: float
    high: float
    step: float
    integer: bool = False

    def clamp(self, value: object) -> float:
        """``value`` as a number in ``[low, high]`` (an ``int`` for integer inputs).

        Raises:
            InputError: not a finite number.
        """
        try:
            number = float(value)  # type: ignore[arg-type]
        except (TypeError, ValueError, OverflowError):
            raise InputError(f"{self.label} must be a number in [{self.low:g}, {self.high:g}], "
                             f"got {shown(value)}") from None
        if not math.isfinite(number):
            raise InputError(f"{self.label} is not finite ({shown(value)}): it must be in "
                             f"[{self.low:g}, {self.high:g}]")
        number = min(max(number, self.low), self.high)
        return float(round(number)) if self.integer else number


ITERATIONS = Bounds("iterations", 1, 64, 1, integer=True)
"""Gradient steps per restart (CEM rounds): the server never plans more."""
RESTARTS = Bounds("restarts", 1, 64, 1, integer=True)
"""Gradient restarts, opt-in: 1 (the default) is the ascent from the dragged action alone (samples of the sampling
planners follow the budget, iterations x restarts)."""
STEP_SIZE = Bounds("step size", 0.02, 1.0, 0.02)
"""The first gradient step, as a fraction of the action set's radius (a tower's largest force)."""
MAX_NAME_LENGTH = 200
"""Longest scene, planner or model name read from the GUI; a longer one is refused unread."""


def shown(value: object, limit: int = 40) -> str:
    """``repr(value)``, cut to ``limit`` characters: a hostile value must not fill the GUI."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def checked_name(label: str, value: object, allowed: Sequence[str]) -> str:
    """``value`` if it is one of ``allowed``.

    Raises:
        InputError: anything else (the message names the input and lists the choices).
    """
    if isinstance(value, str) and len(value) <= MAX_NAME_LENGTH and value in allowed:
        return value
    raise InputError(f"unknown {label} {shown(value)}; choose one of {', '.join(allowed)}")


def checked_scene(value: object) -> str:
    """``value`` if the 3-D scene shows that scene (:func:`app.scene.draw.scene_envs`).

    Raises:
        InputError: not a registered scene, or one the 3-D scene cannot show yet (the message says why).
    """
    allowed = scene_envs()
    if isinstance(value, str) and len(value) <= MAX_NAME_LENGTH and value in ENV_NAMES and value not in allowed:
        raise InputError(f"{draggable(make_env(value))}; the 3-D scene shows {', '.join(allowed)}")
    return checked_name("scene", value, allowed)
