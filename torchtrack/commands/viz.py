"""Pictures of a track: the paper's Figure 3 (silhouettes with the model's occluding contour
superimposed, per view), a video of those overlays, and Figure 6 (x-coordinate of both feet
over the sequence, tracked against ground truth).

The contour drawn is the tracker's own: the samples of ``ContourTemplate`` at the finest
tracking level (same parts, same spacing, same ``samples_per_metre``) from
``occluding_contours`` of the fitted pose, projected with the full-resolution cameras, so a
drawn edge is exactly where the tracker looked for the silhouette edge. Consecutive samples of
one curve (a contour generator, a rim arc, the head's outline) are joined by line segments.

Colours (BGR): the person's left limbs blue, right limbs red, torso and head green; tracked
ankles are circles, ground-truth ankles crosses, in a lighter tone of the same side colour.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, fields
from pathlib import Path

import cv2
import numpy as np
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import JOINT_INDEX, PART_NAMES, BodyModel
from torchtrack.checks import InputError
from torchtrack.fit.contour import ContourTemplate, occluding_contours
from torchtrack.fit.tracker import TrackerConfig
from torchtrack.geometry.camera import Cameras
from torchtrack.io.sequence import Sequence
from torchtrack.io.track import Track

log = logging.getLogger(__name__)

#: BGR colours of the person's left side, right side and the centre (torso, head).
LEFT, RIGHT, CENTRE = (255, 150, 30), (40, 40, 240), (60, 210, 60)
BACKGROUND, FOREGROUND = 25, 150       # grey levels of the silhouette image
_ANKLES = [JOINT_INDEX["l_ankle"], JOINT_INDEX["r_ankle"]]
_MAX_GAP = 12.0                        # px: consecutive samples further apart are not joined


def part_colour(part: int) -> tuple[int, int, int]:
    """BGR colour of a part index: left limbs, right limbs, torso and head."""
    name = PART_NAMES[part]
    return LEFT if name.startswith("l_") else RIGHT if name.startswith("r_") else CENTRE


def _lighter(colour) -> tuple[int, int, int]:
    return tuple(int(c + 0.55 * (255 - c)) for c in colour)


def overlay(mask: np.ndarray, uv: np.ndarray, valid: np.ndarray, part: np.ndarray, kind: np.ndarray | None = None,
            truth_ankles: np.ndarray | None = None, ankles: np.ndarray | None = None,
            label: str | None = None) -> np.ndarray:
    """The silhouette with the model's occluding contour over it (paper Figure 3).

    mask: (H, W) uint8, foreground > 0;  uv: (N, 2) contour sample pixels;  valid: (N,) bool;
    part: (N,) part index of each sample (its colour);  kind: (N,) curve kind of each sample
    (``torchtrack.fit.contour`` GEN0 ... ELLIPSOID): with it, consecutive samples of one curve are
    joined by lines, without it only the samples are drawn;  truth_ankles, ankles: (2, 2)
    pixels of the (left, right) ankle, ground truth (crosses) and tracked (circles), NaN rows
    skipped;  label: text at the top left  ->  (H, W, 3) uint8 BGR image.
    The pixel nearest each valid sample always gets its part's colour (unless an ankle marker
    or the label is drawn over it, or a sample of a later part shares the pixel)."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask: expected (H, W), got {mask.shape}")
    uv, valid, part = np.asarray(uv, dtype=np.float64), np.asarray(valid, dtype=bool), np.asarray(part)
    if uv.shape != (len(valid), 2) or part.shape != valid.shape:
        raise ValueError(f"uv (N, 2), valid (N,), part (N,): got {uv.shape}, {valid.shape}, {part.shape}")
    H, W = mask.shape
    grey = np.where(mask > 0, FOREGROUND, BACKGROUND).astype(np.uint8)
    img = np.ascontiguousarray(np.repeat(grey[..., None], 3, axis=2))
    ok = valid & np.isfinite(uv).all(-1) & (np.abs(uv) < 1e5).all(-1)
    pix = np.round(np.where(ok[:, None], uv, 0)).astype(np.int64)
    if kind is not None:
        kind = np.asarray(kind)
        same = (part[1:] == part[:-1]) & (kind[1:] == kind[:-1]) & ok[1:] & ok[:-1]
        near = np.linalg.norm(uv[1:] - uv[:-1], axis=-1) < _MAX_GAP
        for i in np.nonzero(same & near)[0]:
            cv2.line(img, tuple(int(c) for c in pix[i]), tuple(int(c) for c in pix[i + 1]),
                     part_colour(int(part[i])), 1, cv2.LINE_8)
    inside = ok & (pix[:, 0] >= 0) & (pix[:, 0] < W) & (pix[:, 1] >= 0) & (pix[:, 1] < H)
    for p in np.unique(part[inside]):
        sel = inside & (part == p)
        img[pix[sel, 1], pix[sel, 0]] = part_colour(int(p))
    for pts, marker in ((truth_ankles, "cross"), (ankles, "circle")):
        if pts is None:
            continue
        for side, xy in zip((LEFT, RIGHT), np.asarray(pts, dtype=np.float64)):
            if not np.isfinite(xy).all() or (np.abs(xy) > 1e5).any():
                continue
            c = tuple(int(round(v)) for v in xy)
            if marker == "cross":
                cv2.drawMarker(img, c, _lighter(side), cv2.MARKER_CROSS, 11, 1, cv2.LINE_AA)
            else:
                cv2.circle(img, c, 6, side, 1, cv2.LINE_AA)
    if label:
        fs = 0.5 * min(1.0, max(0.65, W / 640))
        cv2.putText(img, label, (5, int(8 + 20 * fs)), cv2.FONT_HERSHEY_SIMPLEX, fs, (235, 235, 235), 1, cv2.LINE_AA)
    return img


@dataclass
class TrackContours:
    """The tracker's contour template for a track, and the cameras to draw it in.

    model: the track's sized body;  cams: the drawn views, full resolution, float64;
    template: N samples at the finest tracking level's density
    """
    model: BodyModel
    cams: Cameras
    template: ContourTemplate

    @staticmethod
    def of(seq: Sequence, track: Track, views: list[str]) -> "TrackContours":
        """The template of the tracker's finest level (``TrackerConfig.template``) with the track's
        configuration and image scale; tracks written before the scale was recorded use the
        scale at their first pose."""
        cfg = track.config or {}
        model = track.model(torch.float64)
        cams = seq.cameras.select(views).to(dtype=torch.float64)
        config = TrackerConfig(**{f.name: cfg[f.name] for f in fields(TrackerConfig) if f.name in cfg})
        px_per_m = cfg.get("pixels_per_metre")
        if px_per_m is None:
            track_cams = seq.cameras.select(list(track.views) or views).to(dtype=torch.float64)
            ref = track.poses[0, :3].double() if track.num_frames else torch.zeros(3, dtype=torch.float64)
            px_per_m = track_cams.pixels_per_metre(ref)
        return TrackContours(model, cams, config.template(model, track.parts, float(px_per_m), config.levels()[-1]))

    def contours(self, poses: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Contour samples of F poses in every view. poses: (F, 36)
        -> uv (F, V, N, 2) float64 pixels, valid (F, V, N) bool."""
        kin = forward_kinematics(self.model, poses.double())
        c = occluding_contours(self.model, kin, self.cams, self.template)
        return c.uv.numpy(), c.valid.numpy()

    def project(self, points: torch.Tensor) -> np.ndarray:
        """World points (F, M, 3) -> pixels (F, V, M, 2), NaN where a point is unknown."""
        return self.cams.project_known(points.double()).numpy()


def _check(seq: Sequence, track: Track, views: list[str] | None) -> list[str]:
    """Views to draw (default: the track's) checked against the sequence and the track's range."""
    views = seq.parse_views(list(views) if views else list(track.views))
    if track.num_frames == 0:
        raise InputError(f"the track of {track.sequence} has no frames")
    track.check_fits(seq.num_frames, seq.path)
    return views


def _frame_images(seq: Sequence, track: Track, tc: TrackContours, indices: list[int],
                  scale: tuple[float, float] | None = None) -> list[list[np.ndarray]]:
    """Overlays of track frames ``indices`` (positions in the track): [frame][view] BGR images.
    ``scale`` (sx, sy): draw each view at its own size times these factors (the mask resized, the
    pixels scaled as ``Cameras.scaled`` does), so that lines stay one crisp pixel wide in
    downscaled tiles and views of different sizes keep their proportions."""
    views = tc.cams.names
    idx = torch.tensor(indices, dtype=torch.long)
    uv, valid = tc.contours(track.poses[idx])
    tracked = tc.project(track.joints[idx][:, _ANKLES])                      # (F, V, 2, 2)
    truth = None
    if seq.groundtruth is not None:
        truth = tc.project(seq.groundtruth[idx + track.first_frame][:, _ANKLES])
    part, kind = tc.template.part.numpy(), tc.template.kind.numpy()
    out = []
    for n, i in enumerate(indices):
        f = track.first_frame + i
        row = []
        for v, view in enumerate(views):
            label = f"{view}  frame {f}"
            if view in track.views:
                label += f"  E_S {100 * float(track.es[i, list(track.views).index(view)]):.1f}%"
            mask = seq.mask(f, view)
            pts = [uv[n, v], None if truth is None else truth[n, v], tracked[n, v]]
            h, w = mask.shape
            size = (w, h) if scale is None else (max(1, round(w * scale[0])), max(1, round(h * scale[1])))
            if size != (w, h):
                sx, sy = size[0] / w, size[1] / h
                mask = (cv2.resize(mask * np.uint8(255), size, interpolation=cv2.INTER_AREA) > 127).astype(np.uint8)
                s = np.array([sx, sy])
                pts = [None if p is None else (p + 0.5) * s - 0.5 for p in pts]
            row.append(overlay(mask, pts[0], valid[n, v], part, kind, pts[1], pts[2], label))
        out.append(row)
    return out


def write_overlays(seq: Sequence, track: Track, out_dir: str | Path, frame: int | None = None,
                   views: list[str] | None = None) -> list[Path]:
    """One PNG per view, ``out_dir/overlay_<view>.png``, of sequence frame ``frame`` (default:
    the middle tracked frame); views default to the track's (any view of the sequence may be
    drawn). Returns the paths written."""
    views = _check(seq, track, views)
    if frame is None:
        frame = track.first_frame + track.num_frames // 2
    if not track.first_frame <= frame < track.first_frame + track.num_frames:
        raise InputError(f"--frame {frame}: the track covers frames {track.first_frame}-"
                         f"{track.first_frame + track.num_frames - 1}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tc = TrackContours.of(seq, track, views)
    images = _frame_images(seq, track, tc, [frame - track.first_frame])[0]
    paths = []
    for view, img in zip(views, images):
        path = out_dir / f"overlay_{view}.png"
        if not cv2.imwrite(str(path), img):
            raise InputError(f"{path}: cannot write the image")
        paths.append(path)
    log.info("wrote %d overlays of frame %d to %s", len(paths), frame, out_dir)
    return paths


def _even(x: float) -> int:
    return max(2, int(round(x / 2)) * 2)


def _tile(img: np.ndarray, w: int, h: int) -> np.ndarray:
    """img (at most h x w) at the top left of a black (h, w, 3) video tile: a view smaller than the
    largest keeps its size relative to the others (its own pixels, not stretched)."""
    if img.shape[:2] == (h, w):
        return img
    tile = np.zeros((h, w, 3), np.uint8)
    hh, ww = min(h, img.shape[0]), min(w, img.shape[1])
    tile[:hh, :ww] = img[:hh, :ww]
    return tile


def _open_writer(path: Path, fourcc: str, fps: float, size: tuple[int, int]):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, size)
    if not writer.isOpened():
        writer.release()
        return None
    return writer


def _readable(path: Path) -> bool:
    if not path.is_file() or path.stat().st_size == 0:
        return False
    cap = cv2.VideoCapture(str(path))
    try:
        ok, frame = cap.read()
        return bool(ok) and frame is not None
    finally:
        cap.release()


def write_video(seq: Sequence, track: Track, path: str | Path, views: list[str] | None = None,
                max_frames: int | None = None, max_width: int = 1280, chunk: int = 16) -> Path:
    """A video of the overlays of every tracked frame (at most ``max_frames``), the views tiled
    side by side and downscaled to at most ``max_width`` pixels wide; MP4 ('mp4v'), or MJPG in
    an .avi beside ``path`` when this OpenCV cannot write or read back mp4v. Returns the file
    written (checked non-empty and readable with ``cv2.VideoCapture``)."""
    views = _check(seq, track, views)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = track.num_frames if max_frames is None else max(1, min(track.num_frames, int(max_frames)))
    H, W = (int(s) for s in seq.cameras.select(views).sizes.max(0).values)
    scale = min(1.0, max_width / (len(views) * W))
    tw, th = _even(W * scale), _even(H * scale)
    size = (tw * len(views), th)
    fps = float(track.fps or 30.0)
    tc = TrackContours.of(seq, track, views)
    attempts = [(path, "mp4v"), (path.with_suffix(".avi"), "MJPG")]
    for target, fourcc in attempts:
        writer = _open_writer(target, fourcc, fps, size)
        if writer is None:
            log.warning("%s: OpenCV cannot open a %s video writer; trying the next codec", target, fourcc)
            continue
        try:
            for c0 in range(0, n, chunk):
                for row in _frame_images(seq, track, tc, list(range(c0, min(n, c0 + chunk))), (tw / W, th / H)):
                    tiles = [_tile(img, tw, th) for img in row]
                    writer.write(np.concatenate(tiles, axis=1))
        finally:
            writer.release()
        if _readable(target):
            if fourcc != "mp4v":
                log.warning("mp4v is not available in this OpenCV: wrote %s with MJPG instead of %s", target, path)
            log.info("wrote %s (%d frames, %dx%d, %s)", target, n, size[0], size[1], fourcc)
            return target
        log.warning("%s: the %s video cannot be read back; trying the next codec", target, fourcc)
        target.unlink(missing_ok=True)
    raise RuntimeError(f"{path}: OpenCV could write no readable video (tried mp4v and MJPG)")


def default_plot_view(seq: Sequence, track: Track) -> str:
    """vr03 (the paper's side view) when the sequence has it, else the first tracking view."""
    return "vr03" if "vr03" in seq.views else list(track.views)[0]


def plot_feet_x(seq: Sequence, track: Track, path: str | Path, view: str | None = None) -> Path:
    """The paper's Figure 6: x-coordinate (pixels, full resolution) of the left and right
    ankles in ``view`` (default ``default_plot_view``) over the tracked frames, estimates as
    lines and ground truth (when the sequence has it) as dashed lines with markers. PNG via
    matplotlib's Agg canvas (no pyplot, no global backend change). ImportError when
    matplotlib is missing."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as e:
        raise ImportError(f"the feet plot needs matplotlib (pip install 'torchtrack[plot]'): {e}") from None
    view = view or default_plot_view(seq, track)
    _check(seq, track, [view])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cams = seq.cameras.select([view]).to(dtype=torch.float64)
    frames = np.arange(track.first_frame, track.first_frame + track.num_frames)

    def feet_x(joints: torch.Tensor) -> np.ndarray:          # (F, 17, 3) -> (F, 2) u of the ankles
        return cams.project_known(joints[:, _ANKLES].double())[:, 0, :, 0].numpy()

    est = feet_x(track.joints)
    truth = feet_x(seq.groundtruth[frames]) if seq.groundtruth is not None else None
    fig = Figure(figsize=(8, 4.2), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    mark_every = max(1, len(frames) // 40)
    for k, (side, colour) in enumerate((("Left", "tab:blue"), ("Right", "tab:red"))):
        if truth is not None:
            ax.plot(frames, truth[:, k], linestyle="--", linewidth=1.0, marker="o", markersize=3.5,
                    markevery=mark_every, markerfacecolor="none", color=colour, alpha=0.8,
                    label=f"{side} ground truth")
        ax.plot(frames, est[:, k], linestyle="-", linewidth=1.6, color=colour, label=f"{side} estimate")
    ax.set_xlabel("Frames")
    ax.set_ylabel(f"x displacement (pixels, {view})")
    ax.set_title(f"Ankle x-coordinate in {view}: {track.sequence}")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=9)
    fig.tight_layout()
    fig.savefig(str(path))
    log.info("wrote %s", path)
    return path
