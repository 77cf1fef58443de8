"""Checking a calibration with the visual hull (``torchtrack calib check``).

For a few frames, a voxel grid around the person (the box of the voxels inside the silhouettes
of all views but at most one, found on a coarse grid around the triangulated silhouette
centroids) is carved by every view's silhouette, dilated by ``DILATE_PX`` pixels so that the
hull contains the person despite pixel rounding (a voxel projecting outside a view's image is
not carved by it). For each view v the hull carved by the
*other* views is tested against v: the **agreement** of v is the fraction of v's silhouette
pixels whose viewing ray passes through that hull (1 for a consistent rig, since the person
lies inside every visual hull). A wrong camera lowers its own agreement, and, because it carves
the others' hulls, theirs too; what singles it out is that the others agree much better with
the hull they carve without it: the camera named is the one without which the others' mean
agreement beats that of leaving out a typical camera (the median) by ``STANDS_OUT``, and beats
its own agreement by as much (a camera whose silhouettes are merely incomplete, say behind an
occluder, lies within the others' hull and is not named). Masks are closed (``CLOSE_PX``)
before carving so that thin occluders and holes, which real silhouettes have, do not carve
the hull. The rig passes when no camera stands out and the median agreement
reaches ``FLOOR``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from torchtrack.checks import InputError
from torchtrack.geometry.camera import Cameras
from torchtrack.geometry.triangulation import triangulate_centroid

log = logging.getLogger(__name__)

HALF, COARSE, VOXEL, DILATE_PX, CLOSE_PX = 1.5, 0.06, 0.02, 2, 4
DEFAULT_FRAMES = 5  # frames spread over the sequence that calib check carves
STANDS_OUT = 0.03   # the others agree this much better without a camera than without a typical one
FLOOR = 0.7         # below this median agreement the views disagree too broadly to name one
RAYS = 1500


@dataclass
class HullCheck:
    """views: V names;  agreement: (V,) fraction of each view's silhouette rays through the
    others' hull;  others: (V,) mean agreement of the other views with the hull carved without
    this view;  culprit: the camera named, or None when the rig passes;  frames: frames used."""
    views: list
    agreement: np.ndarray
    others: np.ndarray
    culprit: str | None
    frames: list

    @property
    def median_agreement(self) -> float:
        return float(np.median(self.agreement))

    @property
    def passed(self) -> bool:
        return self.culprit is None and self.median_agreement >= FLOOR

    def table(self) -> str:
        rows = ["| view | agreement with the others' hull | agreement of the others without it |", "|---|---|---|"]
        rows += [f"| {v} | {100 * a:.1f} % | {100 * o:.1f} % |"
                 for v, a, o in zip(self.views, self.agreement, self.others)]
        return "\n".join(rows)


@dataclass
class Grid:
    """A box of voxels: corner (3,) metres, shape (3,) voxels per axis, voxel size (metres)."""
    corner: np.ndarray
    shape: tuple
    voxel: float

    @staticmethod
    def around(lo: np.ndarray, hi: np.ndarray, voxel: float) -> "Grid":
        shape = tuple(int(k) for k in np.maximum(1, np.ceil((hi - lo) / voxel)))
        return Grid(np.asarray(lo, float), shape, voxel)

    def points(self) -> np.ndarray:
        """Voxel centres (N, 3), C order over the shape."""
        axes = [self.corner[i] + (np.arange(self.shape[i]) + 0.5) * self.voxel for i in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)

    def index(self, pts: np.ndarray) -> np.ndarray:
        """Flat voxel index of points (..., 3), -1 outside the box."""
        ijk = np.floor((pts - self.corner) / self.voxel).astype(np.int64)
        inside = ((ijk >= 0) & (ijk < np.asarray(self.shape))).all(-1)
        flat = (ijk[..., 0] * self.shape[1] + ijk[..., 1]) * self.shape[2] + ijk[..., 2]
        return np.where(inside, flat, -1)


def carve(cams: Cameras, masks: np.ndarray, points: np.ndarray, off_image: bool = True) -> np.ndarray:
    """Per view, whether each point projects into its (dilated) silhouette (or off its image,
    with ``off_image``). Points already outside two views' silhouettes are in no leave-one-out
    hull: they are not projected further and come out False.

    masks: (V, H, W) {0, 1} on one canvas (views smaller than it padded right and bottom, their own
    sizes in ``cams.sizes``);  points: (N, 3) -> (V, N) bool"""
    fat = fattened(masks)
    V = len(fat)
    out = np.zeros((V, len(points)), bool)
    misses = np.zeros(len(points), np.int8)
    for k in range(V):
        alive = np.flatnonzero(misses < 2)
        uv = project_points(cams, k, points[alive])
        u, v = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
        H, W = (int(x) for x in cams.sizes[k])                # the view's own image within the canvas
        H, W = (H, W) if H and W else fat.shape[1:]
        seen = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        hit = np.full(len(alive), off_image)
        hit[seen] = fat[k, v[seen], u[seen]]
        out[k, alive] = hit
        misses[alive] += ~hit
    return out


def fattened(masks: np.ndarray) -> np.ndarray:
    """Silhouettes as the hull carves with them: closed by ``CLOSE_PX``, dilated by ``DILATE_PX``.
    masks: (V, H, W) {0, 1} -> (V, H, W) bool"""
    disk = lambda r: cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return np.stack([cv2.dilate(cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_CLOSE, disk(CLOSE_PX)),
                                disk(DILATE_PX)) > 0 for m in masks])


def project_points(cams: Cameras, view: int, points: np.ndarray) -> np.ndarray:
    """Points (N, 3) in view ``view`` (``Cameras.project`` in float64, OpenCV's model; a few
    times faster than cv2.projectPoints on the hull's 10^5 voxels): (N, 2) float64 (x, y)."""
    if len(points) == 0:
        return np.zeros((0, 2))
    one = cams.select([cams.names[view]]).to(dtype=torch.float64, device="cpu")
    return one.project(torch.from_numpy(np.asarray(points, np.float64))[None])[0].numpy()


def person_grid(cams: Cameras, masks: np.ndarray) -> Grid:
    """A fine grid (``VOXEL``) over the box of the voxels inside the silhouettes of all views but
    at most one, found on a coarse grid (a cube of half-size ``HALF`` around the
    triangulated silhouette centroids)."""
    try:
        centre = triangulate_centroid(cams, torch.from_numpy(masks)).numpy()
    except InputError:
        raise InputError("calib check: a frame shows the person in fewer than two views") from None
    coarse = Grid.around(centre - HALF, centre + HALF, COARSE)
    pts = coarse.points()
    votes = carve(cams, masks, pts, off_image=False).sum(0) >= len(cams) - 1
    if not votes.any():
        raise InputError("calib check: the views' silhouettes have no common volume near the person "
                         "(the calibration or the masks are far off)")
    lo, hi = pts[votes].min(0) - COARSE, pts[votes].max(0) + COARSE
    return Grid.around(lo, hi, VOXEL)


def ray_voxels(cams: Cameras, view: int, mask: np.ndarray, grid: Grid, rng: np.random.Generator) -> np.ndarray:
    """Voxel indices along the rays of up to RAYS silhouette pixels of one view: (P, S), -1
    outside the grid."""
    px = silhouette_pixels(mask, rng)
    if len(px) == 0:
        return np.full((0, 1), -1)
    K, dist = cams.K[view].double().numpy(), cams.dist[view].double().numpy()
    xy = cv2.undistortPoints(px[:, None], K, dist)[:, 0]                                  # (P, 2)
    R = cams.R[view].double().numpy()
    d = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ R                              # rows R^T [x y 1]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = cams.centers[view].double().numpy()
    box = np.stack([grid.corner, grid.corner + np.asarray(grid.shape) * grid.voxel])    # (2, 3)
    near = float(np.linalg.norm(box.mean(0) - c))
    reach = float(np.linalg.norm(box[1] - box[0])) / 2
    t = np.arange(max(0.0, near - reach), near + reach, grid.voxel / 2)
    return grid.index(c + d[:, None, :] * t[None, :, None])                              # (P, S)


def silhouette_pixels(mask: np.ndarray, rng: np.random.Generator, count: int = RAYS) -> np.ndarray:
    """Up to ``count`` silhouette pixels of a (H, W) mask drawn at random: (P, 2) float64 (x, y)."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return np.zeros((0, 2))
    pick = rng.choice(len(xs), size=min(count, len(xs)), replace=False)
    return np.stack([xs[pick], ys[pick]], -1).astype(np.float64)


def _coverage(rays: np.ndarray, occupied: np.ndarray) -> float:
    if rays.shape[0] == 0:
        return float("nan")
    hit = np.where(rays >= 0, occupied[np.clip(rays, 0, None)], False)
    return float(hit.any(1).mean())


def check_hull(cams: Cameras, frames, seed: int = 0, progress=None) -> tuple[np.ndarray, np.ndarray]:
    """Agreement of every view with the others' hull, and of the others without it, averaged
    over frames. frames: an iterable of (V, H, W) {0, 1} masks (one at a time is held) -> (V,),
    (V,); ``progress(done)`` after each frame."""
    V = len(cams)
    if V < 3:
        raise InputError(f"calib check needs at least 3 views (has {V}: {', '.join(cams.names)})")
    rng = np.random.default_rng(seed)
    agree, others = [], []
    for f, masks in enumerate(frames):
        grid = person_grid(cams, masks)
        inside = carve(cams, masks, grid.points())
        rays = [ray_voxels(cams, k, masks[k], grid, rng) for k in range(V)]
        agree.append(np.zeros(V))
        others.append(np.zeros(V))
        for v in range(V):
            hull = np.delete(inside, v, axis=0).all(0)
            agree[f][v] = _coverage(rays[v], hull)
            others[f][v] = np.nanmean([_coverage(rays[u], hull) for u in range(V) if u != v])
        if progress:
            progress(f + 1)
    return np.nanmean(agree, 0), np.nanmean(others, 0)


def check_calibration(seq, views: list[str] | None = None, frames: int | None = None, progress=None) -> HullCheck:
    """The visual-hull check of a sequence's calibration over ``frames`` frames spread over it
    (None: ``DEFAULT_FRAMES`` or all it has; InputError if it has fewer); ``progress(done, total)``
    after each frame."""
    views = views or seq.views
    cams = seq.cameras.select(views)
    frames = min(DEFAULT_FRAMES, seq.num_frames) if frames is None else frames
    if not 1 <= frames <= seq.num_frames:
        raise InputError(f"--frames {frames}: {seq.path} has {seq.num_frames} frames; give 1 to {seq.num_frames}")
    picks = sorted({int(round(x)) for x in np.linspace(0, seq.num_frames - 1, frames)})
    masks = (m.numpy() for m in seq.stream(picks, views))     # one canvas; each view's own size in its camera
    agree, others = check_hull(cams, masks, progress=progress and (lambda done: progress(done, len(picks))))
    best = int(np.argmax(others))
    stands_out = others[best] - float(np.median(others)) > STANDS_OUT
    misaligned = others[best] - agree[best] > STANDS_OUT      # not merely incomplete (occluded) silhouettes
    culprit = views[best] if stands_out and misaligned else None
    if stands_out and not misaligned:
        log.warning("%s: the other views agree better without %s, but its silhouettes lie within their hull: "
                    "they look incomplete (an occluder?) rather than misplaced", seq.path, views[best])
    result = HullCheck(list(views), agree, others, culprit, picks)
    log.debug("calib check of %s over frames %s:\n%s", seq.path, picks, result.table())
    return result
