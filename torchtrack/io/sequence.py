"""A multi-view silhouette sequence on disk: native (EasyMocap-style) or CMU MoBo layout.

Native (README, Data layouts)::

    SEQ/intri.yml  SEQ/extri.yml  SEQ/masks/<view>/<frame>.png|jpg|pbm  [SEQ/groundtruth.json]

(or, instead of intri/extri.yml, another tool's calibration: calib.toml, calib/<view>.xml; ``io.calibration``)

MoBo::

    ROOT/moboBgSub/<subject>/<condition>/<view>_7/sil1NNNN.pbm

with SEQ the condition folder and the calibration in SEQ or any parent folder.
Masks are read lazily, one frame at a time; foreground is > 127. Views of different image sizes
are served on one canvas, padded right and bottom (``Sequence.masks``).
"""
from __future__ import annotations

import json
import logging
import math
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from torchtrack.body.model import JOINT_NAMES
from torchtrack.checks import InputError
from torchtrack.geometry.camera import Cameras
from torchtrack.io.calibration import KINDS, find_calibration, read_calibration

log = logging.getLogger(__name__)

MASK_SUFFIXES = (".png", ".jpg", ".jpeg", ".pbm", ".pgm", ".bmp")
DEFAULT_VIEWS = ("vr03", "vr05", "vr07", "vr13")


def _foreground(img: np.ndarray) -> np.ndarray:
    """A mask's foreground: above half its largest value's range -- 1 where the values stop at 1
    (masks saved as 0/1), 255 where they stop at 255 (0/255, also in a 16-bit file), else the
    type's largest (0/65535) -- (H, W) bool."""
    top = int(img.max()) if img.size else 0
    full = 1 if top <= 1 else 255 if top <= 255 else int(np.iinfo(img.dtype).max) if img.dtype.kind in "ui" else top
    return img > full / 2


@dataclass
class Sequence:
    """An opened sequence.

    cameras: every calibrated view that has masks;  frames: view -> sorted mask files;
    groundtruth: (F, 17, 3) world joints in ``JOINT_NAMES`` order, NaN where unknown, or None
    """
    path: Path
    layout: str
    cameras: Cameras
    frames: dict
    fps: float = 30.0
    groundtruth: torch.Tensor | None = None
    _flip: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def views(self) -> list[str]:
        return list(self.cameras.names)

    @property
    def num_frames(self) -> int:
        return len(next(iter(self.frames.values())))

    def default_views(self) -> list[str]:
        """vr03, vr05, vr07, vr13 (the paper's four views) when present, else all views."""
        return list(DEFAULT_VIEWS) if all(v in self.views for v in DEFAULT_VIEWS) else self.views

    def parse_views(self, text: str | list[str] | None) -> list[str]:
        """A comma-separated view list (a user's ``--views``: each view once) or a list (None: the
        defaults), checked against the sequence."""
        if not text:
            return self.default_views()
        views = [v.strip() for v in (text.split(",") if isinstance(text, str) else text) if v.strip()]
        bad = [v for v in views if v not in self.views]
        if bad or not views:
            raise InputError(f"{self.path}: no view named {', '.join(bad) or repr(text)} "
                             f"(views: {', '.join(self.views)})")
        twice = sorted({v for v in views if views.count(v) > 1}) if isinstance(text, str) else []
        if twice:       # a user's --views naming a camera twice would count it as two (and pick a DOF set for more)
            raise InputError(f"--views {','.join(views)}: {', '.join(twice)} named more than once")
        return views

    def canvas(self, views: list[str] | None = None) -> tuple[int, int]:
        """(H, W) of the masks ``masks`` gives for these views: the largest height and width among
        their images."""
        sizes = self.cameras.select(views or self.views).sizes
        return int(sizes[:, 0].max()), int(sizes[:, 1].max())

    def masks(self, frame: int, views: list[str] | None = None) -> torch.Tensor:
        """Binary silhouettes of one frame: (V, H, W) uint8 in {0, 1}, on one canvas (``canvas``).

        Views of different image sizes (e.g. cameras of two models) are padded with zeros on the
        right and bottom, so every view's pixel (u, v) stays where its calibration puts it
        (intrinsics unchanged) and the stack stays one tensor. Pixels past a view's own image
        (``cameras.sizes``) are background to the edge search, as off-image pixels are, and are
        left out of E_S (``fit.render``) and of the pyramid's levels (``fit.tracker.cropped_pyramid``)."""
        views = views or self.views
        H, W = self.canvas(views)
        out = np.zeros((len(views), H, W), np.uint8)
        for i, v in enumerate(views):
            m = self.mask(frame, v)
            out[i, :m.shape[0], :m.shape[1]] = m
        return torch.from_numpy(out)

    def stream(self, frames, views: list[str] | None = None, ahead: int = 3):
        """The masks of ``frames`` in order, as ``masks`` gives them, read ``ahead`` frames in
        advance on a background thread (cv2 releases the GIL while decoding), so at most
        ``ahead + 1`` frames are held however long the sequence. Yields (V, H, W) uint8."""
        frames = iter(frames)
        with ThreadPoolExecutor(1, thread_name_prefix="masks") as pool:
            pending = deque()
            for f in frames:
                pending.append(pool.submit(self.masks, f, views))
                if len(pending) > ahead:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()

    def mask(self, frame: int, view: str) -> np.ndarray:
        """One silhouette (H, W) uint8 in {0, 1}, from a mask saved as users save them: grey or
        colour, 8 or 16 bits, foreground 1, 255 or 65535 (``_foreground``)."""
        path = self.frames[view][frame]
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)          # an 8-bit grey PNG as is: faster
        if img is not None and img.ndim == 3:                      # colour: its grey, at its own depth
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
        if img is None:
            raise InputError(f"{path}: cannot read this mask image")
        h, w = (int(s) for s in self.cameras.sizes[self.cameras.names.index(view)])
        if img.shape != (h, w):
            raise InputError(f"{path}: mask is {img.shape[1]}x{img.shape[0]}, calibration says {w}x{h}")
        fg = _foreground(img)
        if view not in self._flip:
            self._flip[view] = bool(fg.mean() > 0.5) if self.layout == "mobo" else False
            if self._flip[view]:
                log.warning("%s: foreground is the majority class in view %s; inverting its masks", self.path, view)
        return (fg != self._flip[view]).astype(np.uint8)

    @staticmethod
    def open(path: str | Path, dtype=torch.float32) -> "Sequence":
        """Open a sequence folder of either layout; raises InputError naming what is wrong."""
        path = Path(path)
        if not path.is_dir():
            raise InputError(f"{path}: sequence folder not found")
        if (path / "masks").is_dir():
            layout, frames, calib_dir = "native", _native_frames(path / "masks"), path
        else:
            frames = _mobo_frames(path)
            if not frames:
                raise InputError(f"{path}: neither a native sequence (no masks/ folder) nor a MoBo condition "
                                 f"folder (no <view>_7/ folders of sil*.pbm)")
            layout, calib_dir = "mobo", _find_calibration(path)
        counts = {v: len(f) for v, f in frames.items()}
        if len(set(counts.values())) != 1:
            raise InputError(f"{path}: views have different frame counts: "
                             + ", ".join(f"{v}={n}" for v, n in counts.items()))
        sizes = {}
        for v, files in frames.items():
            img = cv2.imread(str(files[0]), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise InputError(f"{files[0]}: cannot read this mask image")
            sizes[v] = img.shape
        calib = read_calibration(calib_dir, image_sizes=sizes, dtype=dtype,    # or another tool's
                                 strict=calib_dir != path)
        cams = calib.cameras
        views = [v for v in cams.names if v in frames]
        if not views:
            raise InputError(f"{path}: no calibrated view has masks (calibration: {', '.join(cams.names)}; "
                             f"masks: {', '.join(frames)})")
        cams = cams.select(views)
        for v, hw in zip(views, cams.sizes.tolist()):
            if tuple(hw) != tuple(sizes[v]):
                raise InputError(f"{calib.source}: the image size of {v} ({hw[1]}x{hw[0]}) differs from its "
                                 f"masks ({sizes[v][1]}x{sizes[v][0]})")
        seq = Sequence(path, layout, cams, {v: frames[v] for v in views})
        gt = path / "groundtruth.json"
        if gt.is_file():
            seq.fps, seq.groundtruth = _read_groundtruth(gt, seq.num_frames, dtype)
        return seq


def _native_frames(masks: Path) -> dict:
    frames = {}
    for d in sorted(p for p in masks.iterdir() if p.is_dir()):
        files = sorted(p for p in d.iterdir() if p.suffix.lower() in MASK_SUFFIXES)
        if files:
            frames[d.name] = files
    if not frames:
        raise InputError(f"{masks}: no view folders with mask images ({', '.join(MASK_SUFFIXES)})")
    return frames


def _mobo_frames(path: Path) -> dict:
    frames = {}
    for d in sorted(p for p in path.iterdir() if p.is_dir() and p.name.endswith("_7")):
        files = sorted(p for p in d.iterdir() if p.suffix.lower() == ".pbm")
        if files:
            frames[d.name[:-2]] = files
    return frames


def _find_calibration(path: Path) -> Path:
    for d in [path, *path.resolve().parents]:
        if find_calibration(d, strict=d != path):
            return d
    raise InputError(f"{path}: no calibration ({KINDS}) in this folder or any parent folder")


def _read_groundtruth(path: Path, num_frames: int, dtype) -> tuple[float, torch.Tensor]:
    """groundtruth.json (README, Data layouts) -> fps and (F, 17, 3) in JOINT_NAMES order, NaN
    where null."""
    try:
        data = json.loads(path.read_text())
        names = data["joint_names"]
        rows = data["joints3d"]
        missing = [n for n in JOINT_NAMES if n not in names]
        if missing:
            raise InputError(f"{path}: joint_names lacks {', '.join(missing)}")
        if len(rows) != num_frames:
            raise InputError(f"{path}: has {len(rows)} frames, the masks have {num_frames}")
        order = [names.index(n) for n in JOINT_NAMES]
        out = np.full((len(rows), len(JOINT_NAMES), 3), np.nan)
        for f, row in enumerate(rows):
            for j, src in enumerate(order):
                if src < len(row) and row[src] is not None:
                    out[f, j] = row[src]
        fps = 30.0 if data.get("fps") is None else float(data["fps"])      # absent or null: 30
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as e:
        raise InputError(f"{path}: not a groundtruth file ({type(e).__name__}: {e})") from None
    if not (math.isfinite(fps) and fps > 0):
        raise InputError(f"{path}: fps is {data.get('fps')!r}; a frame rate must be a positive number")
    return fps, torch.tensor(out, dtype=dtype)
