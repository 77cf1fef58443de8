"""The subject chosen by the cameras together: a coarse visual hull of each frame's raw
foreground, and what it supports in each view.

A voxel grid covers the capture volume (``CaptureGrid``: the floor-standing box that at least
``min(3, V)`` cameras see); its voxels' pixels in every view are computed once, at a quarter of
the image size, since the cameras do not move. A voxel is occupied in a frame when every view
that sees it has foreground within the voxel's projected radius (a distance transform of the
view's mask, so thin limbs and pixel rounding do not carve the hull). What a view's occupied
voxels cover is its *support*: a component of a view's foreground outside its support is seen
by no other camera where it would have to be -- a bystander seen by one or two views, a ghost
of the background plate, a reflection -- and is dropped, and so is what lies outside the support
of a component that is kept (a bystander who touches the subject in one view). Conventions:
world metres, z up, the floor at z = 0 (``torchtrack.body.model``).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from torchtrack.geometry.camera import Cameras
from torchtrack.geometry.hull import project_points

SCALE = 4             # the hull works at 1/SCALE of each image's size
MAX_VOXELS = 400_000  # the grid's voxel size grows until the capture volume holds no more
MIN_VOXEL = 0.04      # metres
HEIGHT = 2.3          # metres above the floor the grid reaches
REACH = 8.0           # metres from a camera beyond which the grid does not extend


@dataclass
class ViewLookup:
    """One view's pixels of the grid's voxels at 1/SCALE: flat index (N,) int64 into the small
    image (0 where unseen), seen (N,) bool, radius (N,) float32 pixels of a voxel's projection,
    small (h, w) the small image's size."""
    index: np.ndarray
    seen: np.ndarray
    radius: np.ndarray
    small: tuple[int, int]


class CaptureGrid:
    """Voxel centres (N, 3) of the capture volume and each view's lookup (``ViewLookup``).

    cams: the V views (``sizes`` (V, 2) as (height, width) must be known: views may differ)."""

    def __init__(self, cams: Cameras):
        self.cams = cams
        V = len(cams)
        self.need = min(3, V)
        lo, hi = self._box()
        volume = float(np.prod(hi - lo))
        self.voxel = max(MIN_VOXEL, (volume / MAX_VOXELS) ** (1 / 3))
        axes = [np.arange(lo[i] + self.voxel / 2, hi[i], self.voxel) for i in range(3)]
        points = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        points = points[np.sum([self._near(k, points) for k in range(V)], 0) >= self.need]
        looks = [self._lookup(k, points) for k in range(V)]
        keep = np.sum([lk.seen for lk in looks], 0) >= self.need
        self.points = points[keep]
        self.views = [ViewLookup(lk.index[keep], lk.seen[keep], lk.radius[keep], lk.small) for lk in looks]

    def _camera(self, k: int):
        c = self.cams
        return (c.K[k].double().cpu().numpy(), c.dist[k].double().cpu().numpy(),
                c.R[k].double().cpu().numpy(), c.T[k].double().cpu().numpy())

    def _box(self) -> tuple[np.ndarray, np.ndarray]:
        """The box over the floor that the views' image corners and centres look at, within
        ``REACH`` of the cameras: (3,) low and high corners."""
        pts = []
        for k in range(len(self.cams)):
            K, dist, R, T = self._camera(k)
            H, W = (int(s) for s in self.cams.sizes[k])
            uv = np.array([[0, 0], [W, 0], [0, H], [W, H], [W / 2, H / 2]], np.float64)
            xy = cv2.undistortPoints(uv[:, None], K, dist)[:, 0]
            rays = np.c_[xy, np.ones(len(xy))] @ R                      # world directions (R^T d)
            centre = -R.T @ T
            for d in rays:
                d = d / np.linalg.norm(d)
                for t in np.linspace(0.5, REACH, 16):
                    p = centre + t * d
                    if -0.1 <= p[2] <= HEIGHT:
                        pts.append(p)
        pts = np.array(pts)
        lo, hi = pts.min(0), pts.max(0)
        return np.r_[lo[:2], 0.0], np.r_[hi[:2], HEIGHT]

    def _near(self, k: int, points: np.ndarray) -> np.ndarray:
        """Which points (N, 3) a pinhole camera k (no distortion) sees in front of it within half
        an image of its frame -> (N,) bool: the others are not projected with the distortion."""
        K, _, R, T = self._camera(k)
        H, W = (int(s) for s in self.cams.sizes[k])
        pin = np.einsum("ij,kj->ik", np.einsum("ij,kj->ik", points, R) + T, K)   # (N, 3) @ (3, 3) is slow in NumPy
        z = np.maximum(pin[:, 2], 1e-9)
        pu, pv = pin[:, 0] / z, pin[:, 1] / z
        return (points @ R[2] + T[2] > 0.3) & (pu > -W / 2) & (pu < 1.5 * W) & (pv > -H / 2) & (pv < 1.5 * H)

    def _lookup(self, k: int, points: np.ndarray) -> ViewLookup:
        K, _, R, T = self._camera(k)
        H, W = (int(s) for s in self.cams.sizes[k])
        h, w = H // SCALE, W // SCALE
        z = points @ R[2] + T[2]
        near = np.flatnonzero(self._near(k, points))
        uv = np.full((len(points), 2), -1.0)
        if len(near):
            uv[near] = project_points(self.cams, k, points[near]) / SCALE
        uv = np.clip(np.nan_to_num(uv, nan=-1.0, posinf=-1.0, neginf=-1.0), -1.0, 1e6)
        u, v = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
        seen = (z > 0.3) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        radius = (K[0, 0] * self.voxel * 0.87 / np.maximum(z, 0.3) / SCALE).astype(np.float32)
        return ViewLookup(np.where(seen, v * w + u, 0), seen, radius, (h, w))

    def near(self, k: int, small: np.ndarray) -> np.ndarray:
        """Which voxels have view k's foreground ``small`` (H_k // SCALE, W_k // SCALE) uint8
        {0, 1} within their projected radius (a distance transform of it; voxels it does not
        see count as near) -> (N,) bool."""
        lk = self.views[k]
        dt = cv2.distanceTransform((small == 0).astype(np.uint8), cv2.DIST_L2, 3).ravel()
        return ~lk.seen | (dt[lk.index] <= lk.radius + 1.0)

    def occupied(self, near: list[np.ndarray], without: int | None = None) -> np.ndarray:
        """Voxels inside the visual hull of the views' foreground, given as their ``near`` V (N,)
        bool (``near``; view ``without`` left out) -> (N,) bool."""
        occ = np.ones(len(self.points), bool)
        for k, n in enumerate(near):
            if k != without:
                occ &= n
        return occ

    def support(self, k: int, occupied: np.ndarray) -> np.ndarray:
        """View k's image of the occupied voxels, each drawn as a disc of its median projected
        radius: (H_k // SCALE, W_k // SCALE) uint8 {0, 1}."""
        lk = self.views[k]
        sel = occupied & lk.seen
        small = np.zeros(lk.small[0] * lk.small[1], np.uint8)
        if not sel.any():
            return small.reshape(lk.small)
        small[lk.index[sel]] = 1
        r = int(np.ceil(np.median(lk.radius[sel])))
        return cv2.dilate(small.reshape(lk.small), _disk(2 * r + 1))


def _disk(d: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d))
