"""Exponential twists (paper §4.2, eq. 2-8), batched.

Convention, stated once for the package: a twist is ``xi = (v, w)`` with the linear part
first, as in the paper's eq. 2; ``w`` is a unit axis for a revolute joint (``v = -w x q``
with ``q`` a point on the axis) and zero for a prismatic one (``v`` the unit direction).
Homogeneous transforms are ``(..., 4, 4)`` and act on column vectors.
"""
from __future__ import annotations

import torch


def hat(w: torch.Tensor) -> torch.Tensor:
    """Skew matrix of a vector: ``hat(w) @ x == cross(w, x)``.

    w: (..., 3) -> (..., 3, 3)
    """
    z = torch.zeros_like(w[..., 0])
    wx, wy, wz = w.unbind(-1)
    return torch.stack(
        [torch.stack([z, -wz, wy], -1), torch.stack([wz, z, -wx], -1), torch.stack([-wy, wx, z], -1)], -2
    )


def twist_hat(xi: torch.Tensor) -> torch.Tensor:
    """The 4x4 matrix of a twist (paper eq. 4).

    xi: (..., 6) as (v, w) -> (..., 4, 4)
    """
    top = torch.cat([hat(xi[..., 3:]), xi[..., :3, None]], -1)
    return torch.cat([top, torch.zeros_like(top[..., :1, :])], -2)


def exp_terms(xi: torch.Tensor) -> torch.Tensor:
    """The pose-independent parts of ``exp(hat(xi) theta)``, so that (Murray, Li & Sastry eq.
    2.36, with R = Rodrigues(w, theta) and p = (I - R)(w x v) + w w^T v theta)

        exp(hat(xi) theta) = I + sin(theta) T[0] + (1 - cos(theta)) T[1] + theta T[2]

    T[0] = [hat(w) | -hat(w)(w x v)], T[1] = [hat(w)^2 | -hat(w)^2 (w x v)], T[2] = [0 | w w^T v]
    (bottom rows zero); for a prismatic twist (w = 0) T[2] = [0 | v].

    xi: (..., 6) with |w| in {0, 1} -> T: (3, ..., 4, 4)"""
    v, w = xi[..., :3], xi[..., 3:]
    W = hat(w)
    W2 = W @ W
    wv = torch.cross(w, v, dim=-1)[..., None]
    is_prismatic = (w.abs().sum(-1, keepdim=True) == 0)
    lin = torch.where(is_prismatic, v, w * (w * v).sum(-1, keepdim=True))[..., None]
    T = torch.zeros(3, *xi.shape[:-1], 4, 4, dtype=xi.dtype, device=xi.device)
    T[0, ..., :3, :3], T[0, ..., :3, 3:] = W, -(W @ wv)
    T[1, ..., :3, :3], T[1, ..., :3, 3:] = W2, -(W2 @ wv)
    T[2, ..., :3, 3:] = lin
    return T


def exp_from_terms(T: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """``exp(hat(xi) theta)`` from ``exp_terms(xi)``: T (3, ..., 4, 4);  theta (...) broadcast
    against T's "..." -> (..., 4, 4)"""
    th = theta[..., None, None]
    eye = torch.eye(4, dtype=T.dtype, device=T.device)
    return eye + torch.sin(th) * T[0] + (1 - torch.cos(th)) * T[1] + th * T[2]


def twist_exp(xi: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """``exp(hat(xi) * theta)`` for unit-axis revolute twists and unit prismatic twists
    (closed form, ``exp_terms``). xi: (..., 6) with |w| in {0, 1};  theta: (...) -> (..., 4, 4)"""
    return exp_from_terms(exp_terms(xi), theta)


def adjoint_apply(g: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
    """Apply the adjoint of a transform to a twist (paper eq. 8): ``Ad(g) xi``.

    With g = (R, p): v' = R v + p x (R w), w' = R w.

    g: (..., 4, 4);  xi: (..., 6) -> (..., 6)
    """
    R, p = g[..., :3, :3], g[..., :3, 3]
    Rw = (R @ xi[..., 3:, None])[..., 0]
    Rv = (R @ xi[..., :3, None])[..., 0]
    return torch.cat([Rv + torch.cross(p, Rw, dim=-1), Rw], -1)


def revolute_twist(axis: torch.Tensor, point: torch.Tensor) -> torch.Tensor:
    """Twist of a revolute joint about unit ``axis`` through ``point`` (paper eq. 3).

    axis, point: (..., 3) -> (..., 6)
    """
    return torch.cat([-torch.cross(axis, point, dim=-1), axis], -1)


def prismatic_twist(direction: torch.Tensor) -> torch.Tensor:
    """Twist of a prismatic joint along unit ``direction``. (..., 3) -> (..., 6)"""
    return torch.cat([direction, torch.zeros_like(direction)], -1)
