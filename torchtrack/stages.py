"""A staged Gauss-Newton step, for DOF sets with ``stages`` (``body``; see ``body.model.DofSet``).

Tracking the arms and feet in one Gauss-Newton system with the legs lets their edgels pull
the legs: an arm swinging in front of the torso in a side view, or a foot's shadow, moves the
whole chain through the root and the hips (the 26 DOFs of ``body`` fitted jointly tracked
dev_walk1's ankles at 4.9 px against 1.5 px staged, 3.7 px with the later stages' rows
weighted 0.3; ``--dof full`` 5.2 px). Here every iteration linearizes the whole body once (``Tracker.linearize``:
contours, edge search and ambiguity weights of all parts, so the trunk's edgels next to an
arm and an arm's next to the trunk are down-weighted, §4.4) and then solves the stages in
order, each a batched damped Gauss-Newton step with limit penalties on its own DOFs from
its own parts' rows only: the trunk and legs first, then the head, arms and feet given
them, their targets moved by what the trunk's step predicts for them (``J_trunk delta``, a
block Gauss-Seidel step). The later stages' rows never reach the earlier stages' DOFs. Each
stage's system comes from one product over all the set's columns, its parts' rows weighted
(``F_s = J^T W_s J``): its own block and, for the moved targets, the blocks against the
earlier stages' columns (no column gathers of the rows: the solve 6.6-8.0 -> 4.1-4.7 ms per
step at one hypothesis, 47-58 -> 45-51 ms at 16, dev_walk1 full size).
``Tracker`` takes this step for any DOF set with stages (``Tracker.blocks``).

Fitting the stages one after the other, each a whole coarse-to-fine fit, gave the same
accuracy on dev_walk1 frames 0-59 (ankle 1.29 px, elbows 41 mm, wrists 54 mm) for twice the
Gauss-Newton steps (2.3x ``gait``'s fit time against 1.6-1.7x).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from .body.model import PART_NAMES, DofSet
from .solver import compute_delta, limit_penalty

if TYPE_CHECKING:
    from .tracker import Tracker, _Level


def stage_blocks(dofset: DofSet, device) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per stage of ``dofset`` (none for an unstaged set): its columns among the set's DOFs
    (D_s,) and which parts' rows it solves from, (P,) bool over ``PART_NAMES``."""
    parts = torch.arange(len(PART_NAMES), device=device)
    return [(torch.tensor([dofset.dofs.index(d) for d in stage.dofs], device=device),
             torch.isin(parts, torch.tensor(stage.part_indices, device=device))) for stage in dofset.stages]


def staged_step(tracker: "Tracker", pose: torch.Tensor, masks: torch.Tensor, level: "_Level",
                origin: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """One staged Gauss-Newton iteration at one level (module docstring) over
    ``tracker.blocks``. pose: (B, 29);  masks: (V, h, w) or (S, V, h, w), crops at ``origin``
    (``Tracker.linearize``) -> new pose (B, 29), edgels used per hypothesis and view (B, V)."""
    lin = tracker.linearize(pose, masks, level, origin)
    part = level.samples.part.to(pose.device)
    part = part.repeat(lin.rows.shape[1] // len(part))                         # (M,) the part of each row
    theta = pose[:, tracker.dofs]
    lo, hi = tracker.limits
    delta = torch.zeros_like(theta)
    done = []                                                                  # (columns, step) of earlier stages
    for cols, in_stage in tracker.blocks:
        # the stage's normal equations over all D columns from its parts' rows: H_s and, for the
        # targets moved by the earlier stages' steps (t - J_r d_r), the cross blocks H_s[cols, cols_r]
        Ws = lin.rows * (lin.weight * in_stage[part].to(lin.weight.dtype))[..., None]   # (B, M, D): one pass
        F = Ws.transpose(1, 2) @ lin.rows                                       # (B, D, D)
        g = (Ws.transpose(1, 2) @ lin.target[..., None])[:, cols, 0]
        for c, d in done:
            g = g - (F[:, cols][:, :, c] @ d[..., None])[..., 0]
        H = F[:, cols][:, :, cols]
        mu, gp = limit_penalty(theta[:, cols], lo[cols], hi[cols], H, tracker.config.limit_stiffness)
        d = compute_delta(H + torch.diag_embed(mu), g + gp, tracker.config.damping)
        delta[:, cols] = d
        done.append((cols, d))
    pose = pose.clone()
    pose[:, tracker.dofs] = theta + delta
    return pose, lin.used
