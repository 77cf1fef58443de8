"""A synthetic colour recording of a synthetic sequence, for testing ``torchtrack masks``.

From a sequence written by ``synthesize`` (whose masks are the truth), each view becomes a
colour video: a textured background (smooth colour noise and a floor-tile pattern, fixed per
view), the person in textured clothing with anti-aliased edges, soft foot shadows on the floor
(the outlines ``synthesize`` uses for its shadow artefacts), a global lighting flicker per
frame, optionally a white balance drifting over the recording, and Gaussian sensor noise,
MJPG-compressed. An empty-scene video per view and the
calibration as Pose2Sim TOML (``calib.toml``) complete the recording folder that ``torchtrack masks`` reads.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import PART_NAMES, BodyModel
from torchtrack.fit.render import render_silhouettes
from torchtrack.io.pose2sim import write_toml
from torchtrack.io.sequence import Sequence
from torchtrack.synth.synthesize import _floor_shadows


def _texture(rng: np.random.Generator, shape, colours: np.ndarray, scale: float) -> np.ndarray:
    """Smooth random blend of ``colours`` (K, 3): (H, W, 3) float32."""
    H, W = shape
    w = np.stack([cv2.GaussianBlur(rng.standard_normal((H, W)).astype(np.float32), (0, 0), scale)
                  for _ in range(len(colours))], -1)
    w = np.exp(4 * w / w.std())
    w /= w.sum(-1, keepdims=True)
    return w @ colours.astype(np.float32)


def write_recording(seq_dir: str | Path, out: str | Path, seed: int = 0, flicker: float = 0.08,
                    sensor_noise: float = 4.0, shadow: float = 0.55, background_frames: int = 10,
                    fps: float = 30.0, plate_person: tuple[float, float] | None = None, bystander: str | None = None,
                    plates: bool = True, white_balance: float = 0.0) -> Path:
    """Write ``out/videos/<view>.avi``, ``out/background/<view>.avi`` and ``out/calib.toml``.

    flicker: amplitude of the per-frame brightness gain; sensor_noise: std in grey levels;
    shadow: brightness factor inside the foot shadows (1 = none);  plate_person: a second person
    standing in the empty-scene videos (as when plates are taken at calibration), (dx, dy) metres
    from the first frame's pose, in every view;  bystander: a view in whose recording (only) a
    second figure, larger than the person, walks in at the image's left;  plates: write the
    empty-scene videos at all;  white_balance: the recording's red and blue gains drift apart
    linearly to 1 -/+ this by its last frame (as auto white balance does; the plates keep 1).
    Returns ``out``."""
    seq = Sequence.open(seq_dir, dtype=torch.float64)
    gt = json.loads((Path(seq_dir) / "groundtruth.json").read_text())
    body = BodyModel(gt["body"], dtype=torch.float64)
    poses = torch.tensor(gt["poses"], dtype=torch.float64)
    joints = forward_kinematics(body, poses).joints
    shadows = _floor_shadows(body, poses, joints, seq.cameras, 0.5) if shadow < 1 else None
    ghost = None
    if plate_person is not None:
        other = poses[:1].clone()
        other[0, :2] += torch.tensor(plate_person, dtype=other.dtype)
        ghost = [render_silhouettes(body, other, seq.cameras.select([v]), list(range(len(PART_NAMES))))[0, 0].numpy()
                 for v in seq.views]
    out = Path(out)
    for d in ("videos", "background") if plates else ("videos",):
        (out / d).mkdir(parents=True, exist_ok=True)
    write_toml(seq.cameras, out / "calib.toml")
    rng = np.random.default_rng([seed, 7])
    gains = 1 + flicker * np.sin(2 * np.pi * 0.23 * np.arange(seq.num_frames + background_frames) + rng.uniform(0, 6))
    fourcc = cv2.VideoWriter_fourcc(*"MJPG")
    for v, view in enumerate(seq.views):
        H, W = (int(s) for s in seq.cameras.sizes[v])
        bg = _texture(rng, (H, W), rng.uniform(40, 200, (4, 3)), 12.0)
        yy, xx = np.mgrid[:H, :W]
        bg *= (0.9 + 0.1 * (((xx // 40) + (yy // 40)) % 2))[..., None]          # floor tiles / wall panels
        clothes = _texture(rng, (H, W), rng.uniform(20, 235, (5, 3)), 3.0)
        writers = {name: cv2.VideoWriter(str(out / name / f"{view}.avi"), fourcc, fps, (W, H))
                   for name in (("videos", "background") if plates else ("videos",))}
        plate = bg.copy()
        if ghost is not None:
            other_clothes = _texture(rng, (H, W), rng.uniform(20, 235, (5, 3)), 3.0)
            a = cv2.GaussianBlur(ghost[v].astype(np.float32), (0, 0), 0.6)[..., None]
            plate = plate * (1 - a) + other_clothes * a

        def emit(name, img, gain):
            noisy = img * gain + rng.normal(0, sensor_noise, img.shape)
            writers[name].write(np.clip(noisy, 0, 255).astype(np.uint8))

        for f in range(background_frames if plates else 0):
            emit("background", plate, gains[seq.num_frames + f])
        for f in range(seq.num_frames):
            img = bg.copy()
            if shadows is not None:
                dark = np.zeros((H, W), np.float32)
                for poly in shadows[f, v]:
                    if np.isfinite(poly).all():
                        cv2.fillPoly(dark, [np.round(poly * 16).astype(np.int32)], 1.0, cv2.LINE_AA, shift=4)
                dark = cv2.GaussianBlur(dark, (0, 0), 2.0)
                img *= (1 - (1 - shadow) * dark)[..., None]
            alpha = cv2.GaussianBlur(seq.mask(f, view).astype(np.float32), (0, 0), 0.6)[..., None]
            img = img * (1 - alpha) + clothes * alpha
            if view == bystander:              # a figure near the camera, larger than the person, at the left
                x = int(W * (0.02 + 0.1 * f / max(seq.num_frames - 1, 1)))
                cv2.rectangle(img, (x, H // 4), (x + W // 7, H - H // 10), (60, 90, 160), -1)
                cv2.circle(img, (x + W // 14, H // 4 - W // 28), W // 24, (80, 120, 190), -1)
            t = white_balance * f / max(seq.num_frames - 1, 1)
            emit("videos", img, gains[f] * np.array([1 + t, 1.0, 1 - t]) if white_balance else gains[f])   # BGR
        for w in writers.values():
            w.release()
    return out
