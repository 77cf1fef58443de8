"""Batched damped Gauss-Newton step with joint-angle limit penalties (paper §4.3, §4.5).

The linearized problem of each hypothesis is ``min_D  sum_i w_i (J_i D - d_i)^2`` (eq. 9-11,
with d the displacement to the found edge) plus, for every angle outside its limits, the
penalty ``mu (theta + D - limit)^2`` (paper §4.5: proportional to the square of the
violation). Its normal equations ``(J^T W J + P + lambda diag + eps I) D = J^T W d - P v``
are solved for all B hypotheses at once by Cholesky; a hypothesis whose factorization fails
is retried with 100x the damping, and one with no data comes out with D = 0.

A pose prior (``pose_prior``, ``with_prior``) pulls the bending body's lumbar angles towards 0,
the upright trunk: ``p (theta + D)^2`` with ``p = LUMBAR_PRIOR (H_kk + 1)``, scaled to the data
term like the limit penalty, so the trunk bends where its silhouettes ask and otherwise stays
the paper's rigid torso (the bend and the root's orientation explain a stooped trunk alike).
The articulated body's clavicle angles are pulled the same way (``GIRDLE_PRIOR``): a shoulder's
elevation and the arm's abduction explain a raised arm alike. The same pull towards another
target, each hypothesis' start, holds the legs of hypotheses carried through time to their own
reading at the coarse levels (``Tracker.fit``'s ``motion``).
"""
from __future__ import annotations

import torch

from torchtrack import kernels
from torchtrack.body.model import GIRDLE_DOFS, LUMBAR_DOFS

#: The lumbar angles' pull towards 0 relative to the data term's stiffness on each (``pose_prior``).
#: Measured (experiments/bending_trunk.md): 0.001 follows bent synthetic trunks but lets rigid and real
#: ones drift (the bend is nearly degenerate with the root's pitch and the hips); 0.1 keeps those.
LUMBAR_PRIOR = 0.1
#: The clavicle angles' pull towards 0, as ``LUMBAR_PRIOR``.
GIRDLE_PRIOR = 0.1


def pose_prior(dofs: tuple, dtype=torch.float32, device="cpu") -> torch.Tensor | None:
    """The prior's weight of each of the DOFs named ``dofs`` (``LUMBAR_PRIOR`` for the lumbar
    angles, ``GIRDLE_PRIOR`` for the clavicles', 0 for the others): (D,), or None when no DOF
    has one."""
    weights = {**dict.fromkeys(LUMBAR_DOFS, LUMBAR_PRIOR), **dict.fromkeys(GIRDLE_DOFS, GIRDLE_PRIOR)}
    if not set(dofs) & set(weights):
        return None
    return torch.tensor([weights.get(d, 0.0) for d in dofs], dtype=dtype, device=device)


def prior_pull(prior: torch.Tensor, diagonal: torch.Tensor) -> torch.Tensor:
    """The prior's stiffness on each of its DOFs, scaled to the data term's (module docstring):
    ``prior (H_kk + 1)``. prior, diagonal: (..., n) the weights and the normal matrix's diagonal
    on those DOFs -> (..., n)"""
    return prior * (diagonal + 1)


def with_prior(F: torch.Tensor, theta: torch.Tensor, prior: torch.Tensor,
               target: torch.Tensor | None = None) -> torch.Tensor:
    """Normal systems with the pull of ``prior`` towards ``target`` (None: 0) added (module docstring).

    F: (B, St, D + 1, D + 1) each stage's ``J^T W J`` with the target as the last column;
    theta: (B, D);  prior: (D,) weights;  target: (B, D) or None  ->  a new F, (B, St, D + 1, D + 1)"""
    D = theta.shape[1]
    cols = prior.nonzero()[:, 0]
    F = F.clone()
    p = prior_pull(prior[cols], F[:, :, cols, cols])                    # (B, St, n)
    F[:, :, cols, cols] += p
    away = theta[:, cols] if target is None else theta[:, cols] - target[:, cols]
    F[:, :, cols, D] -= p * away[:, None]
    return F


def normal_equations(J: torch.Tensor, d: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """J: (B, M, D) rows;  d: (B, M) targets;  w: (B, M) weights -> H (B, D, D), g (B, D)."""
    Jw = J * w[..., None]
    return Jw.transpose(1, 2) @ J, (Jw * d[..., None]).sum(1)


def limit_penalty(theta: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, H: torch.Tensor,
                  stiffness: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Quadratic penalty on limit violations, scaled to the data term so it binds at any scale.

    theta: (B, D) current values;  lower, upper: (D,);  H: (B, D, D) data term
    -> diagonal added to H (B, D) and term added to g (B, D)
    """
    violation = torch.where(theta > upper, theta - upper, torch.where(theta < lower, theta - lower,
                                                                      torch.zeros_like(theta)))
    mu = stiffness * (torch.diagonal(H, dim1=1, dim2=2) + 1.0) * (violation != 0)
    return mu, -mu * violation


def compute_delta(H: torch.Tensor, g: torch.Tensor, damping: float = 1e-2, ridge: float = 1e-9) -> torch.Tensor:
    """Solve ``(H + damping diag(H) + ridge (1 + mean diag) I) D = g``.

    H: (B, D, D);  g: (B, D)  ->  D: (B, D). Never NaN: failed factorizations are retried with
    stronger damping and give D = 0 if that fails too.
    """
    diag = torch.diagonal(H, dim1=1, dim2=2)
    eye = torch.eye(H.shape[-1], dtype=H.dtype, device=H.device)
    base = ridge * (1 + diag.mean(-1))[:, None, None] * eye
    delta = torch.zeros_like(g)
    todo = torch.ones(H.shape[0], dtype=torch.bool, device=H.device)
    for lam in (damping, 100 * damping):
        A = H + torch.diag_embed(lam * diag) + base
        L, info = torch.linalg.cholesky_ex(A)
        ok = (info == 0) & todo
        sol = torch.cholesky_solve(g[..., None], torch.where(ok[:, None, None], L, eye))[..., 0]
        delta = torch.where(ok[:, None], sol, delta)
        todo = todo & ~ok
        if not bool(todo.any()):
            break
    return torch.nan_to_num(delta, nan=0.0, posinf=0.0, neginf=0.0)


def damped_step(H: torch.Tensor, g: torch.Tensor, theta: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor,
                stiffness: float, damping: float = 1e-2, ridge: float = 1e-9) -> torch.Tensor:
    """The step of one damped Gauss-Newton iteration with limit penalties: ``limit_penalty``
    added to the system, then ``compute_delta`` (on the CPU one fused loop, ``torchtrack.kernels``).

    H: (B, D, D), g: (B, D) the data term's normal equations;  theta: (B, D);  lower, upper: (D,)
    -> D: (B, D)"""
    if kernels.usable(H, g, theta, lower, upper):
        return kernels.damped_step(H, g, theta, lower, upper, stiffness, damping, ridge)
    mu, gp = limit_penalty(theta, lower, upper, H, stiffness)
    return compute_delta(H + torch.diag_embed(mu), g + gp, damping, ridge)
