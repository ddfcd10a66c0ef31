"""The tower scenes' MJCF (:class:`mpcu.envs.tower.TowerEnv`, and the distractor scene that adds to it)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from mpcu.envs.base import mjcf_head

if TYPE_CHECKING:
    from mpcu.envs.tower_config import TowerConfig


def tower_mjcf(name: str, c: TowerConfig, *, extra_bodies: str = "", extra_actuators: str = "",
                extra_sections: str = "") -> str:
    """The tower's MJCF; ``extra_bodies`` and ``extra_actuators`` (MJCF lines) follow the tower's own,
    ``extra_sections`` (a ``<tendon>``...) the world body."""
    h = c.box_edge / 2
    box_density = c.box_mass / c.box_edge**3

    def joints(body: str) -> str:
        if c.dims == 3:
            return f'<freejoint name="{body}_free"/>'
        return (
            f'<joint name="{body}_x" type="slide" axis="1 0 0"/>'
            f'<joint name="{body}_z" type="slide" axis="0 0 1"/>'
            f'<joint name="{body}_pitch" type="hinge" axis="0 1 0"/>'
        )

    boxes = "\n".join(
        f'    <body name="box{i}">{joints(f"box{i}")}'
        f'<geom name="box{i}" type="box" size="{h} {h} {h}" density="{box_density:.6g}" rgba="0.85 0.45 0.2 1"/></body>'
        for i in range(c.n_boxes)
    )
    if c.dims == 2:
        actuators = (
            '<motor name="force_x" joint="ball_x" gear="1"/>\n    <motor name="force_z" joint="ball_z" gear="1"/>'
        )
    else:
        actuators = "\n    ".join(
            f'<motor name="force_{axis}" joint="ball_free" gear="{gear}"/>'
            for axis, gear in (("x", "1 0 0 0 0 0"), ("y", "0 1 0 0 0 0"), ("z", "0 0 1 0 0 0"))
        )
    return f"""{mjcf_head(name, c.timestep, c.friction)}
  <worldbody>
    <light pos="0 -2 3" dir="0 1 -1.2"/>
    <geom name="floor" type="plane" size="0 0 0.05" rgba="0.8 0.8 0.8 1"/>
    <body name="ball">{joints("ball")}<geom name="ball" type="sphere" size="{c.ball_radius}" mass="{c.ball_mass}"
      condim="6" friction="{c.friction} 0.005 {c.rolling_friction}" rgba="0.2 0.4 0.9 1"/></body>
{boxes}{extra_bodies}
  </worldbody>{extra_sections}
  <actuator>
    {actuators}{extra_actuators}
  </actuator>
</mujoco>
"""
