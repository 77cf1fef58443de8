"""Calibrated cameras, batched over views: projection with lens distortion and its Jacobian,
and the scale pyramid (file formats: ``torchtrack.formats``).

Convention (stated once): OpenCV pinhole. ``x_cam = R @ X_world + T``; normalized
``(x, y) = x_cam[:2] / x_cam[2]``; distortion ``(k1, k2, p1, p2, k3)`` as OpenCV applies it;
pixels ``(u, v) = K @ (x_d, y_d, 1)`` with v down and integer pixel centres. A pyramid level
of factor f (0.5, 0.25, ...) maps pixel centres as ``u' = (u + 0.5) f - 0.5``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from .checks import InputError


def matvec(M: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``M @ x`` for small matrices, broadcast: M (..., R, C), x (..., C) -> (..., R).
    Column by column, multiply and add: torch's batched matmul on millions of 2x2/3x3
    matrices (after broadcasting copies) and its sums over a size-3 axis were the largest
    costs of the contour step."""
    out = M[..., 0] * x[..., None, 0]
    for c in range(1, M.shape[-1]):
        out = out + M[..., c] * x[..., None, c]
    return out


def matmul_small(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """``A @ B`` for small matrices, broadcast: A (..., R, K), B (..., K, C) -> (..., R, C)."""
    out = A[..., :, 0, None] * B[..., None, 0, :]
    for k in range(1, A.shape[-1]):
        out = out + A[..., :, k, None] * B[..., None, k, :]
    return out


def distort(xy: torch.Tensor, dist: torch.Tensor, jacobian: bool = True):
    """OpenCV's radial-tangential distortion of normalized points and its Jacobian.

    xy: (..., V, N, 2);  dist: (V, 5) as (k1, k2, p1, p2, k3)
    -> distorted (..., V, N, 2) and, with ``jacobian``, d(distorted)/d(xy) (..., V, N, 2, 2)
    """
    k1, k2, p1, p2, k3 = (dist[:, i, None] for i in range(5))           # each (V, 1)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dr = k1 + r2 * (2 * k2 + 3 * k3 * r2)                                # d radial / d r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    if not jacobian:
        return torch.stack([xd, yd], -1)
    jxx = radial + 2 * x * x * dr + 2 * p1 * y + 6 * p2 * x
    jxy = 2 * x * y * dr + 2 * p1 * x + 2 * p2 * y
    jyx = 2 * x * y * dr + 2 * p1 * x + 2 * p2 * y
    jyy = radial + 2 * y * y * dr + 6 * p1 * y + 2 * p2 * x
    J = torch.stack([torch.stack([jxx, jxy], -1), torch.stack([jyx, jyy], -1)], -2)
    return torch.stack([xd, yd], -1), J


@dataclass
class Cameras:
    """V calibrated views.

    names: V view names;  K: (V, 3, 3);  dist: (V, 5);  R: (V, 3, 3);  T: (V, 3);
    sizes: (V, 2) integer image size as (height, width)
    """
    names: list
    K: torch.Tensor
    dist: torch.Tensor
    R: torch.Tensor
    T: torch.Tensor
    sizes: torch.Tensor

    def __len__(self) -> int:
        return len(self.names)

    @property
    def centers(self) -> torch.Tensor:
        """Camera centres in world coordinates: (V, 3)."""
        return -(self.R.transpose(-1, -2) @ self.T[..., None])[..., 0]

    def pixels_per_metre(self, point: torch.Tensor) -> float:
        """Image scale at a world point (3,): the largest focal length / distance over the views
        (what sets the contour sample density)."""
        dist = (self.centers - point.to(self.K)).norm(dim=-1)
        return float((self.K[:, 0, 0] / dist).max())

    def to(self, dtype=None, device=None) -> "Cameras":
        f = dict(dtype=dtype or self.K.dtype, device=device or self.K.device)
        return Cameras(list(self.names), self.K.to(**f), self.dist.to(**f), self.R.to(**f), self.T.to(**f),
                       self.sizes.to(device=f["device"]))

    def select(self, names: list[str]) -> "Cameras":
        """The cameras of the given view names, in that order."""
        missing = [n for n in names if n not in self.names]
        if missing:
            raise InputError(f"views {', '.join(missing)} are not in the calibration (it has {', '.join(self.names)})")
        idx = [self.names.index(n) for n in names]
        return Cameras(list(names), self.K[idx], self.dist[idx], self.R[idx], self.T[idx], self.sizes[idx])

    def scaled(self, factor: float) -> "Cameras":
        """The cameras of a pyramid level that resizes the images by ``factor``."""
        K = self.K.clone()
        K[:, :2, :2] *= factor
        K[:, :2, 2] = (K[:, :2, 2] + 0.5) * factor - 0.5
        sizes = torch.floor(self.sizes.double() * factor).to(self.sizes.dtype)  # as the pyramid crops
        return Cameras(list(self.names), K, self.dist, self.R, self.T, sizes)

    def project(self, points: torch.Tensor) -> torch.Tensor:
        """Project world points into every view.

        points: (..., V, N, 3), one set per view, or (..., 1, N, 3), shared by all views
        -> uv (..., V, N, 2). Points at or behind a camera are clamped to 1 mm in front of it.
        """
        return self._project(points, jacobian=False)

    def project_with_jacobian(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``project`` and its Jacobian: points (..., V or 1, N, 3) -> uv (..., V, N, 2) and
        d(uv)/d(points) (..., V, N, 2, 3)."""
        return self._project(points, jacobian=True)

    def _project(self, points: torch.Tensor, jacobian: bool):
        if points.dim() < 3 or points.shape[-3] not in (1, len(self)) or points.shape[-1] != 3:
            raise ValueError(f"points: expected shape (..., {len(self)} or 1, N, 3), got {tuple(points.shape)}")
        R, T = self.R[:, None], self.T[:, None]                                # (V, 1, 3, 3), (V, 1, 3)
        xc = matvec(R, points) + T                                             # (..., V, N, 3)
        z = xc[..., 2].clamp(min=1e-3)
        xy = xc[..., :2] / z[..., None]
        K2, c = self.K[:, None, :2, :2], self.K[:, None, :2, 2]               # (V, 1, 2, 2), (V, 1, 2)
        if not jacobian:
            return matvec(K2, distort(xy, self.dist, jacobian=False)) + c
        xyd, Jd = distort(xy, self.dist)
        inv = (1 / z)[..., None]
        r0, r1, r2 = R[..., 0, :], R[..., 1, :], R[..., 2, :]                  # rows, (V, 1, 3)
        JnR = torch.stack([(r0 - xy[..., :1] * r2) * inv, (r1 - xy[..., 1:] * r2) * inv], -2)  # d(xy)/dX
        return matvec(K2, xyd) + c, matmul_small(matmul_small(K2, Jd), JnR)

    def project_known(self, points: torch.Tensor) -> torch.Tensor:
        """Project points that may be unknown: (F, M, 3) world, NaN where unknown
        -> (F, V, M, 2) pixels, NaN where the point is unknown."""
        uv = self.project(points[:, None].nan_to_num().to(self.K))
        return torch.where(torch.isfinite(points).all(-1)[:, None, :, None], uv, torch.nan)

    # ---- I/O (the formats live in torchtrack.formats) --------------------------------------

    @staticmethod
    def load(intri: str | Path, extri: str | Path, image_sizes: dict | None = None,
             dtype=torch.float32) -> "Cameras":
        """Read EasyMocap ``intri.yml``/``extri.yml`` (``torchtrack.formats.easymocap``)."""
        from .formats.easymocap import read_easymocap
        return read_easymocap(intri, extri, image_sizes, dtype)

    def save(self, intri: str | Path, extri: str | Path) -> None:
        """Write EasyMocap ``intri.yml``/``extri.yml`` (``torchtrack.formats.easymocap``)."""
        from .formats.easymocap import write_easymocap
        write_easymocap(self, intri, extri)
