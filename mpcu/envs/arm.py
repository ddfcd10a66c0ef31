"""The robot-arm scenes (``arm2d``, ``arm3d``): the package face of their configs, environments and factories.

What random torques do in each (interaction rates, simulation speed): ``mpcu env rates --env arm2d``.
"""

from __future__ import annotations

from mpcu.envs._arm import ArmConfig, ArmEnv
from mpcu.envs.arm2d import Arm2dConfig, Arm2dEnv, make_arm2d
from mpcu.envs.arm3d import Arm3dConfig, Arm3dEnv, make_arm3d

__all__ = ["Arm2dConfig", "Arm2dEnv", "Arm3dConfig", "Arm3dEnv", "ArmConfig", "ArmEnv", "make_arm2d", "make_arm3d"]
