"""A staged Gauss-Newton step, for DOF sets with ``stages`` (``body``; see ``body.model.DofSet``).

Tracking the arms and feet in one Gauss-Newton system with the legs lets their edgels pull
the legs: an arm swinging in front of the torso in a side view, or a foot's shadow, moves the
whole chain through the root and the hips. Here every iteration linearizes the whole body once
(``Tracker.linearize``: contours, edge search and ambiguity weights of all parts, so the trunk's
edgels next to an arm and an arm's next to the trunk are down-weighted, §4.4) and then solves
the stages in order, each a batched damped Gauss-Newton step with limit penalties on its own
DOFs from its own parts' rows only: the trunk and legs first, then the head, arms and feet given
them, their targets moved by what the trunk's step predicts for them (``J_trunk delta``, a block
Gauss-Seidel step). The later stages' rows never reach the earlier stages' DOFs.

Each stage's system comes from one product over all the set's columns, its parts' rows weighted
(``F_s = J^T W_s J``, (D + 1) x (D + 1) with the target as the last column): its own block and,
for the moved targets, the blocks against the earlier stages' columns. The rows and targets are
scaled by sqrt(w) once and each stage's rows gathered (``stage_rows``, fixed per level), so a
stage's product runs over its own rows only. That is the reference (``Tracker.normal_systems``);
the fused CPU kernel ``normal_systems`` sums each stage's system from the samples without
forming rows, and ``solve_stages`` here (kernel ``solve_stages``) solves the stages one after
the other (``torchtrack.kernels``). ``Tracker.step`` takes this step for every DOF set, an
unstaged one being a single stage of all its DOFs.
"""
from __future__ import annotations

import torch

from torchtrack import kernels
from torchtrack.body.model import PART_NAMES, DofSet
from torchtrack.fit.solver import damped_step, with_prior


def stage_blocks(dofset: DofSet, device) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per stage of ``dofset`` (an unstaged set is one stage of all its DOFs and parts): its
    columns among the set's DOFs (D_s,) and which parts' rows it solves from, (P,) bool over
    ``PART_NAMES``."""
    parts = torch.arange(len(PART_NAMES), device=device)
    stages = dofset.stages or (dofset,)
    return [(torch.tensor([dofset.dofs.index(d) for d in stage.dofs], device=device),
             torch.isin(parts, torch.tensor(stage.part_indices, device=device))) for stage in stages]


def stage_rows(blocks: list, part: torch.Tensor, repeats: int) -> list[torch.Tensor]:
    """Per stage of ``blocks`` (``stage_blocks``), which of a level's M residual rows come from
    its parts: (M_s,) indices. part: (N,) the part of each sample;  repeats: M // N (the views,
    twice for the two-row residual: rows run over the samples once per view and row kind)."""
    N = len(part)
    offsets = torch.arange(repeats, device=part.device)[:, None] * N
    return [(offsets + in_stage[part].nonzero()[:, 0]).flatten() for _, in_stage in blocks]


def solve_stages(F: torch.Tensor, theta: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, columns: list,
                 stiffness: float, damping: float, prior: torch.Tensor | None = None) -> torch.Tensor:
    """One Gauss-Newton iteration's step, stage after stage (module docstring; one stage of all
    columns for an unstaged set): each a damped step with limit penalties
    (``solver.damped_step``) on its own columns from its own system, its target moved by the
    earlier stages' steps, the pose prior (``solver.with_prior``) added to every system first.
    What follows is the reference; the fused kernel runs instead where ``kernels.usable`` says
    so of every tensor argument.

    F: (B, St, D + 1, D + 1) each stage's normal equations over all D columns and the target
    (``Tracker.normal_systems``);  theta: (B, D);  lower, upper: (D,);  columns: St index
    tensors (D_s,) into the D columns;  prior: (D,) the prior's weights (``solver.pose_prior``)
    or None  ->  delta (B, D), 0 in no stage's columns"""
    if prior is not None:
        F = with_prior(F, theta, prior)
    if kernels.usable(F, theta, lower, upper, *columns):
        return kernels.solve_stages(F, theta, lower, upper, columns, stiffness, damping)
    D = theta.shape[1]
    delta = torch.zeros_like(theta)
    done = []                                                                  # (columns, step) of earlier stages
    for s, cols in enumerate(columns):
        # the stage's system over all D columns from its parts' rows: H_s and, for the targets
        # moved by the earlier stages' steps (t - J_r d_r), the cross blocks H_s[cols, cols_r]
        Fs = F[:, s, :D].index_select(1, cols)                                # (B, D_s, D + 1)
        g = Fs[..., D]
        for c, d in done:
            g = g - (Fs.index_select(2, c) @ d[..., None])[..., 0]
        d = damped_step(Fs.index_select(2, cols), g, theta[:, cols], lower[cols], upper[cols], stiffness, damping)
        delta[:, cols] = d
        done.append((cols, d))
    return delta
