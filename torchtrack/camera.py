"""Calibrated cameras, batched over views: projection with lens distortion and its Jacobian,
the scale pyramid, and EasyMocap-style ``intri.yml``/``extri.yml`` I/O.

Convention (stated once): OpenCV pinhole. ``x_cam = R @ X_world + T``; normalized
``(x, y) = x_cam[:2] / x_cam[2]``; distortion ``(k1, k2, p1, p2, k3)`` as OpenCV applies it;
pixels ``(u, v) = K @ (x_d, y_d, 1)`` with v down and integer pixel centres. A pyramid level
of factor f (0.5, 0.25, ...) maps pixel centres as ``u' = (u + 0.5) f - 0.5``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from .checks import InputError


def distort(xy: torch.Tensor, dist: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """OpenCV's radial-tangential distortion of normalized points and its Jacobian.

    xy: (..., V, N, 2);  dist: (V, 5) as (k1, k2, p1, p2, k3)
    -> distorted (..., V, N, 2) and d(distorted)/d(xy) (..., V, N, 2, 2)
    """
    k1, k2, p1, p2, k3 = (dist[:, i, None] for i in range(5))           # each (V, 1)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dr = k1 + r2 * (2 * k2 + 3 * k3 * r2)                                # d radial / d r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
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
        xc = (R @ points[..., None])[..., 0] + T                               # (..., V, N, 3)
        z = xc[..., 2].clamp(min=1e-3)
        xy = xc[..., :2] / z[..., None]
        xyd, Jd = distort(xy, self.dist)
        K = self.K[:, None]                                                    # (V, 1, 3, 3)
        uv = (K[..., :2, :2] @ xyd[..., None])[..., 0] + K[..., :2, 2]
        if not jacobian:
            return uv
        inv = (1 / z)[..., None]
        r0, r1, r2 = R[..., 0, :], R[..., 1, :], R[..., 2, :]                  # rows, (V, 1, 3)
        JnR = torch.stack([(r0 - xy[..., :1] * r2) * inv, (r1 - xy[..., 1:] * r2) * inv], -2)  # d(xy)/dX
        return uv, (K[..., :2, :2] @ Jd) @ JnR

    def project_known(self, points: torch.Tensor) -> torch.Tensor:
        """Project points that may be unknown: (F, M, 3) world, NaN where unknown
        -> (F, V, M, 2) pixels, NaN where the point is unknown."""
        uv = self.project(points[:, None].nan_to_num().to(self.K))
        return torch.where(torch.isfinite(points).all(-1)[:, None, :, None], uv, torch.nan)

    # ---- I/O ---------------------------------------------------------------------------

    @staticmethod
    def load(intri: str | Path, extri: str | Path, image_sizes: dict | None = None,
             dtype=torch.float32) -> "Cameras":
        """Read ``intri.yml`` and ``extri.yml`` (SPEC §3.1: ``R_`` or ``Rot_``, ``dist_`` or
        ``D_``, optional ``H_``/``W_``). ``image_sizes`` maps view -> (H, W) where the files
        have none. Raises InputError naming the file and the missing entry."""
        fi, fe = _open_storage(intri), _open_storage(extri)
        names = _read_names(fi, intri)
        Ks, Ds, Rs, Ts, sizes = [], [], [], [], []
        for n in names:
            Ks.append(_mat(fi, intri, f"K_{n}", (3, 3)))
            d = _mat(fi, intri, f"dist_{n}", None, required=False)
            if d is None:
                d = _mat(fi, intri, f"D_{n}", None)
            d = d.reshape(-1)
            if d.size > 5 and np.any(d[5:] != 0):
                raise InputError(f"{intri}: dist_{n} has {d.size} coefficients; only (k1, k2, p1, p2, k3) "
                                 f"are supported")
            Ds.append(np.pad(d, (0, max(0, 5 - d.size)))[:5])
            rot = _mat(fe, extri, f"Rot_{n}", (3, 3), required=False)
            if rot is None:
                rot = cv2.Rodrigues(_mat(fe, extri, f"R_{n}", None, size=3).reshape(3, 1))[0]
            Rs.append(rot)
            Ts.append(_mat(fe, extri, f"T_{n}", None, size=3).reshape(3))
            h, w = fi.getNode(f"H_{n}"), fi.getNode(f"W_{n}")
            if not h.empty() and not w.empty():
                sizes.append((int(h.real()), int(w.real())))
            elif image_sizes and n in image_sizes:
                sizes.append(tuple(image_sizes[n]))
            else:
                sizes.append((0, 0))
        t = lambda a: torch.tensor(np.asarray(a, dtype=np.float64), dtype=dtype)
        return Cameras(names, t(Ks), t(Ds), t(Rs), t(Ts), torch.tensor(sizes, dtype=torch.int64))

    def save(self, intri: str | Path, extri: str | Path) -> None:
        """Write ``intri.yml``/``extri.yml`` with both ``R_`` (Rodrigues) and ``Rot_``."""
        fi = cv2.FileStorage(str(intri), cv2.FILE_STORAGE_WRITE)
        fe = cv2.FileStorage(str(extri), cv2.FILE_STORAGE_WRITE)
        for fs in (fi, fe):
            fs.startWriteStruct("names", cv2.FileNode_SEQ)
            for n in self.names:
                fs.write("", n)
            fs.endWriteStruct()
        for i, n in enumerate(self.names):
            fi.write(f"K_{n}", self.K[i].double().cpu().numpy())
            fi.write(f"dist_{n}", self.dist[i].double().cpu().numpy().reshape(1, 5))
            fi.write(f"H_{n}", int(self.sizes[i, 0]))
            fi.write(f"W_{n}", int(self.sizes[i, 1]))
            R = self.R[i].double().cpu().numpy()
            fe.write(f"R_{n}", cv2.Rodrigues(R)[0])
            fe.write(f"Rot_{n}", R)
            fe.write(f"T_{n}", self.T[i].double().cpu().numpy().reshape(3, 1))
        fi.release()
        fe.release()


def _open_storage(path) -> cv2.FileStorage:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: calibration file not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as e:
        raise InputError(f"{path}: not a readable OpenCV YAML file ({str(e).strip().splitlines()[-1]})") from None
    if not fs.isOpened():
        raise InputError(f"{path}: not a readable OpenCV YAML file")
    return fs


def _read_names(fs: cv2.FileStorage, path) -> list[str]:
    node = fs.getNode("names")
    if node.empty() or not node.isSeq() or node.size() == 0:
        raise InputError(f"{path}: has no 'names' list of views")
    return [node.at(i).string() for i in range(node.size())]


def _mat(fs, path, key, shape, required=True, size=None):
    node = fs.getNode(key)
    m = None if node.empty() else node.mat()
    if m is None:
        if required:
            raise InputError(f"{path}: missing matrix {key}")
        return None
    if shape is not None and m.shape != shape:
        raise InputError(f"{path}: {key} has shape {m.shape}, expected {shape}")
    if size is not None and m.size != size:
        raise InputError(f"{path}: {key} has {m.size} values, expected {size}")
    return m.astype(np.float64)

