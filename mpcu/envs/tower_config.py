"""What a tower scene is made of: :class:`TowerConfig`, the bodies' sizes and masses, the physics' timing, the
push's bounds and how layouts are drawn (:mod:`mpcu.envs.tower` builds the scene from it)."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True, kw_only=True)
class TowerConfig:
    """Physical and layout parameters of a tower scene."""

    dims: int = 2
    """2: planar x-z scene with a 2-D force; 3: full 3-D scene with a 3-D force."""
    n_boxes: int = 3
    """Boxes in the tower, stacked."""
    box_edge: float = 0.1
    """Edge of each cubic box, metres."""
    box_mass: float = 0.2
    """Mass of each box, kg."""
    ball_radius: float = 0.08
    """Ball radius, metres: its centre, where the force acts, is level with the lower boxes."""
    ball_mass: float = 1.0
    """Ball mass, kg."""
    friction: float = 0.6
    """Sliding friction of every geom."""
    rolling_friction: float = 0.01
    """Rolling friction of the ball, metres (a ball on a mat): a weak push stops short."""
    timestep: float = 0.002
    """Physics step, seconds."""
    control_dt: float = 0.05
    """Seconds between recorded states (the dynamics model's single timestep)."""
    push_duration: float = 0.1
    """Seconds the force acts from t=0."""
    horizon: float = 1.0
    """Seconds simulated per scenario."""
    max_force: float = 30.0
    """Largest force norm, newtons: a full push into the tower knocks it over."""
    tower_range: float = 1.0
    """The tower's axis is uniform in ``[-range, range]`` along each horizontal axis."""
    min_gap: float = 0.002
    """Smallest ball-to-tower surface gap, metres (just not touching)."""
    max_gap: float = 0.8
    """Largest ball-to-tower surface gap, metres (eight box edges)."""
    max_lift: float = 0.0
    """Metres: a share :attr:`lift_share` of the layouts start with the whole tower lifted by up to this much
    (uniform) above where it rests, at rest, so it falls as the ball is pushed: boxes as fast as a taller tower's
    and stacks landing (``tower2d-lift``); 0: every tower stands on the floor (no ``lift`` layout field)."""
    lift_share: float = 0.5
    """The share of the layouts lifted when :attr:`max_lift` is above 0."""
    drop_speed: tuple[float, float] = (0.0, 0.0)
    """m/s: a lifted tower starts falling, all its boxes at one downward speed uniform in this range (layout field
    ``drop``), as if dropped from higher up a moment ago (``tower2d-drop``), so no box ever rests in the air: a box at
    rest on another at rest always stays, as in a standing tower; ``(0, 0)``: a lifted tower starts at rest (no
    ``drop`` field)."""
    max_tilt: float = 0.0
    """Radians: a lifted tower also starts leaning away from the ball, turned rigidly about its bottom edge on that
    side by an angle uniform in ``[0, max_tilt]`` (layout field ``tilt``; planar towers only); 0: upright."""
    max_spin: float = 0.0
    """Radians per second: a lifted tower also starts turning about that edge at a rate uniform in
    ``[-max_spin, max_spin]`` (layout field ``spin``), as the upper boxes of a taller, toppling tower do
    (``tower2d-topple``; planar towers only); 0: not turning."""
