"""A recording folder's videos -> a native sequence of silhouettes (``torchtrack masks``).

Two passes over the videos, the views of a frame in parallel threads (OpenCV releases the GIL):

1. **Background.** ``MaskOptions.samples`` frames spread over each video are kept. The first
   background is the plate (``background/<view>.<ext>``), repaired where it shows what has left
   (``background.PlateEvidence``: people who stood there when it was taken, moved objects), or,
   without a plate, the samples' median. The samples' silhouettes under it, chosen by the cameras
   together (``hull``), say where the person is in each sample; the background becomes, per
   pixel, the mean of the samples in which that pixel is free of the person (with a plate: where
   the plate disagrees with that mean), and stays the first one where the person never leaves.
2. **Masks.** Each frame's raw foreground (``background.Background``) within a box around where
   the subject was in the frame before, opened and closed; the components that the visual hull
   of all views supports are kept, cut to that support, small holes filled; every few frames the
   background learns what the subject leaves uncovered.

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

import cv2
import numpy as np
import torch

from torchtrack.checks import InputError
from torchtrack.io.easymocap import write_easymocap
from torchtrack.io.outputs import write_bytes, write_image
from torchtrack.silhouettes.background import AGREE, Background, plate_evidence, temporal_median
from torchtrack.silhouettes.frames import background_frames, recording_views
from torchtrack.silhouettes.hull import SCALE, CaptureGrid

log = logging.getLogger(__name__)

SUPPORTED = 0.5       # a component with at least this fraction of its pixels in the hull's support is the subject's
HOLE = 0.01           # enclosed holes under this fraction of the silhouette are filled
MARGIN = 0.15         # the box searched in a frame: the subject's box before, widened by this fraction + 40 px
UPDATE_EVERY = 4      # frames between background updates
FREE_PX = 41          # a sample's pixel this far from its subject mask is free of the person
NEAR, PART = 0.10, 0.02   # without a hull (one view): the largest component and those near it


@dataclass
class MaskOptions:
    """threshold: colour distance (0-441) above which a pixel is foreground, 0 = automatic;
    shadows: suppress shadows;  open_px, close_px: structuring element diameters;
    keep: 'subject' (what the cameras together support; one view: the largest component and
    those near it), 'largest' (that rule in every view) or 'all';  samples: frames per view for
    the background;  threads: views processed in parallel (0: one per CPU);  repair: repair the
    plates where they show what has left (``background.PlateEvidence``)."""
    threshold: float = 0.0
    shadows: bool = True
    open_px: int = 3
    close_px: int = 7
    keep: str = "subject"
    samples: int = 24
    threads: int = 0
    repair: bool = True

    def check(self) -> "MaskOptions":
        if self.keep not in ("subject", "largest", "all"):
            raise InputError(f"--keep {self.keep!r}: expected subject, largest or all")
        if self.threshold < 0 or self.open_px < 0 or self.close_px < 0 or self.samples < 1 or self.threads < 0:
            raise InputError("--threshold, --open, --close and --threads must be >= 0, --samples >= 1")
        return self


def _disk(d: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d))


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
    (x, y, w, h, multiples of ``hull.SCALE``), its raw foreground and squared colour distance."""

    def __init__(self, background: Background, size: tuple[int, int], options: MaskOptions):
        self.background, self.size, self.options = background, size, options
        self.box = self.whole = (0, 0, size[1] // SCALE * SCALE, size[0] // SCALE * SCALE)
        self.raw = np.zeros((0, 0), np.uint8)
        self.sq = np.zeros((0, 0), np.float32)
        self.threshold = 0.0
        self.used = self.box                      # the box the last frame was searched in (``raw``'s)

    def foreground(self, frame: np.ndarray) -> np.ndarray:
        """The opened and closed raw foreground of ``frame`` (H, W, 3) in the box, and at
        1/``SCALE`` over the whole image for the hull -> (H // SCALE, W // SCALE) uint8 {0, 1}."""
        x, y, w, h = self.box
        self.sq, self.threshold = self.background.distance(frame, self.box)
        m = (self.sq > self.threshold ** 2).astype(np.uint8)
        o = self.options
        if o.open_px > 1:
            m = cv2.morphologyEx(m, cv2.MORPH_OPEN, _disk(o.open_px))
        if o.close_px > 1:
            m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, _disk(o.close_px))
        self.raw = m
        small = np.zeros((self.size[0] // SCALE, self.size[1] // SCALE), np.uint8)
        small[y // SCALE:(y + h) // SCALE, x // SCALE:(x + w) // SCALE] = cv2.resize(
            m, (w // SCALE, h // SCALE), interpolation=cv2.INTER_AREA) > 0
        return small

    def select(self, support_small: np.ndarray | None) -> np.ndarray:
        """The subject's silhouette in the box from the raw foreground: with the hull's support
        (at 1/``SCALE``, whole image), the supported components within the support; without
        (None or empty), the largest component and those near it; small holes filled
        -> (h, w) uint8 {0, 1} in the box."""
        m = self.raw
        if self.options.keep == "all":
            return _filled(m)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        if n <= 1:
            return m.copy()
        if support_small is None or not support_small.any() or self.options.keep == "largest":
            return _filled(_largest_and_near(labels, stats))
        x, y, w, h = self.box
        support = cv2.resize(support_small[y // SCALE:(y + h) // SCALE, x // SCALE:(x + w) // SCALE], (w, h),
                             interpolation=cv2.INTER_NEAREST)
        keep = (_fraction(labels, support, n) >= SUPPORTED).astype(np.uint8)
        keep[0] = 0
        return _filled(keep[labels] & support)    # a bystander merged with the subject is cut where no view agrees

    def full(self, mask: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
        """A mask (h, w) of ``box`` (x, y, w, h) -> (H, W) uint8 of the whole image."""
        out = np.zeros(self.size, np.uint8)
        x, y, w, h = box
        out[y:y + h, x:x + w] = mask
        return out

    def next_box(self, mask: np.ndarray, support_small: np.ndarray | None) -> None:
        """The box the next frame is searched in: around the subject (``mask`` of this box) and
        its support, widened by ``MARGIN``; the whole image where there is neither."""
        x, y, w, h = self.box
        boxes = []
        pts = cv2.findNonZero(mask)
        if pts is not None:
            bx, by, bw, bh = cv2.boundingRect(pts)
            boxes.append((bx + x, by + y, bw, bh))
        if support_small is not None and support_small.any():
            bx, by, bw, bh = cv2.boundingRect(cv2.findNonZero(support_small))
            boxes.append((bx * SCALE, by * SCALE, bw * SCALE, bh * SCALE))
        if not boxes:
            self.box = self.whole
            return
        x0, y0 = min(b[0] for b in boxes), min(b[1] for b in boxes)
        x1, y1 = max(b[0] + b[2] for b in boxes), max(b[1] + b[3] for b in boxes)
        mx, my = int(MARGIN * (x1 - x0)) + 40, int(MARGIN * (y1 - y0)) + 40
        W, H = self.whole[2], self.whole[3]
        x0, y0 = max(0, x0 - mx) // SCALE * SCALE, max(0, y0 - my) // SCALE * SCALE
        x1, y1 = min(W, -(-(x1 + mx) // SCALE) * SCALE), min(H, -(-(y1 + my) // SCALE) * SCALE)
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
    return keep[labels]


def _fraction(labels: np.ndarray, support: np.ndarray, n: int, step: int = SCALE) -> np.ndarray:
    """Per label of ``labels`` (h, w) int32 (n labels), the fraction of its pixels where
    ``support`` (h, w) uint8 is set, read on every ``step``-th row and column -> (n,) float64
    (labels with no pixel read: 0)."""
    sub, sup = labels[::step, ::step], support[::step, ::step]
    total = np.bincount(sub.ravel(), minlength=n)
    inside = np.bincount(sub[sup > 0], minlength=n)
    return inside / np.maximum(total, 1)


def _filled(m: np.ndarray) -> np.ndarray:
    """``m`` (h, w) uint8 with its enclosed holes under ``HOLE`` of its area filled."""
    area = int(cv2.countNonZero(m))
    if not area:
        return m
    n, labels, stats, _ = cv2.connectedComponentsWithStats(1 - m, connectivity=4)
    H, W = m.shape
    x, y, w, h, a = (stats[:, i] for i in range(5))
    fill = (x > 0) & (y > 0) & (x + w < W) & (y + h < H) & (a < HOLE * area)
    fill[0] = False
    if not fill.any():
        return m
    return m | fill.astype(np.uint8)[labels]


class Extractor:
    """Silhouettes of V views frame by frame: ``ViewMasks`` per view and, with several views and
    ``keep='subject'``, the capture volume's hull (``CaptureGrid``)."""

    def __init__(self, views: list[ViewMasks], grid: CaptureGrid | None, pool: ThreadPoolExecutor):
        self.views, self.grid, self.pool = views, grid, pool

    def frame(self, frames: list[np.ndarray]) -> list[np.ndarray]:
        """V (H_k, W_k, 3) uint8 frames -> V (H_k, W_k) uint8 {0, 1} silhouettes."""
        smalls = list(self.pool.map(lambda vf: vf[0].foreground(vf[1]), zip(self.views, frames)))
        occupied = self.grid.occupied(smalls) if self.grid is not None else None

        def finish(k: int) -> np.ndarray:
            view = self.views[k]
            support = self.grid.support(k, occupied) if occupied is not None else None
            inside = view.select(support)
            view.used = view.box
            view.next_box(inside, support)
            return view.full(inside, view.used)
        return list(self.pool.map(finish, range(len(self.views))))

    def update(self, frames: list[np.ndarray], masks: list[np.ndarray]) -> None:
        """The backgrounds learn what the subjects leave uncovered (``Background.update``)."""
        def one(k: int) -> None:
            view = self.views[k]
            rejected = view.full(view.raw, view.used) & (1 - masks[k])    # raw foreground the subject left out
            view.background.update(frames[k], masks[k], rejected)
        list(self.pool.map(one, range(len(self.views))))


def _free_background(first: np.ndarray, samples: list[np.ndarray], masks: list[np.ndarray],
                     plate: bool) -> np.ndarray:
    """Per pixel the mean of the samples in which it is free of the person (``FREE_PX`` from
    their masks), where there are at least 3 such samples; elsewhere ``first``. With a plate,
    ``first`` is kept where it agrees with that mean."""
    total = np.zeros(first.shape, np.float32)
    count = np.zeros(first.shape[:2], np.float32)
    for img, m in zip(samples, masks):
        free = (cv2.dilate(m, np.ones((FREE_PX, FREE_PX), np.uint8)) == 0).astype(np.uint8)
        cv2.accumulate(img.astype(np.float32), total, mask=free)
        count += free
    ok = count >= 3
    mean = cv2.convertScaleAbs(total / np.maximum(count, 1)[..., None])
    out = first.copy()
    if plate:
        d = cv2.absdiff(mean, first)
        ok &= cv2.max(cv2.max(d[..., 0], d[..., 1]), d[..., 2]) >= AGREE
    out[ok] = mean[ok]
    return out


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


def _first_backgrounds(views, samples, plates, sizes, pool, src, repair: bool) -> dict[str, np.ndarray]:
    """Per view its first background (H, W, 3) uint8: the samples' median without a plate; with
    one, the plate repaired where it shows what has left (``background.PlateEvidence.left``)."""
    def first(v: str) -> np.ndarray:
        if plates[v] is None:
            return temporal_median(samples[v])
        plate = next(iter(plates[v]))
        if plate.shape[:2] != sizes[v]:
            raise InputError(f"{plates[v].path}: the plate is {plate.shape[1]}x{plate.shape[0]}, "
                             f"the videos {sizes[v][1]}x{sizes[v][0]}")
        evidence = plate_evidence(plate, samples[v])
        image, repaired = evidence.repaired(evidence.left() if repair else np.zeros_like(evidence.wrong))
        log.info("%s: %.1f %% of the plate of %s shows what has left: taken from the recording", src,
                 100 * float(repaired.mean()), v)
        return image
    return dict(zip(views, pool.map(first, views)))


def write_sequence(src: str | Path, out: str | Path, options: MaskOptions, unit: str | None = None,
                   up: str | None = None, progress=None) -> Path:
    """Silhouettes of every view of a recording folder, written as a native sequence:
    ``out/masks/<view>/000000.png`` and the calibration converted to ``out/intri.yml``,
    ``extri.yml`` (with each view's image size). Frames of all views are taken in step; views with
    different frame counts are an InputError naming them. ``progress(i, n)`` is called per frame."""
    from torchtrack.io.calibration import read_calibration
    src, out = Path(src), Path(out)
    options.check()
    if not src.is_dir():
        raise InputError(f"{src}: recording folder not found")
    sources = recording_views(src)
    calib = read_calibration(src, unit=unit, up=up, dtype=torch.float64, detect=True)
    names = match_names(list(sources), list(calib.cameras.names), calib.source)
    sources = {names[v]: f for v, f in sources.items()}
    views = [v for v in calib.cameras.names if v in sources]
    counts = {v: sources[v].count for v in views}
    if len({c for c in counts.values() if c > 0}) > 1:
        raise InputError(f"{src}: views have different frame counts: "
                         + ", ".join(f"{v}={n}" for v, n in counts.items()) + " (dropped frames?)")
    total = max(counts.values())
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    with ThreadPoolExecutor(max(1, min(options.threads or cpus, len(views)))) as pool:
        plates = {v: background_frames(src, v) for v in views}
        samples = dict(zip(views, pool.map(lambda v: sources[v].sample(options.samples), views)))
        for v in views:
            if not samples[v]:
                raise InputError(f"{sources[v].path}: no frames")
            if plates[v] is None:
                log.warning("%s: no background/%s.<ext>: the background is estimated from the recording itself",
                            src, v)
        sizes = {v: samples[v][0].shape[:2] for v in views}
        cams = calib.cameras
        for v in views:
            H, W = (int(s) for s in cams.sizes[cams.names.index(v)])
            if (H, W) != (0, 0) and (H, W) != sizes[v]:
                raise InputError(f"{calib.source}: the image size of {v} ({W}x{H}) differs from its frames "
                                 f"({sizes[v][1]}x{sizes[v][0]})")
            cams.sizes[cams.names.index(v)] = torch.tensor(sizes[v])
        cams = cams.select(views)
        grid = CaptureGrid(cams) if options.keep == "subject" and len(views) >= 2 else None
        if grid is not None:
            log.info("%s: the capture volume's hull: %d voxels of %.0f mm", src, len(grid.points), 1000 * grid.voxel)

        firsts = _first_backgrounds(views, samples, plates, sizes, pool, src, options.repair)
        vm = [ViewMasks(Background(firsts[v], options.threshold, options.shadows), sizes[v], options)
              for v in views]
        extractor = Extractor(vm, grid, pool)
        n_samples = min(len(samples[v]) for v in views)

        def sample_masks() -> list[list[np.ndarray]]:
            out = []
            for i in range(n_samples):
                for view in vm:
                    view.box = view.whole
                out.append(extractor.frame([samples[v][i] for v in views]))
            return out
        masks_of_samples = sample_masks()

        def repaired(k: int) -> np.ndarray:
            v = views[k]
            return _free_background(firsts[v], samples[v][:n_samples], [m[k] for m in masks_of_samples],
                                    plates[v] is not None)
        for k, bg in enumerate(pool.map(repaired, range(len(views)))):
            vm[k].background = Background(bg, options.threshold, options.shadows)
            vm[k].box = vm[k].whole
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
        iters = {v: iter(sources[v]) for v in views}
        n = 0
        while True:
            frames = list(pool.map(lambda v: next(iters[v], None), views))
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
            masks = extractor.frame(frames)
            list(pool.map(lambda km: write_image(dirs[views[km[0]]] / f"{n:06d}.png", km[1] * np.uint8(255),
                                                 [cv2.IMWRITE_PNG_BILEVEL, 1]), enumerate(masks)))
            if n % UPDATE_EVERY == UPDATE_EVERY - 1:
                extractor.update(frames, masks)
            n += 1
            if progress:
                progress(n, max(total, n))
    if n == 0:
        raise InputError(f"{src}: the recording has no frames")
    log.info("wrote %d frames x %d views of masks to %s", n, len(views), out / "masks")
    return out

