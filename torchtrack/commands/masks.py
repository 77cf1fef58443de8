"""Silhouettes from video by background subtraction (``torchtrack masks``).

Frames in, binary masks out, OpenCV doing the work. Per view, a background model is built from
an empty-scene video or image when there is one, else from the recording itself (a temporal
median of up to ``samples`` frames spread over it, or MOG2/KNN trained on those frames):

* ``median``: each frame's global brightness is matched to the background's (the median
  per-pixel luminance ratio, which undoes lighting flicker); foreground is the colour distance
  to the background above a threshold: ``threshold``, or automatically 0.35 times the median
  distance of the pixels above the noise floor (4 times the frame's median distance, at least
  18 grey levels), so that an edge pixel less than about a third covered by the person, as
  optical blur leaves them, stays background; a pixel darker than the background by a
  factor in [0.3, 0.92] with the same chromaticity is a shadow and not foreground
  (Cucchiara et al.'s rule in normalized RGB).
* ``mog2`` / ``knn``: ``cv2.createBackgroundSubtractorMOG2``/``KNN`` with their shadow
  detection (shadow pixels, 127, are dropped), trained on the background frames and then
  applied without learning; frames are brightness-matched to the first background frame.

Then a morphological opening (speckle) and closing (gaps), the largest 8-connected component
with the components near it (within 10 % of its height, at least 2 % of its area: a head or a
limb cut off by an occluder or a thin neck), and holes smaller than 1 % of it filled.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from torchtrack.checks import InputError
from torchtrack.io.easymocap import write_easymocap

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".mpg", ".mpeg", ".m4v", ".wmv", ".webm", ".mts", ".mjpeg")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".pbm")
METHODS = ("median", "mog2", "knn")
FROZEN = 1e-9            # "learn nothing": OpenCV's KNN goes on learning when given exactly 0
NEAR, PART = 0.10, 0.02   # a component within 10 % of the person's height, of 2 % of its area, is kept too


@dataclass
class MaskOptions:
    """method: median | mog2 | knn;  threshold: colour distance (0-441) for median, 0 = automatic;
    shadows: suppress shadows;  open_px, close_px: structuring element diameters;
    keep: 'largest' component (and those near it) or 'all';  samples: frames for a background from the recording."""
    method: str = "median"
    threshold: float = 0.0
    shadows: bool = True
    open_px: int = 3
    close_px: int = 7
    keep: str = "largest"
    samples: int = 25

    def check(self) -> "MaskOptions":
        if self.method not in METHODS:
            raise InputError(f"--method {self.method!r}: expected one of {', '.join(METHODS)}")
        if self.keep not in ("largest", "all"):
            raise InputError(f"--keep {self.keep!r}: expected largest or all")
        if self.threshold < 0 or self.open_px < 0 or self.close_px < 0 or self.samples < 1:
            raise InputError("--threshold, --open and --close must be >= 0")
        return self


class Frames:
    """The colour frames of one view: a video file (any container OpenCV reads), an image, or a
    folder of images (sorted by name). ``count`` is the number of frames (-1 if the container
    does not say); iterating yields (H, W, 3) uint8 BGR arrays."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if self.path.is_dir():
            self.files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self.files:
                raise InputError(f"{self.path}: no images ({', '.join(IMAGE_SUFFIXES)})")
            self.count = len(self.files)
        elif self.path.suffix.lower() in IMAGE_SUFFIXES:
            self.files, self.count = [self.path], 1
        else:
            self.files = None
            cap = self._capture()
            self.count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            self.count = self.count if self.count > 0 else -1
            self.fps = cap.get(cv2.CAP_PROP_FPS)
            cap.release()

    def _capture(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise InputError(f"{self.path}: OpenCV cannot open this video")
        return cap

    def __iter__(self):
        if self.files is not None:
            for p in self.files:
                img = cv2.imread(str(p), cv2.IMREAD_COLOR)
                if img is None:
                    raise InputError(f"{p}: cannot read this image")
                yield img
            return
        cap = self._capture()
        try:
            while True:
                ok, img = cap.read()
                if not ok:
                    return
                yield img
        finally:
            cap.release()

    def sample(self, n: int) -> list[np.ndarray]:
        """Up to ``n`` frames spread evenly over the source."""
        step = max(1, self.count // n) if self.count > 0 else 1
        out = [img for i, img in enumerate(self) if i % step == 0]
        return out[:: max(1, len(out) // n)][:n]


def luminance(img: np.ndarray) -> np.ndarray:
    """(H, W, 3) BGR -> (H, W) float32 luminance (ITU-R BT.601 weights)."""
    return img.astype(np.float32) @ np.array([0.114, 0.587, 0.299], np.float32)


def brightness_gain(frame: np.ndarray, reference: np.ndarray) -> float:
    """The global gain of ``frame`` relative to ``reference`` (both (H, W, 3)): the median
    luminance ratio over pixels bright enough to measure (the person is a minority of them)."""
    lf, lr = luminance(frame), luminance(reference)
    ok = lr > 12
    return float(np.median(lf[ok] / lr[ok])) if ok.any() else 1.0


class Subtractor:
    """The background model of one view. background: frames (H, W, 3) of the empty scene (or of
    the recording, when there is none)."""

    def __init__(self, background: list[np.ndarray], options: MaskOptions):
        if not background:
            raise ValueError("no background frames")
        self.options = options
        self.reference = background[0]
        if options.method == "median":
            self.background = np.median(np.stack(background), axis=0).astype(np.float32)
            self.reference = self.background
            return
        if options.method == "mog2":
            self.model = cv2.createBackgroundSubtractorMOG2(history=max(50, len(background)), varThreshold=16,
                                                            detectShadows=options.shadows)
        else:
            self.model = cv2.createBackgroundSubtractorKNN(history=max(50, len(background)), dist2Threshold=400,
                                                           detectShadows=options.shadows)
        frames = background if len(background) >= 10 else background * (10 // len(background) + 1)
        for img in frames:
            self.model.apply(self._matched(img), learningRate=-1)

    def _matched(self, frame: np.ndarray) -> np.ndarray:
        gain = brightness_gain(frame, self.reference)
        return np.clip(frame.astype(np.float32) / max(gain, 1e-3), 0, 255).astype(np.uint8)

    def foreground(self, frame: np.ndarray) -> np.ndarray:
        """Raw foreground of one frame (H, W, 3) -> (H, W) bool, shadows excluded."""
        if self.options.method != "median":
            return self.model.apply(self._matched(frame), learningRate=FROZEN) == 255
        f = frame.astype(np.float32) / max(brightness_gain(frame, self.background), 1e-3)
        b = self.background
        dist = np.linalg.norm(f - b, axis=-1)
        threshold = self.options.threshold
        if not threshold:
            floor = max(18.0, 4.0 * float(np.median(dist)))                   # above the sensor noise
            above = dist[dist > floor]
            threshold = max(floor, 0.35 * float(np.median(above))) if above.size else floor
        fg = dist > threshold
        if self.options.shadows:
            sf, sb = f.sum(-1) + 1e-3, b.sum(-1) + 1e-3
            ratio = sf / sb
            chroma = np.linalg.norm(f / sf[..., None] - b / sb[..., None], axis=-1)
            fg &= ~((ratio > 0.3) & (ratio < 0.92) & (chroma < 0.035))
        return fg


def _disk(d: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d))


def clean_silhouette(fg: np.ndarray, options: MaskOptions) -> np.ndarray:
    """Morphological clean-up of a raw foreground (H, W) bool -> (H, W) uint8 in {0, 1}:
    opening, closing, the largest 8-connected component and the sizeable ones near it
    (``keep='largest'``), holes under 1 % of its area filled."""
    m = fg.astype(np.uint8)
    if options.open_px > 1:
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, _disk(options.open_px))
    if options.close_px > 1:
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, _disk(options.close_px))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return m
    if options.keep == "largest":
        largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        near = cv2.distanceTransform((labels != largest).astype(np.uint8), cv2.DIST_L2, 3)
        reach = NEAR * stats[largest, cv2.CC_STAT_HEIGHT]
        big = stats[:, cv2.CC_STAT_AREA] >= PART * stats[largest, cv2.CC_STAT_AREA]
        keep = [k for k in range(1, n) if k == largest or (big[k] and near[labels == k].min() <= reach)]
        m = np.isin(labels, keep).astype(np.uint8)
    area = int(m.sum())
    n, labels, stats, _ = cv2.connectedComponentsWithStats(1 - m, connectivity=4)
    H, W = m.shape
    for k in range(1, n):
        x, y, w, h, a = stats[k]
        if a < 0.01 * area and x > 0 and y > 0 and x + w < W and y + h < H:
            m[labels == k] = 1
    return m


# ---- a recording folder -> a native sequence -------------------------------------------------

def recording_views(src: Path) -> dict[str, Frames]:
    """The views of a recording folder: ``videos/<view>.<ext>`` or ``images/<view>/*``."""
    if (src / "videos").is_dir():
        files = sorted(p for p in (src / "videos").iterdir() if p.suffix.lower() in VIDEO_SUFFIXES)
        views = {p.stem: Frames(p) for p in files}
        where = src / "videos"
    elif (src / "images").is_dir():
        views = {d.name: Frames(d) for d in sorted((src / "images").iterdir()) if d.is_dir()}
        where = src / "images"
    else:
        raise InputError(f"{src}: a recording folder holds videos/<view>.<ext> or images/<view>/ (neither found)")
    if not views:
        raise InputError(f"{where}: no videos ({', '.join(VIDEO_SUFFIXES)}) or image folders")
    return views


def background_frames(src: Path, view: str) -> Frames | None:
    """``background/<view>.<ext>`` (an empty-scene video or image) or ``background/<view>/``."""
    folder = src / "background"
    if not folder.is_dir():
        return None
    if (folder / view).is_dir():
        return Frames(folder / view)
    for p in sorted(folder.iterdir()):
        if p.stem == view and p.suffix.lower() in VIDEO_SUFFIXES + IMAGE_SUFFIXES:
            return Frames(p)
    return None


def write_sequence(src: str | Path, out: str | Path, options: MaskOptions, unit: str | None = None,
                   up: str | None = None, progress=None) -> Path:
    """Silhouettes of every view of a recording folder, written as a native sequence (``io.sequence``):
    ``out/masks/<view>/000000.png`` and the calibration converted to ``out/intri.yml``,
    ``extri.yml``. Frames of all views are taken in step; views with different frame counts are
    an InputError naming them. ``progress(i, n)`` is called per frame."""
    from torchtrack.io.calibration import read_calibration
    src, out = Path(src), Path(out)
    options.check()
    if not src.is_dir():
        raise InputError(f"{src}: recording folder not found")
    sources = recording_views(src)
    calib = read_calibration(src, unit=unit, up=up, dtype=torch.float64, detect=True)
    cams = calib.cameras
    missing = [v for v in sources if v not in cams.names]
    if missing:
        raise InputError(f"{calib.source}: has no camera named {', '.join(missing)} (it has {', '.join(cams.names)})")
    views = [v for v in cams.names if v in sources]
    counts = {v: sources[v].count for v in views}
    if len({c for c in counts.values() if c > 0}) > 1:
        raise InputError(f"{src}: views have different frame counts: "
                         + ", ".join(f"{v}={n}" for v, n in counts.items()) + " (dropped frames?)")
    total = max(counts.values())
    subtractors, sizes = {}, {}
    for v in views:
        bg = background_frames(src, v)
        frames = (bg or sources[v]).sample(options.samples)
        if not frames:
            raise InputError(f"{(bg or sources[v]).path}: no frames")
        log.info("%s: background of %s from %s (%d frames, %s)", src, v, (bg or sources[v]).path, len(frames),
                 options.method)
        if bg is None:
            log.warning("%s: no background/%s.<ext>: the background is estimated from the recording itself, "
                        "which fails where the person stays in place", src, v)
        subtractors[v], sizes[v] = Subtractor(frames, options), frames[0].shape[:2]
        H, W = (int(s) for s in cams.sizes[cams.names.index(v)])
        if (H, W) != (0, 0) and (H, W) != sizes[v]:
            raise InputError(f"{calib.source}: the image size of {v} ({W}x{H}) differs from its frames "
                             f"({sizes[v][1]}x{sizes[v][0]})")
    for v in views:
        cams.sizes[cams.names.index(v)] = torch.tensor(sizes[v])
    out.mkdir(parents=True, exist_ok=True)
    write_easymocap(cams.select(views), out / "intri.yml", out / "extri.yml")
    dirs = {v: out / "masks" / v for v in views}
    for d in dirs.values():
        d.mkdir(parents=True, exist_ok=True)
        for old in d.glob("*.png"):
            old.unlink()
    iters = {v: iter(sources[v]) for v in views}
    n = 0
    while True:
        frames = {v: next(it, None) for v, it in iters.items()}
        ended = [v for v, f in frames.items() if f is None]
        if len(ended) == len(views):
            break
        if ended:
            raise InputError(f"{src}: views {', '.join(ended)} end at frame {n} while "
                             f"{', '.join(v for v in views if v not in ended)} go on (dropped frames?)")
        for v, img in frames.items():
            if img.shape[:2] != sizes[v]:
                raise InputError(f"{sources[v].path}: frame {n} is {img.shape[1]}x{img.shape[0]}, "
                                 f"the others {sizes[v][1]}x{sizes[v][0]}")
            mask = clean_silhouette(subtractors[v].foreground(img), options)
            cv2.imwrite(str(dirs[v] / f"{n:06d}.png"), mask * np.uint8(255))
        n += 1
        if progress:
            progress(n, max(total, n))
    if n == 0:
        raise InputError(f"{src}: the recording has no frames")
    log.info("wrote %d frames x %d views of masks to %s", n, len(views), out / "masks")
    return out

