"""Calibrated cameras, batched over views: projection with lens distortion and its Jacobian,
and the scale pyramid (file formats: ``torchtrack.io.calibration``).

Convention (stated once): OpenCV pinhole. ``x_cam = R @ X_world + T``; normalized
``(x, y) = x_cam[:2] / x_cam[2]``; distortion ``(k1, k2, p1, p2, k3)`` as OpenCV applies it;
pixels ``(u, v) = K @ (x_d, y_d, 1)`` with v down and integer pixel centres. A pyramid level
of factor f (0.5, 0.25, ...) maps pixel centres as ``u' = (u + 0.5) f - 0.5``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from torchtrack.checks import InputError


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


def distort(x: torch.Tensor, y: torch.Tensor, dist: torch.Tensor, jacobian: bool = True):
    """OpenCV's radial-tangential distortion of normalized points and its Jacobian, on the
    coordinates apart (contiguous arrays; elementwise work on a size-2 axis is slow in torch).

    x, y: (..., V, N);  dist: (V, 5) as (k1, k2, p1, p2, k3)  ->  distorted (2, ..., V, N) and,
    with ``jacobian``, d(distorted)/d(x, y) as (2, 2, ..., V, N) (row, column first)
    """
    k1, k2, k3, p1, p2, p1_2, p2_2, p1_6, p2_6, k2_2, k3_3 = (dist @ _DISTORTION_TERMS.to(dist)).T[..., None]  # (V, 1)
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    radial = torch.addcmul(torch.ones_like(r2), r2, torch.addcmul(k1, r2, torch.addcmul(k2, r2, k3)))
    xd = torch.addcmul(torch.addcmul(x * radial, p1_2, xy), p2, torch.add(r2, xx, alpha=2))
    yd = torch.addcmul(torch.addcmul(y * radial, p2_2, xy), p1, torch.add(r2, yy, alpha=2))
    if not jacobian:
        return torch.stack([xd, yd])
    dr = torch.addcmul(k1, r2, torch.addcmul(k2_2, r2, k3_3))            # d radial / d r2
    jxx = torch.addcmul(torch.addcmul(torch.add(radial, xx * dr, alpha=2), p1_2, y), p2_6, x)
    jxy = torch.addcmul(torch.addcmul(2 * xy * dr, p1_2, x), p2_2, y)     # = jyx
    jyy = torch.addcmul(torch.addcmul(torch.add(radial, yy * dr, alpha=2), p1_6, y), p2_2, x)
    return torch.stack([xd, yd]), torch.stack([jxx, jxy, jxy, jyy]).unflatten(0, (2, 2))


#: (k1, k2, p1, p2, k3) -> the terms ``distort`` uses: k1, k2, k3, p1, p2, 2 p1, 2 p2, 6 p1, 6 p2, 2 k2, 3 k3
_DISTORTION_TERMS = torch.tensor([[1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
                                  [0, 1, 0, 0, 0, 0, 0, 0, 0, 2, 0],
                                  [0, 0, 0, 1, 0, 2, 0, 6, 0, 0, 0],
                                  [0, 0, 0, 0, 1, 0, 2, 0, 6, 0, 0],
                                  [0, 0, 1, 0, 0, 0, 0, 0, 0, 0, 3]], dtype=torch.float64)


@dataclass
class PixelJacobian:
    """d(uv)/d(x_cam) of projected points, kept factored: ``M @ Jn`` with ``M = K2 @ Jd`` (the
    intrinsics' 2x2 times the distortion's Jacobian) and ``Jn = [I | -xy] / z`` the pinhole's,
    so that it is applied to vectors without forming (..., 2, 3) matrices.

    M: (2, 2, ..., V, N);  xy: (2, ..., V, N) normalized coordinates;  inv_z: (..., V, N)
    """
    M: torch.Tensor
    xy: torch.Tensor
    inv_z: torch.Tensor

    def apply(self, vec: torch.Tensor) -> torch.Tensor:
        """Image velocity of camera-frame vectors: vec (3, ..., V, N) -> (2, ..., V, N)."""
        e = (vec[:2] - self.xy * vec[2]) * self.inv_z
        return self.M[:, 0] * e[0] + self.M[:, 1] * e[1]

    def apply_transposed(self, n: torch.Tensor) -> torch.Tensor:
        """``J^T n``: n (2, ..., V, N) -> camera-frame vectors (3, ..., V, N)."""
        m = (self.M[0] * n[0] + self.M[1] * n[1]) * self.inv_z
        return torch.cat([m, -(m * self.xy).sum(0, keepdim=True)])

    def matrix(self, R: torch.Tensor) -> torch.Tensor:
        """The full Jacobian for world points, ``d(uv)/d(x_cam) @ R``: R (V, 1, 3, 3)
        -> (..., V, N, 2, 3)."""
        m0, m1 = self.M[:, 0], self.M[:, 1]                                # columns (2, ..., V, N)
        Jc = torch.stack([m0, m1, -(m0 * self.xy[0] + m1 * self.xy[1])], 1) * self.inv_z    # (2, 3, ..., V, N)
        return matmul_small(Jc.movedim((0, 1), (-2, -1)), R)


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
        R = self.R[:, None]                                                    # (V, 1, 3, 3)
        xc = (matvec(R, points) + self.T[:, None]).movedim(-1, 0)              # (3, ..., V, N)
        if not jacobian:
            return self.project_camera_frame(xc, jacobian=False).movedim(0, -1)
        uv, dj = self.project_camera_frame(xc)
        return uv.movedim(0, -1), dj.matrix(R)

    def project_camera_frame(self, xc: torch.Tensor, jacobian: bool = True):
        """Project camera-frame points, coordinates first: xc (3, ..., V, N) (x_cam of view v)
        -> uv (2, ..., V, N) and, with ``jacobian``, d(uv)/d(x_cam) as a ``PixelJacobian``.
        Points at or behind a camera are clamped to 1 mm in front of it."""
        inv_z = 1 / xc[2].clamp(min=1e-3)
        xy = xc[:2] * inv_z
        lead = [1] * (xc.dim() - 3)                                            # the "..." axes
        K = self.K.movedim((1, 2), (0, 1))[:, :, :, None]                      # (3, 3, V, 1)
        K2 = K[:2, :2].reshape(2, 2, *lead, len(self), 1)                      # (2, 2, ..., V, 1)
        c = K[:2, 2].reshape(2, *lead, len(self), 1)
        if not jacobian:
            d = distort(xy[0], xy[1], self.dist, jacobian=False)
            return K2[:, 0] * d[0] + K2[:, 1] * d[1] + c
        d, Jd = distort(xy[0], xy[1], self.dist)
        M = K2[:, 0, None] * Jd[0] + K2[:, 1, None] * Jd[1]                    # K2 @ Jd: (2, 2, ..., V, N)
        return K2[:, 0] * d[0] + K2[:, 1] * d[1] + c, PixelJacobian(M, xy, inv_z)

    def project_known(self, points: torch.Tensor) -> torch.Tensor:
        """Project points that may be unknown: (F, M, 3) world, NaN where unknown
        -> (F, V, M, 2) pixels, NaN where the point is unknown."""
        uv = self.project(points[:, None].nan_to_num().to(self.K))
        return torch.where(torch.isfinite(points).all(-1)[:, None, :, None], uv, torch.nan)
