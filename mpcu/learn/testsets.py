"""The project's two fixed test sets per scene, for scoring any dynamics model (``mpcu error --testset``).

Made the same way every time, from :data:`TEST_SEED` (a stream no ``generate``, ``evaluate`` or
``mpc`` seed produces), so models trained on any data are scored on the same scenarios:

* ``uniform``: held-out layouts with the scene's own random actions (uniform pushes in the ball; the
  arms' coloured-noise torques): mostly free motion; 0.06 (tower3d) to 0.30 (tower2d) of them hit.
* ``aimed``: held-out layouts with interaction-rich actions: the privileged heuristic's aim at an
  object (:func:`mpcu.plan.privileged.varied_aims`: an arm aims at a random one of its objects, a push is
  scaled by ``U(0.6, 1)``, every action blurred by ``BLUR`` of a random one, then projected back): 0.94
  (the arms) to 1.00 (tower2d) of them hit, in varied ways (300 cases each).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch

from mpcu.data import sample_actions
from mpcu.envs.base import Env
from mpcu.evaluate import Cases
from mpcu.plan.privileged import varied_aims

TEST_SEED = 0x7E57
"""The test sets' seed; a test set is a function of the scene, its kind, its size and this."""
TestSetKind = Literal["uniform", "aimed"]
TESTSET_KINDS: tuple[TestSetKind, ...] = ("uniform", "aimed")


def fixed_cases(env: Env, kind: TestSetKind, n: int = 1000, *, seed: int = TEST_SEED) -> Cases:
    """The scene's ``kind`` test set of ``n`` cases (the module docstring).

    Raises:
        ValueError: an unknown kind.
    """
    if kind not in TESTSET_KINDS:
        raise ValueError(f"testset must be one of {', '.join(TESTSET_KINDS)}, got {kind!r}")
    rng = np.random.default_rng([seed, TESTSET_KINDS.index(kind), n])
    layout = env.sample_layouts(n, generator=rng)
    gen = torch.Generator().manual_seed(int(rng.integers(1 << 62)))
    noise = sample_actions(n, env, generator=gen)
    if kind == "uniform":
        return Cases(layout=layout, action=noise)
    return Cases(layout=layout, action=varied_aims(env, layout, noise, rng))
