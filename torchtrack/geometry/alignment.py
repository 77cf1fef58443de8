"""Aligning the views of a calibration with their silhouettes: per-view image offsets.

A camera whose principal point (or orientation) is off by a few tens of pixels still passes a
loose check, but every view's silhouette then disagrees with the others' visual hull along one
side, and a body fitted to all of them sits between. The offsets here are the shifts of each
view's principal point (``K``'s cx, cy; for the small angles involved the same as turning the
camera by offset / focal length) that make the visual hull agree best with every view: the
mean, over views and a few frames, of the **agreement** of ``geometry.hull`` (the fraction of a
view's silhouette rays through the hull carved by the other views), searched view by view along
each image axis, coarse to fine and then once more fine, on a fixed voxel grid around the person.

Moving the person moves its image in every view at once, so the silhouettes cannot tell
offsets that a translation of the person explains (three of the 2V numbers) from none:
different views' offsets trade against each other at nearly the same agreement, and each choice
moves the person by a few centimetres. That translation is chosen robustly (``_held_in_place``):
where one camera is off, the others keep the person where they put it. The calibration is
changed only where that buys at least ``GAIN`` of mean agreement and some view moves by
``MIN_PX`` or more. The agreement here counts rays from the silhouettes' outer ``BAND_PX``
pixels only (those further in pass through the hull's middle whatever the offsets), so it reads
lower than ``calib check``'s.
"""
from __future__ import annotations

import logging
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from torchtrack.geometry.camera import Cameras
from torchtrack.geometry.hull import Grid, fattened, person_grid, project_points, silhouette_pixels

log = logging.getLogger(__name__)

FRAMES = 3          # frames spread over the sequence
VOXEL = 0.04        # metres: the search's grid
MARGIN = 0.10       # metres around the person's box (the hull grows as the views align)
RAYS = 600          # silhouette pixels per view and frame, drawn within BAND_PX of its outline
BAND_PX = 6         # pixels: the silhouette's outer band the rays are drawn from
SPAN_PX = 48        # offsets searched: +-SPAN_PX pixels around the current ones, per axis and round
LIMIT_PX = 2 * SPAN_PX + 8   # no offset beyond this
PAD = LIMIT_PX + 8
STEPS = (8, 2, 1)   # the line search's steps, coarse to fine (each searches +-1.5 of the previous)
TIE = 0.001         # agreements this close are a line search's flat top (``_plateau_middle``)
GAIN = 0.01         # the mean agreement must rise this much ...
MIN_PX = 3.0        # ... and some view move this far for the calibration to change


@dataclass
class Alignment:
    """views: V names;  offsets: (V, 2) pixels (x, y) added to each principal point;  before,
    after: (V,) agreement with the others' hull at the calibration's and the aligned offsets."""
    views: list
    offsets: np.ndarray
    before: np.ndarray
    after: np.ndarray

    @property
    def worth_it(self) -> bool:
        """Whether the offsets gain ``GAIN`` of mean agreement and move some view ``MIN_PX`` or more."""
        return bool(self.after.mean() - self.before.mean() >= GAIN
                    and np.linalg.norm(self.offsets, axis=1).max() >= MIN_PX)

    def summary(self) -> str:
        """One line: the views moved, by how much, and the agreement gained."""
        return (f"principal points moved by {self.moved()} px (the outlines' mean agreement with the others' "
                f"visual hull {100 * self.before.mean():.1f} -> {100 * self.after.mean():.1f} %)")

    def moved(self) -> str:
        """The views moved by ``MIN_PX`` or more, as 'cam_03 (+24, +21)' items."""
        return ", ".join(f"{v} ({dx:+.0f}, {dy:+.0f})" for v, (dx, dy) in zip(self.views, self.offsets)
                         if np.hypot(dx, dy) >= MIN_PX)

    def apply(self, cams: Cameras) -> Cameras:
        """``cams`` (holding at least ``views``) with the offsets added to those views' principal points."""
        K = cams.K.clone()
        for v, (dx, dy) in zip(self.views, self.offsets):
            K[cams.names.index(v), 0, 2] += dx
            K[cams.names.index(v), 1, 2] += dy
        return Cameras(list(cams.names), K, cams.dist, cams.R, cams.T, cams.sizes)


class _Frame:
    """One frame's search state: the voxel grid, every view's fattened silhouette padded by
    ``PAD`` pixels of "inside" (a voxel off a view's image is not carved by it) as a flat array,
    the voxels' rounded projections as flat indices into it, points along the rays of sampled
    silhouette pixels in voxel units, and the per-view results at the current offsets."""

    def __init__(self, cams: Cameras, masks: np.ndarray, rng: np.random.Generator):
        box = person_grid(cams, masks)
        hi = box.corner + np.asarray(box.shape) * box.voxel
        self.grid = Grid.around(box.corner - MARGIN, hi + MARGIN, VOXEL)
        points = self.grid.points()
        self.points = points
        n = len(points)
        self.inside = np.zeros((len(cams), n + 1), bool)        # column n: "outside the grid", never inside
        # a ray's samples index a grid one voxel larger on every side, whose rim maps to column n
        self.outer = np.asarray(self.grid.shape, np.int32) + 2
        rim = np.full(tuple(self.outer), n, np.int32)
        rim[1:-1, 1:-1, 1:-1] = np.arange(n, dtype=np.int32).reshape(self.grid.shape)
        self.lookup = rim.reshape(-1)
        self.flat, self.index, self.width, self.rays, self.ray_hits = [], [], [], [], [None] * len(cams)
        for k, fat in enumerate(fattened(masks)):
            H, W = (int(x) for x in cams.sizes[k])
            H, W = (H, W) if H and W else fat.shape
            padded = np.pad(fat[:H, :W], PAD, constant_values=True)
            uv = np.rint(project_points(cams, k, points)).astype(np.int64)
            u = np.clip(uv[:, 0], -PAD + LIMIT_PX, W + PAD - LIMIT_PX - 1) + PAD
            v = np.clip(uv[:, 1], -PAD + LIMIT_PX, H + PAD - LIMIT_PX - 1) + PAD
            self.flat.append(padded.reshape(-1))
            self.index.append(v * padded.shape[1] + u)
            self.width.append(padded.shape[1])
            self.rays.append(self._rays(cams, k, silhouette_pixels(_band(masks[k]), rng, RAYS)))

    def _rays(self, cams: Cameras, k: int, px: np.ndarray) -> tuple:
        """Points along the rays of pixels px (P, 2) of view k, one a voxel apart in depth, in voxel
        units from the grid's corner (P, S, 3), their depths in voxels (S,), and the ray's change per
        pixel of principal-point offset (2, 3) (moving the principal point by s turns the ray of p
        into that of p - s: a point at depth z moves by -z R^T (s_x / f_x, s_y / f_y, 0))."""
        K, R = cams.K[k].double().numpy(), cams.R[k].double().numpy()
        xy = cv2.undistortPoints(px[:, None], K, cams.dist[k].double().numpy())[:, 0]
        d = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ R                  # (P, 3) rows R^T [x y 1]
        c = cams.centers[k].double().numpy()
        box_centre = self.grid.corner + np.asarray(self.grid.shape) * self.grid.voxel / 2
        reach = float(np.linalg.norm(np.asarray(self.grid.shape))) * self.grid.voxel / 2
        depth = float((R @ (box_centre - c))[2])
        z = np.arange(max(1e-3, depth - reach), depth + reach, self.grid.voxel)
        base = (c + z[None, :, None] * d[:, None, :] - self.grid.corner) / self.grid.voxel
        per_px = -np.stack([R[0] / K[0, 0], R[1] / K[1, 1]]) / self.grid.voxel     # (2, 3) per unit of z
        return base.astype(np.float32), z.astype(np.float32), per_px

    def move(self, k: int, offset: np.ndarray) -> None:
        """View k's voxels inside its silhouette and its rays' voxels with its principal point moved
        by ``offset`` (2,) pixels (the voxels' lookup rounded to integers)."""
        n = self.inside.shape[1] - 1
        self.inside[k, :n] = self.flat[k][self.index[k] + self._shift(k, offset)]
        self.ray_hits[k] = self._ray_hits(k, offset)

    def _shift(self, k: int, offset: np.ndarray) -> int:
        dx, dy = (int(round(x)) for x in offset)
        return dy * self.width[k] + dx

    def _ray_hits(self, k: int, offset: np.ndarray) -> np.ndarray:
        """The voxels (P, S) (column n: outside the grid) along view k's rays at ``offset`` (2,)."""
        base, z, per_px = self.rays[k]
        ijk = np.floor(base + z[None, :, None] * (offset @ per_px).astype(np.float32)).astype(np.int32) + 1
        np.clip(ijk, 0, self.outer - 1, out=ijk)
        return self.lookup[(ijk[..., 0] * self.outer[1] + ijk[..., 1]) * self.outer[2] + ijk[..., 2]]

    def agreement(self) -> np.ndarray:
        """(V,) fraction of each view's rays through the hull of the others."""
        count = self.inside.sum(0, dtype=np.int8)
        out = np.zeros(len(self.inside))
        for k in range(len(out)):
            hull = (count - self.inside[k]) == len(out) - 1
            rays = self.ray_hits[k]
            out[k] = hull[rays].any(1).mean() if len(rays) else np.nan
        return out

    def hold(self, k: int) -> None:
        """Prepare ``trial`` for moves of view k alone. While only k moves, its own rays meet the
        fixed hull of the others, and another view j's rays meet k's voxels only where they pass
        through the hull of the views but j and k: those voxels (few; never the column "outside the
        grid", which no view holds, for V >= 3) are all ``trial`` looks up."""
        V = len(self.inside)
        rest = self.inside.sum(0, dtype=np.int8) - self.inside[k]
        self.held_hull = rest == V - 1
        rays, voxels = [], []
        for j in range(V):
            if j == k:
                continue
            hits = self.ray_hits[j]
            r, c = np.nonzero((rest - self.inside[j] == V - 2)[hits])
            rays.append((j, r, len(hits)))
            voxels.append(hits[r, c])
        self.held_voxels, where = np.unique(np.concatenate(voxels), return_inverse=True)
        cuts = np.cumsum([len(v) for v in voxels])[:-1]
        self.held_rays = [(j, r, P, w) for (j, r, P), w in zip(rays, np.split(where, cuts))]
        self.held = k

    def trial(self, offset: np.ndarray) -> np.ndarray:
        """``agreement`` with the view of ``hold`` moved by ``offset`` (2,) pixels, the others as
        they are: (V,), nothing changed."""
        k = self.held
        out = np.zeros(len(self.inside))
        inside = self.flat[k][self.index[k][self.held_voxels] + self._shift(k, offset)]
        for j, r, P, w in self.held_rays:
            out[j] = np.bincount(r[inside[w]], minlength=P).astype(bool).mean() if P else np.nan
        hits = self._ray_hits(k, offset)
        out[k] = self.held_hull[hits].any(1).mean() if len(hits) else np.nan
        return out


def _plateau_middle(tried: dict) -> float:
    """Of a line search's offsets -> agreement, the middle of the run of offsets around the best
    that agree within ``TIE`` of it: the agreement is flat over a few pixels (the hull's voxels
    and the silhouettes' dilation tolerate that much), and its first maximum would follow the
    noise of the sampled rays to either end of the flat top."""
    ds = sorted(tried)
    values = [tried[d] for d in ds]
    top = int(np.argmax(values))
    lo = hi = top
    while lo > 0 and values[lo - 1] >= values[top] - TIE:
        lo -= 1
    while hi < len(ds) - 1 and values[hi + 1] >= values[top] - TIE:
        hi += 1
    return ds[(lo + hi) // 2]


def _band(mask: np.ndarray) -> np.ndarray:
    """The silhouette's pixels within ``BAND_PX`` of its outline (H, W) bool: the rays that can
    miss the others' hull when a view moves (those further in pass through its middle)."""
    m = mask.astype(np.uint8)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * BAND_PX + 1, 2 * BAND_PX + 1))
    return (m > 0) & (cv2.erode(m, kernel) == 0)


def _held_in_place(offsets: np.ndarray, J: np.ndarray) -> np.ndarray:
    """Offsets (V, 2) less the part that a translation x of the person explains (J x, J (V, 2, 3)
    the projection's Jacobian), x chosen to make the sum of the views' remaining offset lengths
    least (iteratively reweighted least squares): where one camera is off, the others keep the
    person where they put it, as a robust triangulation would."""
    A = J.reshape(-1, 3)
    x = np.zeros(3)
    for _ in range(30):
        rest = offsets - (A @ x).reshape(offsets.shape)
        w = np.repeat(1.0 / np.maximum(np.linalg.norm(rest, axis=1), 0.5), 2)
        x = np.linalg.solve(A.T @ (w[:, None] * A), A.T @ (w * offsets.reshape(-1)))
    return offsets - (A @ x).reshape(offsets.shape)


def align_views(cams: Cameras, frames: list[np.ndarray], seed: int = 0) -> Alignment:
    """The principal-point offsets that align the views with their silhouettes.
    cams: V cameras (each view's image size in ``cams.sizes``);  frames: a few (V, H, W) {0, 1}
    masks on one canvas (``FRAMES`` spread over a sequence are plenty). The frames' searches
    run in parallel threads (NumPy's lookups release the GIL)."""
    rng = np.random.default_rng(seed)
    states = [_Frame(cams, m, rng) for m in frames]
    with ThreadPoolExecutor(max(1, min(len(states), os.cpu_count() or 1))) as pool:
        return _align(cams, states, lambda f: list(pool.map(f, states)))


def _align(cams: Cameras, states: list[_Frame], each) -> Alignment:
    """``align_views`` on the frames' search states; ``each(f)``: [f(s) for s in states]."""
    V = len(cams)

    def place(offsets: np.ndarray) -> None:
        each(lambda s: [s.move(k, offsets[k]) for k in range(V)])

    def agreement() -> np.ndarray:
        return np.nanmean(each(_Frame.agreement), 0)

    def descend(offsets: np.ndarray, movable) -> tuple[np.ndarray, float]:
        """Line searches view by view and axis by axis, coarse to fine (``STEPS``), then a round of
        the fine steps only."""
        offsets = offsets.copy()
        place(offsets)
        best = float(agreement().mean())
        for k, steps in [(k, STEPS) for k in movable] + [(k, STEPS[1:]) for k in movable]:
            each(lambda s: s.hold(k))
            for axis in (0, 1):
                span = SPAN_PX if steps is STEPS else 1.5 * STEPS[0]
                for step in steps:
                    centre, tried = offsets[k, axis], {0.0: best}
                    for d in np.arange(-span, span + 1e-9, step):
                        trial = offsets[k].copy()
                        trial[axis] = centre + d
                        if d == 0 or abs(trial[axis]) > LIMIT_PX:
                            continue
                        tried[float(d)] = float(np.nanmean(each(lambda s: s.trial(trial)), 0).mean())
                    d = _plateau_middle(tried)
                    best, offsets[k, axis] = tried[d], centre + d
                    span = 1.5 * step
                each(lambda s: s.move(k, offsets[k]))
        return offsets, best

    zero = np.zeros((V, 2))
    place(zero)
    before = agreement()
    offsets, _ = descend(zero, range(V))
    centre = torch.as_tensor(np.mean([s.points.mean(0) for s in states], 0), dtype=cams.K.dtype)
    J = cams.project_with_jacobian(centre[None, None])[1][:, 0].cpu().numpy()            # (V, 2, 3)
    offsets = _held_in_place(offsets, J)
    place(offsets)
    after = agreement()
    log.debug("views aligned: offsets %s px, agreement %s -> %s", offsets.round(1).tolist(),
              before.round(3).tolist(), after.round(3).tolist())
    return Alignment(list(cams.names), offsets, before, after)


def align_sequence(seq, views: list[str] | None = None) -> Alignment | None:
    """``align_views`` on ``FRAMES`` frames spread over a sequence (``io.sequence.Sequence``);
    None with fewer than 3 views (two views' hull agrees with both whatever their offsets)."""
    views = views or seq.views
    if len(views) < 3:
        return None
    picks = sorted({int(round(x)) for x in np.linspace(0, seq.num_frames - 1, min(FRAMES, seq.num_frames))})
    cams = seq.cameras.select(views).to(dtype=torch.float64)
    return align_views(cams, [m.numpy() for m in seq.stream(picks, views)])


def write_aligned(seq, alignment: Alignment) -> Path:
    """Write the aligned calibration over the sequence's ``intri.yml``/``extri.yml`` (views not
    aligned kept as they are), the calibration as it was kept once as ``intri.given.yml`` /
    ``extri.given.yml``; returns the intri.yml written."""
    from torchtrack.io.easymocap import write_easymocap
    from torchtrack.io.outputs import write_bytes
    folder = Path(seq.path)
    for name in ("intri", "extri"):
        given = folder / f"{name}.given.yml"
        if not given.exists():
            write_bytes(given, (folder / f"{name}.yml").read_bytes())
    write_easymocap(alignment.apply(seq.cameras.to(dtype=torch.float64)), folder / "intri.yml", folder / "extri.yml")
    return folder / "intri.yml"
