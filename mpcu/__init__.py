"""MPCu Lab's science core: MuJoCo scenes, dynamics and curiosity models, planners, evaluation.

Imports only the standard library, numpy, torch and mujoco; never the web layer (``app``).
"""

from __future__ import annotations

__version__ = "0.1.0"
