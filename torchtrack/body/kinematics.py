"""Batched forward kinematics by the product of exponentials, and point Jacobians
(paper eq. 5-8). Conventions: ``torchtrack.body.model``.

For DOF k with rest twist xi_k, the motion of everything below it is
``G_k = G_parent(k) exp(hat(xi_k) theta_k)``; a part moves by the ``G`` of its last DOF.
The world twist of DOF k is ``Ad(G_parent(k)) xi_k`` (eq. 7), and a point x on a part that
descends from k moves with velocity ``w'_k x x + v'_k`` per unit of theta_k (eq. 6).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from torchtrack import kernels
from torchtrack.body.model import NUM_DOFS, PART_INDEX, BodyModel
from torchtrack.body.twists import adjoint_apply, exp_from_terms
from torchtrack.checks import check_shape


@dataclass
class Kinematics:
    """Result of ``forward_kinematics`` for B poses.

    motions: (B, P, 4, 4) rest-to-current rigid motion of each part
    frames:  (B, P, 4, 4) current shape frame of each part (``motions @ rest_frames``)
    joints:  (B, 17, 3) the named joints of ``JOINT_NAMES``
    twists:  (B, 36, 6) world twist of every DOF, (v, w)
    """
    motions: torch.Tensor
    frames: torch.Tensor
    joints: torch.Tensor
    twists: torch.Tensor


def forward_kinematics(model: BodyModel, pose: torch.Tensor) -> Kinematics:
    """pose: (B, 36) -> Kinematics. Level by level over the DOF tree, one batched matmul each.

    This is the reference of the fused CPU kernel ``forward_kinematics`` (``torchtrack.kernels``),
    which runs instead where ``kernels.usable`` says so of the pose and every model tensor it reads."""
    check_shape(pose, ("B", NUM_DOFS), "pose")
    if kernels.usable(pose, model.exp_terms, model.dof_order, model.parent_dof, model.twists, model.part_dof,
                      model.rest_frames, model.joint_part, model.rest_joints):
        return Kinematics(*kernels.forward_kinematics(model, pose))         # one loop on the CPU (torchtrack.kernels)
    B = pose.shape[0]
    xi = model.twists                                         # (36, 6) rest twists
    E = exp_from_terms(model.exp_terms, pose)                 # (B, 36, 4, 4)
    G = torch.empty(B, NUM_DOFS + 1, 4, 4, dtype=pose.dtype, device=pose.device)
    G[:, NUM_DOFS] = torch.eye(4, dtype=pose.dtype, device=pose.device)   # the roots' parent
    for level, up in zip(model.levels, model.level_parents):   # index_select/_copy_: a few ops a level
        prev = G.index_select(1, up).flatten(0, 1)
        G.index_copy_(1, level, torch.bmm(prev, E.index_select(1, level).flatten(0, 1)).view(B, -1, 4, 4))
    parent = G.index_select(1, model.parent_slot)                          # (B, 36, 4, 4)
    G = G[:, :NUM_DOFS]
    motions = G[:, model.part_dof]                                         # (B, P, 4, 4)
    frames = motions @ model.rest_frames
    jm = motions[:, model.joint_part]                                      # (B, 17, 4, 4)
    joints = (jm[..., :3, :3] @ model.rest_joints[None, :, :, None])[..., 0] + jm[..., :3, 3]
    twists = adjoint_apply(parent, xi.expand(B, -1, -1))
    return Kinematics(motions, frames, joints, twists)


def point_jacobian(kin: Kinematics, model: BodyModel, points: torch.Tensor, parts: torch.Tensor,
                   dofs: list[int] | torch.Tensor | None = None) -> torch.Tensor:
    """Velocity of world points per unit change of each DOF (paper eq. 6).

    points: (B, N, 3) current world positions;  parts: (N,) or (B, N) part index of each point;
    dofs: D DOF indices (default all 36)  ->  (B, N, 3, D)
    """
    tw = kin.twists if dofs is None else kin.twists[:, dofs]              # (B, D, 6)
    anc = model.ancestors if dofs is None else model.ancestors[:, dofs]   # (P, D)
    v, w = tw[:, None, :, :3], tw[:, None, :, 3:]                        # (B, 1, D, 3)
    vel = torch.cross(w.expand(-1, points.shape[1], -1, -1), points[:, :, None, :].expand_as(v.expand(
        -1, points.shape[1], -1, -1)), dim=-1) + v                        # (B, N, D, 3)
    mask = anc[parts]                                                     # (N, D) or (B, N, D)
    if mask.dim() == 2:
        mask = mask[None]
    return (vel * mask[..., None].to(vel.dtype)).transpose(-1, -2)


def directional_jacobian(kin: Kinematics, model: BodyModel, points: torch.Tensor, directions: torch.Tensor,
                         parts: torch.Tensor, dofs: list[int] | torch.Tensor) -> torch.Tensor:
    """``directions^T @ point_jacobian`` without forming the (B, N, 3, D) tensor:
    a . (w x x + v) = (x x a) . w + a . v, one matmul of (a, x x a) (B, N, 6) with the twists
    (v, w). The six columns are built from the coordinates one by one, so coordinate-first
    inputs (the tracker's (3, ...) arrays seen as (B, N, 3)) are read contiguously.

    points, directions: (B, N, 3), any strides;  parts: (N,);  dofs: D DOF indices  ->  (B, N, D)
    """
    px, py, pz = points.unbind(-1)
    ax, ay, az = directions.unbind(-1)
    a = torch.stack([ax, ay, az, py * az - pz * ay, pz * ax - px * az, px * ay - py * ax], -1)   # (B, N, 6)
    rows = a @ kin.twists[:, dofs].transpose(1, 2)                                # (B, N, D)
    return rows.mul_(model.ancestors[:, dofs][parts].to(rows.dtype))


SOLE_PARTS = ("l_foot", "l_foot", "r_foot", "r_foot")


def sole_points(model: BodyModel, kin: Kinematics) -> torch.Tensor:
    """The heel and toe ends of each sole: the lowest points of the feet's end ellipses when the
    foot is level (a foot's shape-frame x axis points down). -> (B, 4, 3), in ``SOLE_PARTS`` order."""
    out = []
    for name in ("l_foot", "r_foot"):
        p = PART_INDEX[name]
        h, a, _, m = model.part_params[p]
        F = kin.frames[:, p]
        o, x, z = F[:, :3, 3], F[:, :3, 0], F[:, :3, 2]
        out += [o + a * x, o + h * z + m * a * x]
    return torch.stack(out, 1)
