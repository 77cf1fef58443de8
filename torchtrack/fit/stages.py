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
step at one hypothesis, 47-58 -> 45-51 ms at 16, dev_walk1 full size), and that product runs
over the stage's own rows only: the rows and targets are scaled by sqrt(w) once and each
stage's rows gathered (``stage_rows``, fixed per level), instead of weighting all rows once per
stage and multiplying all of them (whole fits of dev_walk1 frame 1 from ground truth, 4 views,
alternated, medians of 5, three runs: 1.05-1.20x at one hypothesis, 1.22-1.41x at 16, 1.11-1.26x at 64;
poses equal to 2e-6 at one hypothesis; of 64 random hypotheses 9 moved by more than 1e-4, up to
3e-3 rad, float32 rounding in poorly seen directions; dev_walk1's whole track the same to the digit).
That is the reference (``Tracker.normal_systems``); on the CPU one fused loop sums each
stage's system from the samples without forming rows, per part over its own columns, and
``solve_stages`` solves the stages in one more (``torchtrack.kernels``). ``Tracker.step`` takes
this step for every DOF set, an unstaged one being a single stage of all its DOFs.

Fitting the stages one after the other, each a whole coarse-to-fine fit, gave the same
accuracy on dev_walk1 frames 0-59 (ankle 1.29 px, elbows 41 mm, wrists 54 mm) for twice the
Gauss-Newton steps (2.3x ``gait``'s fit time against 1.6-1.7x).
"""
from __future__ import annotations

import torch

from torchtrack import kernels
from torchtrack.body.model import PART_NAMES, DofSet
from torchtrack.fit.solver import damped_step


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
                 stiffness: float, damping: float) -> torch.Tensor:
    """One Gauss-Newton iteration's step, stage after stage (module docstring; one stage of all
    columns for an unstaged set): each a damped step with limit penalties
    (``solver.damped_step``) on its own columns from its own system, its target moved by the
    earlier stages' steps. On the CPU one fused loop (``torchtrack.kernels``); what follows is
    the reference.

    F: (B, St, D + 1, D + 1) each stage's normal equations over all D columns and the target
    (``Tracker.normal_systems``);  theta: (B, D);  lower, upper: (D,);  columns: St index
    tensors (D_s,) into the D columns  ->  delta (B, D), 0 in no stage's columns"""
    if kernels.usable(F, theta, lower, upper):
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
