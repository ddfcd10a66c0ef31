"""An arm's forward kinematics in torch, differentiable in the joint angles: where its links and its end effector are
for the joint rows of a model state, and the curiosity model's contact features from them
(:attr:`mpcu.learn.model_config.ModelConfig.curiosity_kinematics`).

The chain is plain numbers, so a checkpoint holds it and no scene is needed to load a model: each link is
:data:`LINK_FIELDS` floats, parents before children (:meth:`mpcu.envs._arm.ArmEnv.kinematic_chain` writes it from the
compiled MuJoCo model, and its tests hold it to ``mj_kinematics``):

``parent`` (the index of an earlier link, ``-1``: the world), ``joint_row`` (the state row whose angle turns its hinge,
``-1``: none), ``ref`` (the angle at which the hinge is unturned, MuJoCo's ``qpos0``), the link's position ``[3]`` and
orientation (quaternion ``w, x, y, z`` ``[4]``) in its parent's frame, the hinge's anchor ``[3]`` and axis ``[3]`` in
the link's frame. MuJoCo's rule: a link's frame is its parent's moved by the offset, then turned about the axis
through the anchor by ``angle - ref``. The end effector is a last link with no hinge, offset from its body.
"""

from __future__ import annotations

import functools

import torch

from mpcu.state import POS

LINK_FIELDS = 16
"""Floats per link of a chain (the module docstring)."""


def quat_to_matrix(quat: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``(w, x, y, z)`` ``[..., 4]`` to rotation matrices ``[..., 3, 3]``."""
    w, x, y, z = quat.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _cross_matrix(axis: torch.Tensor) -> torch.Tensor:
    """``[3, 3]`` the cross-product matrix of the unit vector along ``axis``."""
    kx, ky, kz = (axis / axis.norm()).tolist()
    return torch.tensor([[0.0, -kz, ky], [kz, 0.0, -kx], [-ky, kx, 0.0]])


def _rodrigues(cross: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    s, c = torch.sin(angle)[..., None, None], torch.cos(angle)[..., None, None]
    return torch.eye(3, dtype=angle.dtype, device=angle.device) + s * cross + (1 - c) * (cross @ cross)


def links(chain: tuple[float, ...]) -> list[tuple[float, ...]]:
    """The chain's links, :data:`LINK_FIELDS` floats each.

    Raises:
        ValueError: the chain is not a whole number of links, or a link's parent does not come before it.
    """
    if not chain or len(chain) % LINK_FIELDS:
        raise ValueError(f"a kinematic chain is {LINK_FIELDS} floats a link, got {len(chain)}")
    out = [tuple(chain[i : i + LINK_FIELDS]) for i in range(0, len(chain), LINK_FIELDS)]
    for i, link in enumerate(out):
        if not -1 <= int(link[0]) < i:
            raise ValueError(f"link {i}'s parent {int(link[0])} does not come before it")
    return out


def joint_rows(chain: tuple[float, ...]) -> list[int]:
    """The state rows whose angles turn the chain's hinges, in link order."""
    return [int(link[1]) for link in links(chain) if int(link[1]) >= 0]


def link_positions(chain: tuple[float, ...], model_state: torch.Tensor) -> torch.Tensor:
    """``[..., L, 3]`` each link's origin in the world for the joint rows' angles of ``model_state [..., N, 15]`` (a
    row's angle is its feature 0, :data:`mpcu.state.JOINT_Q`, as in the object state); the last link is the end
    effector."""
    rotations: list[torch.Tensor] = []
    positions: list[torch.Tensor] = []
    lead = model_state.shape[:-2]
    for parent, row, ref, offset, fixed, anchor, cross in _constants(chain, model_state.device, model_state.dtype):
        if parent < 0:
            rot = torch.eye(3, dtype=model_state.dtype, device=model_state.device).expand(*lead, 3, 3)
            pos = model_state.new_zeros(*lead, 3)
        else:
            rot, pos = rotations[parent], positions[parent]
        pos = pos + (rot @ offset[:, None]).squeeze(-1)
        rot = rot @ fixed
        if row >= 0:
            turn = _rodrigues(cross, model_state[..., row, 0] - ref)
            pos = pos + (rot @ (anchor - (turn @ anchor[:, None]).squeeze(-1))[..., None]).squeeze(-1)
            rot = rot @ turn
        rotations.append(rot)
        positions.append(pos)
    return torch.stack(positions, dim=-2)


@functools.lru_cache(maxsize=16)
def _constants(chain: tuple[float, ...], device: torch.device, dtype: torch.dtype) -> list[
        tuple[int, int, float, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]]:
    """Per link, its tensors made once per device and dtype: parent, joint row, ref, offset, fixed rotation, anchor,
    the axis' cross matrix (a chain is evaluated in every step of MPCu's ascent)."""
    def put(t: torch.Tensor) -> torch.Tensor:
        return t.to(device=device, dtype=dtype)

    return [(int(link[0]), int(link[1]), link[2], put(torch.tensor(link[3:6])),
             put(quat_to_matrix(torch.tensor(link[6:10]))), put(torch.tensor(link[10:13])),
             put(_cross_matrix(torch.tensor(link[13:16])) if int(link[1]) >= 0 else torch.zeros(3, 3)))
            for link in links(chain)]


def contact_features(chain: tuple[float, ...], model_state: torch.Tensor) -> torch.Tensor:
    """``[..., L * B * 4]`` where each link origin of the chain is from each of the ``B`` rows it does not turn (the
    objects): the offset from the object's position ``[3]`` and its length, flattened. What tells a curiosity
    model that the arm is about to touch something, which its flattened joint angles leave it to learn."""
    points = link_positions(chain, model_state)  # [..., L, 3]
    turned = set(joint_rows(chain))
    bodies = [i for i in range(model_state.shape[-2]) if i not in turned]
    objects = model_state[..., bodies, POS]  # [..., B, 3]
    offset = points[..., :, None, :] - objects[..., None, :, :]  # [..., L, B, 3]
    return torch.cat([offset, offset.norm(dim=-1, keepdim=True)], dim=-1).flatten(start_dim=-3)


def contact_feature_count(chain: tuple[float, ...], n_rows: int) -> int:
    """The length of :func:`contact_features` for a state of ``n_rows`` rows."""
    return len(links(chain)) * (n_rows - len(set(joint_rows(chain)))) * 4


PLACE_DT = 0.01
"""Seconds of the joint speeds over which :func:`joint_places` measures how fast a link's middle moves."""


def link_middles(chain: tuple[float, ...], model_state: torch.Tensor) -> torch.Tensor:
    """``[..., J, 3]`` for each hinge of the chain (in link order, :func:`joint_rows`), the middle of the link it
    turns: halfway from its link's origin to the next link's (the end effector's, for the last). The next link in
    chain order is the child of a serial arm's (both scenes' arms are serial; a branching chain would need its
    children named)."""
    points = link_positions(chain, model_state)
    hinged = [k for k, link in enumerate(links(chain)) if int(link[1]) >= 0]
    if hinged and hinged[-1] + 1 >= points.shape[-2]:
        raise ValueError("a kinematic chain's last hinge needs a link after it (the end effector)")
    return 0.5 * (points[..., hinged, :] + points[..., [k + 1 for k in hinged], :])


def joint_places(chain: tuple[float, ...], model_state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Every row's position and velocity ``[..., N, 3]`` for the transformer's relations
    (:attr:`mpcu.learn.model_config.ModelConfig.joint_kinematics`): a body row's own, a joint row's the middle of its
    link (:func:`link_middles`) and that point's velocity (how far it moves in :data:`PLACE_DT` seconds of the joint
    speeds, feature 3 of a joint row, over :data:`PLACE_DT`). Differentiable in the state."""
    rows = joint_rows(chain)
    here = link_middles(chain, model_state)
    ahead = model_state.clone()
    ahead[..., rows, 0] = model_state[..., rows, 0] + PLACE_DT * model_state[..., rows, 3]
    speed = (link_middles(chain, ahead) - here) / PLACE_DT
    pos, vel = model_state[..., 0:3].clone(), model_state[..., 3:6].clone()
    pos[..., rows, :] = here
    vel[..., rows, :] = speed
    return pos, vel
