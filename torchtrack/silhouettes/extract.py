"""A recording folder's videos -> a native sequence of silhouettes (``torchtrack masks``).

Two passes over the videos, the views of a frame in parallel threads (OpenCV releases the GIL):

1. **Background.** ``MaskOptions.samples`` frames spread over each video are kept, at the
   reduced size below only (all that is worked out from them; a 1080p view's full-size samples
   would be 150 MB). The first background is the plate (``background/<view>.<ext>``), repaired
   where it shows what has left (``background.PlateEvidence``: people who stood there when it
   was taken, moved objects), or, without a plate, the samples' median. The samples'
   silhouettes under it, at the hull's 1/4 and chosen by the cameras together (``hull``), say
   where the person is in each sample; the background becomes, per pixel, the mean of the
   samples in which that pixel is free of the person (with a plate: where the plate disagrees
   with that mean; at full size that mean brought up bilinearly), and stays the first one where
   the person never leaves -- except a repaired pixel where the other views see the person
   stand in most samples, which gets the plate back (the samples' median there is the person).
2. **Masks.** Each frame's raw foreground (``background.Background``) within a box around where
   the subject was in the frame before, opened and closed; the components that the visual hull
   of all views supports are kept, cut to that support, small holes filled; every few frames the
   background learns what the subject leaves uncovered. All of this at 1/``MaskOptions.coarse``
   of the image size (2 by default: a quarter of the pixels); the outline is then decided again
   pixel by pixel at full size, one coarse pixel either side of it (``ViewMasks.refine``). Each
   view's frames are decoded in a thread of their own, ahead of the work (``frames.Prefetch``).

Views may have different image sizes; video and calibration names are matched ignoring case,
separators and leading zeros (``match_names``).
"""
from __future__ import annotations

import json
import logging
import os
import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch

from torchtrack.checks import InputError
from torchtrack.io.easymocap import write_easymocap
from torchtrack.io.outputs import write_bytes
from torchtrack.silhouettes.background import (AGREE, Background, expand, plate_evidence, shrink,
                                               temporal_median)
from torchtrack.silhouettes.frames import Prefetch, background_frames, recording_views
from torchtrack.silhouettes.hull import SCALE, CaptureGrid
from torchtrack.silhouettes.png import mask_png

log = logging.getLogger(__name__)

SUPPORTED = 0.5       # a component with at least this fraction of its pixels in the hull's support is the subject's
HOLE = 0.01           # enclosed holes under this fraction of the silhouette are filled
MARGIN = 0.15         # the box searched in a frame: the subject's box before, widened by this fraction + 40 px
UPDATE_EVERY = 4      # frames between background updates
FREE_PX = 41          # a sample's pixel this far from its subject mask is free of the person
NEAR, PART = 0.10, 0.02   # without a hull (one view): the largest component and those near it
COARSE_SIDE = 500     # the automatic reduction leaves at least this many pixels on the shorter side


@dataclass
class MaskOptions:
    """threshold: colour distance (0-441) above which a pixel is foreground, 0 = automatic;
    shadows: suppress shadows;  open_px, close_px: structuring element diameters;
    keep: 'subject' (what the cameras together support; one view: the largest component and
    those near it), 'largest' (that rule in every view) or 'all';  samples: frames per view for
    the background;  threads: views processed in parallel (0: one per CPU);  repair: repair the
    plates where they show what has left (``background.PlateEvidence``);  coarse: the factor
    (1, 2 or 4) by which the images are reduced to decide the foreground and choose the subject,
    the outline then decided again at full size (1: full size throughout; 0: automatic, the
    largest that leaves ``COARSE_SIDE`` pixels on the images' shorter side)."""
    threshold: float = 0.0
    shadows: bool = True
    open_px: int = 3
    close_px: int = 7
    keep: str = "subject"
    samples: int = 24
    threads: int = 0
    repair: bool = True
    coarse: int = 0

    def check(self) -> "MaskOptions":
        if self.keep not in ("subject", "largest", "all"):
            raise InputError(f"--keep {self.keep!r}: expected subject, largest or all")
        if self.threshold < 0 or self.open_px < 0 or self.close_px < 0 or self.samples < 1 or self.threads < 0:
            raise InputError("--threshold, --open, --close and --threads must be >= 0, --samples >= 1")
        if self.coarse not in (0, 1, 2, 4):
            raise InputError(f"--coarse {self.coarse}: expected 0 (automatic), 1, 2 or 4")
        return self


def _disk(d: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d))


def _opened_closed(m: np.ndarray, open_d: int, close_d: int) -> np.ndarray:
    """``m`` (h, w) uint8 opened, then closed, by discs of these diameters (<= 1: not at all).
    The second operation's anchor mirrors the first's, so that an even diameter shifts nothing."""
    for d, first, second in ((open_d, cv2.erode, cv2.dilate), (close_d, cv2.dilate, cv2.erode)):
        if d > 1:
            a = d // 2
            m = second(first(m, _disk(d), anchor=(a, a)), _disk(d), anchor=(d - 1 - a, d - 1 - a))
    return m


def _key(name: str) -> str:
    """A camera name without case, separators and leading zeros of its numbers: cam_01 ~ Cam1."""
    return re.sub(r"\d+", lambda m: str(int(m.group())), re.sub(r"[\s_\-.]", "", name.lower()))


def match_names(videos: list[str], cameras: list[str], source: Path) -> dict[str, str]:
    """video name -> calibration name, exact where possible, else by ``_key``; InputError naming
    the videos without a camera (and the cameras there are)."""
    out, missing = {}, []
    keys = {}
    for c in cameras:
        keys.setdefault(_key(c), []).append(c)
    for v in videos:
        if v in cameras:
            out[v] = v
        elif len(keys.get(_key(v), [])) == 1:
            out[v] = keys[_key(v)][0]
        else:
            missing.append(v)
    if missing:
        raise InputError(f"{source}: has no camera named {', '.join(missing)} (it has {', '.join(cameras)})")
    renamed = {v: c for v, c in out.items() if v != c}
    if renamed:
        log.info("%s: videos matched to cameras by name: %s", source,
                 ", ".join(f"{v} -> {c}" for v, c in renamed.items()))
    return out


class ViewMasks:
    """One view's silhouettes frame by frame, within a box around where its subject was: the box
    (x, y, w, h in the frames' pixels, multiples of ``scale``). A frame's foreground is decided at
    1/``MaskOptions.coarse`` (``raw``: the box's, opened and closed), its subject chosen there
    (``select``), and its outline decided again at full size (``refine``). ``size`` (H, W) is the
    frames' size and ``scale`` the hull's reduction of them: ``hull.SCALE`` for full-size frames,
    ``SCALE // c`` for frames given at 1/c."""

    def __init__(self, background: Background, size: tuple[int, int], options: MaskOptions, scale: int = SCALE):
        self.background, self.size, self.options, self.scale = background, size, options, scale
        self.c = background.coarse
        self.box = self.whole = (0, 0, size[1] // scale * scale, size[0] // scale * scale)
        self.raw = np.zeros((0, 0), np.uint8)
        self.inside = self.raw
        self.frame = np.zeros((0, 0, 3), np.uint8)
        self.threshold, self.gain = 0.0, np.ones(3, np.float32)
        self.used = self.box                      # the box the last frame was searched in (``raw``'s)

    def foreground(self, frame: np.ndarray) -> np.ndarray:
        """The opened and closed raw foreground of ``frame`` (H, W, 3) in the box, at
        1/``coarse`` (``raw``), and at 1/``scale`` over the whole image for the hull
        -> (H // scale, W // scale) uint8 {0, 1}."""
        c, S = self.c, self.scale
        self.frame = frame
        x, y, w, h = self.box
        m, self.threshold, self.gain = self.background.foreground(frame, self.box)
        o = self.options
        m = _opened_closed(m, int(o.open_px / c + 0.5), int(o.close_px / c + 0.5))
        self.raw = m
        small = np.zeros((self.size[0] // S, self.size[1] // S), np.uint8)
        small[y // S:(y + h) // S, x // S:(x + w) // S] = cv2.resize(
            m, (w // S, h // S), interpolation=cv2.INTER_AREA) > 0
        return small

    def select(self, support_small: np.ndarray | None) -> np.ndarray:
        """The subject's silhouette in the box from the raw foreground, at 1/``coarse``: with the
        hull's support (at 1/``scale``, whole image), the supported components but small ones away
        from the largest (``_large_or_near``), within the support;
        without (None or empty), the largest component and those near it; small holes filled
        -> (h // coarse, w // coarse) uint8 {0, 1}."""
        m = self.raw
        if self.options.keep == "all":
            return _filled(m)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        if n <= 1:
            return m.copy()
        if support_small is None or not support_small.any() or self.options.keep == "largest":
            return _filled(_largest_and_near(labels, stats))
        x, y, w, h = self.box
        S = self.scale
        support = cv2.resize(support_small[y // S:(y + h) // S, x // S:(x + w) // S], m.shape[::-1],
                             interpolation=cv2.INTER_NEAREST)
        keep = _fraction(labels, support, n, S // self.c) >= SUPPORTED
        keep[0] = False
        if not keep.any():
            return np.zeros_like(m)
        keep &= _large_or_near(stats, keep)       # one person: no small blobs away from the rest
        # a bystander merged with the subject is cut where no view agrees
        return _filled(_labelled(labels, keep) & support)

    def refine(self, mask: np.ndarray) -> np.ndarray:
        """The silhouette ``mask`` (h // coarse, w // coarse) of the box at full size: each pixel
        a coarse x coarse block, decided again pixel by pixel (``Background.at``) in the blocks
        on either side of its outline -> (h, w) uint8 {0, 1}."""
        c = self.c
        if c == 1:
            return mask
        x, y, w, h = self.box
        out = expand(mask, (h, w), c)
        band = np.flatnonzero(cv2.morphologyEx(mask, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)))
        if len(band):
            ys, xs = np.divmod(band, mask.shape[1])
            dy, dx = np.divmod(np.arange(c * c), c)
            ys, xs = (ys[:, None] * c + dy).ravel(), (xs[:, None] * c + dx).ravel()
            out.reshape(-1)[ys * w + xs] = self.background.at(self.frame, (ys + y) * self.frame.shape[1] + xs + x,
                                                              self.gain, self.threshold)
        return out

    def full(self, mask: np.ndarray, box: tuple[int, int, int, int], c: int = 1) -> np.ndarray:
        """A mask (h // c, w // c) of ``box`` (x, y, w, h) at 1/c -> (H // c, W // c) uint8 of the whole image."""
        out = np.zeros((self.size[0] // c, self.size[1] // c), np.uint8)
        x, y, w, h = (v // c for v in box)
        out[y:y + h, x:x + w] = mask
        return out

    def next_box(self, mask: np.ndarray, support_small: np.ndarray | None) -> None:
        """The box the next frame is searched in: around the subject (``mask`` of this box at
        1/``coarse``) and its support, widened by ``MARGIN``; the whole image where there is neither."""
        x, y, w, h = self.box
        c, S = self.c, self.scale
        boxes = []
        pts = cv2.findNonZero(mask)
        if pts is not None:
            bx, by, bw, bh = cv2.boundingRect(pts)
            boxes.append((bx * c + x, by * c + y, bw * c, bh * c))
        if support_small is not None and support_small.any():
            bx, by, bw, bh = cv2.boundingRect(cv2.findNonZero(support_small))
            boxes.append((bx * S, by * S, bw * S, bh * S))
        if not boxes:
            self.box = self.whole
            return
        x0, y0 = min(b[0] for b in boxes), min(b[1] for b in boxes)
        x1, y1 = max(b[0] + b[2] for b in boxes), max(b[1] + b[3] for b in boxes)
        mx, my = int(MARGIN * (x1 - x0)) + 40, int(MARGIN * (y1 - y0)) + 40
        W, H = self.whole[2], self.whole[3]
        x0, y0 = max(0, x0 - mx) // S * S, max(0, y0 - my) // S * S
        x1, y1 = min(W, -(-(x1 + mx) // S) * S), min(H, -(-(y1 + my) // S) * S)
        self.box = (x0, y0, x1 - x0, y1 - y0)


def _largest_and_near(labels: np.ndarray, stats: np.ndarray) -> np.ndarray:
    """The largest component and those near it (within ``NEAR`` of its height, of ``PART`` of its area)."""
    areas = stats[1:, cv2.CC_STAT_AREA]
    largest = 1 + int(np.argmax(areas))
    x, y, w, h = stats[largest, :4]
    keep = np.zeros(len(stats), np.uint8)
    keep[largest] = 1
    for k in range(1, len(stats)):
        if k == largest or stats[k, cv2.CC_STAT_AREA] < PART * stats[largest, cv2.CC_STAT_AREA]:
            continue
        kx, ky, kw, kh = stats[k, :4]
        gap_x = max(0, kx - (x + w), x - (kx + kw))
        gap_y = max(0, ky - (y + h), y - (ky + kh))
        keep[k] = np.hypot(gap_x, gap_y) <= NEAR * h
    return _labelled(labels, keep)


def _large_or_near(stats: np.ndarray, among: np.ndarray) -> np.ndarray:
    """Of the components ``among`` (n,) bool with their ``stats`` (n, 5), those at least ``PART``
    of the largest's area or within ``NEAR`` of its height of it -> (n,) bool."""
    areas = np.where(among, stats[:, cv2.CC_STAT_AREA], 0)
    largest = int(np.argmax(areas))
    x, y, w, h = stats[largest, :4]
    kx, ky, kw, kh = (stats[:, i] for i in range(4))
    gap = np.hypot(np.maximum(0, np.maximum(kx - (x + w), x - (kx + kw))),
                   np.maximum(0, np.maximum(ky - (y + h), y - (ky + kh))))
    return among & ((areas >= PART * areas[largest]) | (gap <= NEAR * h))


def _labelled(labels: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """Where ``labels`` (h, w) int32 is one of the ``chosen`` (n,) bool (or {0, 1}) labels -> (h, w)
    uint8 {0, 1}: by OpenCV's table lookup where the labels fit in a byte (5x NumPy's gather)."""
    chosen = chosen.astype(np.uint8)
    if len(chosen) > 256:
        return chosen[labels]
    table = np.zeros(256, np.uint8)
    table[:len(chosen)] = chosen
    return cv2.LUT(labels.astype(np.uint8), table)


def _fraction(labels: np.ndarray, support: np.ndarray, n: int, step: int = SCALE) -> np.ndarray:
    """Per label of ``labels`` (h, w) int32 (n labels), the fraction of its pixels where
    ``support`` (h, w) uint8 is set, read on every ``step``-th row and column -> (n,) float64
    (labels with no pixel read: 0)."""
    sub, sup = labels[::step, ::step], support[::step, ::step]
    total = np.bincount(sub.ravel(), minlength=n)
    inside = np.bincount(sub[sup > 0], minlength=n)
    return inside / np.maximum(total, 1)


def _filled(m: np.ndarray) -> np.ndarray:
    """``m`` (h, w) uint8 {0, 1} with its enclosed holes under ``HOLE`` of its area filled."""
    area = int(cv2.countNonZero(m))
    if not area:
        return m
    bx, by, bw, bh = cv2.boundingRect(m)                  # holes lie within the mask's bounding box
    x0, y0, x1, y1 = max(bx - 1, 0), max(by - 1, 0), min(bx + bw + 1, m.shape[1]), min(by + bh + 1, m.shape[0])
    sub = m[y0:y1, x0:x1]
    n, labels, stats, _ = cv2.connectedComponentsWithStats(1 - sub, connectivity=4)
    H, W = sub.shape
    x, y, w, h, a = (stats[:, i] for i in range(5))
    fill = (x > 0) & (y > 0) & (x + w < W) & (y + h < H) & (a < HOLE * area)
    fill[0] = False
    if not fill.any():
        return m
    out = m.copy()
    out[y0:y1, x0:x1] |= _labelled(labels, fill)
    return out


class Extractor:
    """Silhouettes of V views frame by frame: ``ViewMasks`` per view and, with several views and
    ``keep='subject'``, the capture volume's hull (``CaptureGrid``)."""

    def __init__(self, views: list[ViewMasks], grid: CaptureGrid | None, pool: ThreadPoolExecutor):
        self.views, self.grid, self.pool = views, grid, pool
        self.near: list[np.ndarray] = []          # the last frame's ``CaptureGrid.near`` per view

    def frame(self, frames: list[np.ndarray], write: Callable[[int, np.ndarray], None] | None = None) -> None:
        """The silhouettes of V (H_k, W_k, 3) uint8 frames, left in each view's ``inside`` (at
        1/``coarse``, of its box ``used``); with ``write``, each view's full-size silhouette
        (H_k, W_k) uint8 {0, 1} is refined along its outline and given to ``write(k, mask)`` in
        the view's thread."""
        def start(k: int) -> np.ndarray | None:
            small = self.views[k].foreground(frames[k])
            return self.grid.near(k, small) if self.grid is not None else None
        near = list(self.pool.map(start, range(len(self.views))))
        self.near = near if self.grid is not None else []
        occupied = self.grid.occupied(self.near) if self.grid is not None else None

        def finish(k: int) -> None:
            view = self.views[k]
            support = self.grid.support(k, occupied) if occupied is not None else None
            view.inside = view.select(support)
            if write is not None:
                write(k, view.full(view.refine(view.inside), view.box))
            view.used = view.box
            view.next_box(view.inside, support)
        list(self.pool.map(finish, range(len(self.views))))

    def seen_by_others(self, k: int) -> np.ndarray:
        """Where the other views' hull of the last frame puts the subject in view k (its support,
        ``CaptureGrid.support``); with fewer than 3 other views, whose hull is too loose, or
        without a hull, view k's own silhouette: (H_k // c, W_k // c) uint8 {0, 1} at the
        views' 1/c (``SCALE`` where the hull is used)."""
        if self.grid is None or len(self.views) <= 3:
            return self.coarse(k)
        return self.grid.support(k, self.grid.occupied(self.near, without=k))

    def coarse(self, k: int) -> np.ndarray:
        """View k's last silhouette at 1/``coarse`` over the whole image: (H_k // c, W_k // c) uint8 {0, 1}."""
        view = self.views[k]
        return view.full(view.inside, view.used, view.c)

    def update(self) -> None:
        """The backgrounds learn what the subjects of the last frames leave uncovered (``Background.update``)."""
        def one(k: int) -> None:
            view = self.views[k]
            rejected = view.raw & (1 - view.inside)          # raw foreground the subject left out
            view.background.update(view.frame, view.inside, rejected, view.used)
        list(self.pool.map(one, range(len(self.views))))


def _free_background(first: np.ndarray, samples: list[np.ndarray], masks: list[np.ndarray],
                     plate: np.ndarray | None, repaired: np.ndarray, seen: list[np.ndarray],
                     c: int) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel the mean of the samples (H // c, W // c, 3) uint8 (at 1/c) in which it is free
    of the person (``FREE_PX`` from their masks, (H // SCALE, W // SCALE) uint8 at the hull's
    1/SCALE), where there are at least 3 such samples; elsewhere ``first`` (H, W, 3) uint8. With
    a plate (H, W, 3) uint8, the plate is kept where it agrees with that mean, and where
    ``first`` repaired it (``repaired`` (H // c, W // c) bool) from the samples' median, the
    mean is taken; where the person seldom leaves and, as the other views see it (``seen``: per
    sample (H // SCALE, W // SCALE) uint8), stands in most samples (their median shows the
    person, and this view's masks may have missed it), the plate again. -> the background at
    full size (H, W, 3) uint8 (the mean brought to full size bilinearly) and at 1/c
    (H // c, W // c, 3) uint8 (the mean itself)."""
    h, w = samples[0].shape[:2]
    m = SCALE // c                                   # the masks' reduction of the samples
    total = np.zeros((h, w, 3), np.float32)
    count = np.zeros((h, w), np.float32)
    covered = np.zeros(masks[0].shape, np.float32)
    for img, mask, s in zip(samples, masks, seen):
        covered += s
        free = expand((cv2.dilate(mask, np.ones((FREE_PX // SCALE | 1,) * 2, np.uint8)) == 0).astype(np.uint8),
                      (h, w), m)
        cv2.accumulate(img, total, mask=free)
        cv2.accumulate(free, count)
    ok = count >= 3
    mean = cv2.convertScaleAbs(total / np.maximum(count, 1)[..., None])
    small = shrink(first, c).copy()
    back = np.zeros((h, w), bool)
    if plate is not None:
        plate_small = shrink(plate, c)
        d = cv2.absdiff(mean, plate_small)
        back = repaired & ~ok & (expand((covered > len(masks) / 2).astype(np.uint8), (h, w), m) > 0)
        small[back] = plate_small[back]
        ok &= (cv2.max(cv2.max(d[..., 0], d[..., 1]), d[..., 2]) >= AGREE) | repaired
    small[ok] = mean[ok]
    if c == 1:
        return small, small
    H, W = first.shape[:2]
    out = first.copy()
    if back.any():
        where = expand(back.astype(np.uint8), (H, W), c) > 0
        out[where] = plate[where]
    where = expand(ok.astype(np.uint8), (H, W), c) > 0
    out[where] = cv2.resize(mean, (W, H), interpolation=cv2.INTER_LINEAR)[where]
    return out, small


SOURCE = "recording.json"    # in a sequence written by ``write_sequence``: where its masks came from


def write_source(out: Path, src: Path, videos: dict[str, Path]) -> None:
    """``out/recording.json``: {"recording": the folder, "videos": {view: its video or image
    folder}}, absolute paths, so that a viewer can show each mask over its frame."""
    record = {"recording": str(src.resolve()), "videos": {v: str(Path(p).resolve()) for v, p in videos.items()}}
    write_bytes(out / SOURCE, json.dumps(record, indent=1) + "\n")


def source_videos(seq_dir: Path) -> dict[str, Path]:
    """The videos (or image folders) a sequence's masks came from, by view, where they still exist
    ({} for a sequence not written by ``torchtrack masks``)."""
    path = Path(seq_dir) / SOURCE
    if not path.is_file():
        return {}
    try:
        videos = json.loads(path.read_text()).get("videos", {})
    except (json.JSONDecodeError, AttributeError):
        log.warning("%s: unreadable; the video frames are not shown", path)
        return {}
    return {v: Path(p) for v, p in videos.items() if Path(p).exists()}


def _first_backgrounds(views, smalls, plates, sizes, pool, src, repair: bool,
                       c: int) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
    """Per view its first background (H, W, 3) uint8: the samples' median without a plate; with
    one, the plate repaired where it shows what has left (``background.PlateEvidence.left``).
    Both are worked out on the samples at 1/c (``smalls``) and brought to full size bilinearly,
    and returned with the pixels so made, (H // c, W // c) bool (``_free_background`` puts the
    samples' mean there wherever the person leaves them), and the plate (or None)."""
    def first(v: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        H, W = sizes[v]
        if plates[v] is None:
            return (cv2.resize(temporal_median(smalls[v]), (W, H), interpolation=cv2.INTER_LINEAR),
                    np.ones(smalls[v][0].shape[:2], bool), None)
        plate = next(iter(plates[v]))
        if plate.shape[:2] != sizes[v]:
            raise InputError(f"{plates[v].path}: the plate is {plate.shape[1]}x{plate.shape[0]}, "
                             f"the videos {W}x{H}")
        evidence = plate_evidence(shrink(plate, c), smalls[v])
        image, repaired = evidence.repaired(evidence.left() if repair else np.zeros_like(evidence.wrong))
        log.info("%s: %.1f %% of the plate of %s shows what has left: taken from the recording", src,
                 100 * float(repaired.mean()), v)
        if not repaired.any():
            return plate, repaired > 0, plate
        take = expand(repaired, (H, W), c) > 0
        out = plate.copy()
        out[take] = cv2.resize(image, (W, H), interpolation=cv2.INTER_LINEAR)[take]
        return out, repaired > 0, plate
    return dict(zip(views, pool.map(first, views)))


def write_sequence(src: str | Path, out: str | Path, options: MaskOptions, unit: str | None = None,
                   up: str | None = None, progress=None) -> Path:
    """Silhouettes of every view of a recording folder, written as a native sequence:
    ``out/masks/<view>/000000.png`` and the calibration converted to ``out/intri.yml``,
    ``extri.yml`` (with each view's image size). Frames of all views are taken in step; views with
    different frame counts are an InputError naming them. ``progress(i, n)`` is called per frame.
    OpenCV runs one thread inside each of ours meanwhile (``MaskOptions.threads`` of them)."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        return _write_sequence(Path(src), Path(out), options, unit, up, progress)
    finally:
        cv2.setNumThreads(threads)


def _write_sequence(src: Path, out: Path, options: MaskOptions, unit: str | None, up: str | None,
                    progress) -> Path:
    from torchtrack.io.calibration import read_calibration
    options.check()
    if not src.is_dir():
        raise InputError(f"{src}: recording folder not found")
    sources = recording_views(src)
    calib = read_calibration(src, unit=unit, up=up, dtype=torch.float64, detect=True)
    names = match_names(list(sources), list(calib.cameras.names), calib.source)
    sources = {names[v]: f for v, f in sources.items()}
    views = [v for v in calib.cameras.names if v in sources]
    counts = {v: sources[v].count for v in views}
    if len({n for n in counts.values() if n > 0}) > 1:
        raise InputError(f"{src}: views have different frame counts: "
                         + ", ".join(f"{v}={n}" for v, n in counts.items()) + " (dropped frames?)")
    total = max(counts.values())
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    workers = max(1, min(options.threads or cpus, len(views)))
    for f in sources.values():              # the cores shared by the views' decoders
        f.decoder_threads = max(1, cpus // workers)
    with ThreadPoolExecutor(workers) as pool:
        plates = {v: background_frames(src, v) for v in views}
        sizes = dict(zip(views, pool.map(lambda v: sources[v].size, views)))
        for v in views:
            if plates[v] is None:
                log.warning("%s: no background/%s.<ext>: the background is estimated from the recording itself",
                            src, v)
        cams = calib.cameras
        for v in views:
            H, W = (int(s) for s in cams.sizes[cams.names.index(v)])
            if (H, W) != (0, 0) and (H, W) != sizes[v]:
                raise InputError(f"{calib.source}: the image size of {v} ({W}x{H}) differs from its frames "
                                 f"({sizes[v][1]}x{sizes[v][0]})")
            cams.sizes[cams.names.index(v)] = torch.tensor(sizes[v])
        cams = cams.select(views)
        side = min(min(s) for s in sizes.values())
        c = options.coarse or max(k for k in (1, 2, 4) if k == 1 or side // k >= COARSE_SIDE)
        log.info("%s: foreground decided at 1/%d of the image size, outlines at full size", src, c)
        grid = pool.submit(CaptureGrid, cams) if options.keep == "subject" and len(views) >= 2 else None
        # the samples are kept at 1/c only: all that the first backgrounds, the samples' masks and
        # the free background need (a full-size background is made from them where it is needed)
        samples = dict(zip(views, pool.map(lambda v: sources[v].sample(options.samples, c), views)))
        firsts = _first_backgrounds(views, samples, plates, sizes, pool, src, options.repair, c)
        if grid is not None:
            grid = grid.result()
            log.info("%s: the capture volume's hull: %d voxels of %.0f mm", src, len(grid.points), 1000 * grid.voxel)
        # where the person is in each sample: at the hull's 1/SCALE, which is all that "free" needs
        vm = [ViewMasks(Background(shrink(firsts[v][0], c), options.threshold, options.shadows, SCALE // c),
                        samples[v][0].shape[:2], options, SCALE // c) for v in views]
        extractor = Extractor(vm, grid, pool)
        n_samples = min(len(samples[v]) for v in views)
        masks_of_samples, seen = [], []
        for i in range(n_samples):
            for view in vm:
                view.box = view.whole
            extractor.frame([samples[v][i] for v in views])
            masks_of_samples.append([extractor.coarse(k) for k in range(len(views))])
            seen.append(list(pool.map(extractor.seen_by_others, range(len(views)))))

        def free(k: int) -> Background:
            v = views[k]
            first, made, plate = firsts[v]
            image, small = _free_background(first, samples[v][:n_samples], [m[k] for m in masks_of_samples],
                                            plate, made, [s[k] for s in seen], c)
            return Background(image, options.threshold, options.shadows, c, small)
        vm = [ViewMasks(bg, sizes[v], options) for v, bg in zip(views, pool.map(free, range(len(views))))]
        extractor = Extractor(vm, grid, pool)
        samples.clear()
        masks_of_samples.clear()

        out.mkdir(parents=True, exist_ok=True)
        write_easymocap(cams, out / "intri.yml", out / "extri.yml")
        write_source(out, src, {v: sources[v].path for v in views})
        dirs = {v: out / "masks" / v for v in views}
        for d in dirs.values():
            d.mkdir(parents=True, exist_ok=True)
            for old in d.glob("*.png"):
                old.unlink()
        readers = {v: Prefetch(sources[v]) for v in views}
        n = 0
        try:
            while True:
                frames = [next(readers[v], None) for v in views]
                ended = [v for v, f in zip(views, frames) if f is None]
                if len(ended) == len(views):
                    break
                if ended:
                    raise InputError(f"{src}: views {', '.join(ended)} end at frame {n} while "
                                     f"{', '.join(v for v in views if v not in ended)} go on (dropped frames?)")
                for v, img in zip(views, frames):
                    if img.shape[:2] != sizes[v]:
                        raise InputError(f"{sources[v].path}: frame {n} is {img.shape[1]}x{img.shape[0]}, "
                                         f"the others {sizes[v][1]}x{sizes[v][0]}")

                def write(k: int, mask: np.ndarray, n: int = n) -> None:
                    write_bytes(dirs[views[k]] / f"{n:06d}.png", mask_png(mask))
                extractor.frame(frames, write)
                if n % UPDATE_EVERY == UPDATE_EVERY - 1:
                    extractor.update()
                n += 1
                if progress:
                    progress(n, max(total, n))
        finally:
            for r in readers.values():
                r.close()
    if n == 0:
        raise InputError(f"{src}: the recording has no frames")
    log.info("wrote %d frames x %d views of masks to %s", n, len(views), out / "masks")
    return out
