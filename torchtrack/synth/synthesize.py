"""Synthetic MoBo-like sequences with ground truth (``torchtrack synth``).

A subject walks on a treadmill at the world origin facing +x (``torchtrack.body.model``) and is seen by a rig
shaped like CMU MoBo's: six 640x486 cameras about 5 m from the treadmill centre, with lens
distortion. The motion is the built-in gait (``torchtrack.synth.gait``) or a BVH file, whose
17 joints are put on the treadmill (forward progression and heading removed) and fitted by
a full-DOF pose per frame. Silhouettes are rendered from a body that is *not* the tracker's
default (seeded perturbation of lengths and girths), with background-subtraction artefacts
of a chosen level: boundary jitter, holes, blobs, foot shadows on the floor and a handrail
in front of the subject (it hides a band of the body in the frontal views). Ground truth is
the 17 joints of the rendered body.
"""
from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from torchtrack.body.fit import pose_from_joints, shape_from_joints
from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import (DOF_INDEX, DOF_NAMES, JOINT_INDEX, JOINT_NAMES, PART_NAMES, BodyModel, default_shape,
                                   standing_pelvis_height)
from torchtrack.checks import InputError
from torchtrack.fit.render import render_silhouettes
from torchtrack.geometry.camera import Cameras
from torchtrack.io.bvh import motion_joints, read_bvh
from torchtrack.io.easymocap import write_easymocap
from torchtrack.io.outputs import write_bytes, write_image
from torchtrack.synth.gait import PRESETS, foot_heights, gait_poses

logger = logging.getLogger(__name__)

IMAGE_SIZE = (486, 640)          # (H, W) of MoBo's cameras
SUBJECT, CONDITIONS = "synth01", {"slow": "slowWalk", "fast": "fastWalk"}


@dataclass(frozen=True)
class RigCamera:
    """One camera of the rig: centre at ``distance`` from the treadmill centre in the floor
    plane at azimuth ``azimuth`` (degrees from +x towards +y), ``height`` above the floor,
    looking at ``target`` (metres); focal lengths and principal point in pixels; k1, k2."""
    name: str
    azimuth: float
    distance: float
    height: float
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float
    k2: float
    target: tuple = (0.0, 0.0, 0.88)


#: The six MoBo-like views: vr03 the right side, vr05 front-right at ~45 deg, vr07 the front,
#: vr13 rear-right oblique, vr16 high front-left, vr17 high rear-left.
RIG = (
    RigCamera("vr03", -90.0, 4.75, 1.15, 995.0, 998.0, 314.0, 247.0, -0.150, 0.070),
    RigCamera("vr05", -46.0, 4.80, 1.35, 990.0, 1004.0, 326.0, 244.0, -0.125, 0.010),
    RigCamera("vr07", 2.0, 4.85, 1.30, 1012.0, 999.0, 315.0, 249.0, -0.110, 0.045),
    RigCamera("vr13", -134.0, 4.80, 1.45, 987.0, 981.0, 324.0, 241.0, -0.100, 0.030, (0.0, 0.0, 0.85)),
    RigCamera("vr16", 46.0, 4.35, 2.60, 972.0, 955.0, 310.0, 242.0, -0.175, 0.012, (0.0, 0.0, 0.80)),
    RigCamera("vr17", 135.0, 4.55, 2.40, 960.0, 960.0, 320.0, 240.0, -0.145, 0.020, (0.0, 0.0, 0.82)),
)
VIEWS = tuple(c.name for c in RIG)

#: The handrail at the front of the treadmill: a horizontal bar (x, y range, z, radius), metres.
HANDRAIL = (0.55, (-0.40, 0.40), 0.95, 0.012)


def mobo_rig(views: list[str] | str | None = None, distortion: bool = True, dtype=torch.float64) -> Cameras:
    """The synthetic rig's cameras (all six, or the named ones in that order; a comma-separated
    string is accepted)."""
    if isinstance(views, str):
        views = [v.strip() for v in views.split(",") if v.strip()]
    names = list(views) if views else list(VIEWS)
    bad = [v for v in names if v not in VIEWS]
    if bad:
        raise InputError(f"--views: unknown view {', '.join(bad)} (the rig has {', '.join(VIEWS)})")
    Ks, Ds, Rs, Ts = [], [], [], []
    for name in names:
        c = next(r for r in RIG if r.name == name)
        az = math.radians(c.azimuth)
        centre = np.array([c.distance * math.cos(az), c.distance * math.sin(az), c.height])
        fwd = np.asarray(c.target) - centre
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, (0.0, 0.0, 1.0))
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        R = np.stack([right, down, fwd])
        Rs.append(R)
        Ts.append(-R @ centre)
        Ks.append([[c.fx, 0.0, c.cx], [0.0, c.fy, c.cy], [0.0, 0.0, 1.0]])
        Ds.append([c.k1, c.k2, 0.0, 0.0, 0.0] if distortion else [0.0] * 5)
    t = lambda a: torch.tensor(np.asarray(a, dtype=np.float64), dtype=dtype)
    return Cameras(names, t(Ks), t(Ds), t(Rs), t(Ts), torch.tensor([IMAGE_SIZE] * len(names)))


# ---- the body ----------------------------------------------------------------------------

_LENGTHS = ("thigh_length", "calf_length", "upper_arm_length", "lower_arm_length", "hand_length",
            "torso_length", "neck_to_head", "ankle_to_toe", "hip_half_width", "shoulder_half_width")


def perturbed_shape(rng: np.random.Generator, base: dict[str, float] | None = None,
                    lengths: float = 0.05, girths: float = 0.10) -> dict[str, float]:
    """A body unlike the tracker's default: each segment length scaled by 1 +- ``lengths``,
    each girth (and the head's semi-axes) by 1 +- ``girths`` (uniform). ``base`` defaults to
    ``default_shape`` of a height drawn in [1.68, 1.84] m."""
    shape = dict(base) if base is not None else default_shape(float(rng.uniform(1.68, 1.84)))
    for k in _LENGTHS:
        shape[k] *= 1 + rng.uniform(-lengths, lengths)
    for k in sorted(shape):
        if k.endswith(("_a", "_b", "_c")):
            shape[k] *= 1 + rng.uniform(-girths, girths)
    shape["pelvis_height"] = standing_pelvis_height(shape)
    return shape


#: Builds unlike the average one (``synthesize(build=...)``): factors on girths (and the head)
#: and on segment lengths, applied after the random perturbation.
BUILDS = {
    "average": {},
    "slim": {"girth": 0.85},
    "heavy": {"girth": 1.25},
    "long-legged": {"thigh_length": 1.08, "calf_length": 1.08, "torso_length": 0.92},
    "short-legged": {"thigh_length": 0.92, "calf_length": 0.92, "torso_length": 1.08},
}


def apply_build(shape: dict[str, float], build: str) -> dict[str, float]:
    """The shape with the factors of ``BUILDS[build]``."""
    out = dict(shape)
    for key, factor in BUILDS[build].items():
        for k in ([k for k in out if k.endswith(("_a", "_b", "_c"))] if key == "girth" else [key]):
            out[k] *= factor
    out["pelvis_height"] = standing_pelvis_height(out)
    return out


# ---- motion ------------------------------------------------------------------------------

def _smooth(x: np.ndarray, window: int) -> np.ndarray:
    """Moving average over the first axis with edge padding (window made odd)."""
    window = max(1, window | 1)
    if window == 1 or x.shape[0] < 2:
        return x.copy()
    pad = window // 2
    xp = np.concatenate([np.repeat(x[:1], pad, 0), x, np.repeat(x[-1:], pad, 0)])
    c = np.cumsum(np.concatenate([np.zeros_like(x[:1]), xp]), 0)
    return (c[window:] - c[:-window]) / window


def treadmill(joints: np.ndarray, fps: float, window_s: float = 1.0) -> np.ndarray:
    """Remove forward progression and heading: joints (F, 17, 3) -> (F, 17, 3) with the
    pelvis oscillating about x = y = 0 and the subject facing +x on average (the pelvis
    trajectory and the heading, from the hips, are smoothed over ``window_s`` and removed)."""
    w = int(round(window_s * fps))
    pelvis = _smooth(joints[:, JOINT_INDEX["pelvis"], :2], w)
    left = joints[:, JOINT_INDEX["l_hip"], :2] - joints[:, JOINT_INDEX["r_hip"], :2]
    heading = np.unwrap(np.arctan2(-left[:, 0], left[:, 1]))
    heading = _smooth(heading[:, None], w)[:, 0]
    c, s = np.cos(-heading), np.sin(-heading)
    xy = joints[..., :2] - pelvis[:, None]
    out = joints.copy()
    out[..., 0] = c[:, None] * xy[..., 0] - s[:, None] * xy[..., 1]
    out[..., 1] = s[:, None] * xy[..., 0] + c[:, None] * xy[..., 1]
    return out


def _fill_missing(joints: np.ndarray, source: str) -> np.ndarray:
    """Stand-ins for joints a BVH lacks entirely (toe tips, neck, head) so the body can be sized."""
    j = joints.copy()
    J = JOINT_INDEX
    for s in "lr":
        if np.isnan(j[:, J[f"{s}_toe"]]).all():
            j[:, J[f"{s}_toe"]] = j[:, J[f"{s}_ankle"]] + (0.14, 0.0, -0.04)
            logger.warning("%s: no %s_toe in the motion; placing it 14 cm in front of the ankle", source, s)
    if np.isnan(j[:, J["neck"]]).all():
        j[:, J["neck"]] = 0.5 * (j[:, J["l_shoulder"]] + j[:, J["r_shoulder"]])
        logger.warning("%s: no neck in the motion; using the mid-shoulder point", source)
    if np.isnan(j[:, J["head"]]).all():
        j[:, J["head"]] = j[:, J["neck"]] + (0.0, 0.0, 0.17)
        logger.warning("%s: no head in the motion; placing it 17 cm above the neck", source)
    return j


def _bvh_motion(path: Path, frames: int, start: int, fps: float, rng, unit: str | None, build: str,
                body_model: str = "paper"):
    """Poses (F, 36) of the body ``body_model`` (``body.model.MODELS``: the bending one's trunk
    bends as the BVH's spine) and the rendered body (the BVH's lengths, of ``build``) of a BVH motion."""
    motion = read_bvh(path, unit=unit)
    joints = motion_joints(motion, fps=fps)
    available = joints.shape[0] - start
    if available <= 0:
        raise InputError(f"{path}: has {joints.shape[0]} frames at {fps:g} fps, cannot start at frame {start}")
    if frames > available:
        logger.warning("%s: only %d frames from frame %d at %g fps; writing those", path, available, start, fps)
        frames = available
    joints = _fill_missing(treadmill(joints, fps), str(path))[start:start + frames]
    fit_model = BodyModel(shape_from_joints(torch.tensor(joints)), dtype=torch.float64)
    t0 = time.perf_counter()
    poses = pose_from_joints(fit_model, torch.tensor(joints, dtype=torch.float64), body_model=body_model)
    fitted = forward_kinematics(fit_model, poses).joints.numpy()
    err = np.nanmean(np.linalg.norm(fitted - joints, axis=-1))
    logger.info("%s: fitted %d poses in %.2f s (mean joint residual %.1f mm)", path, frames,
                time.perf_counter() - t0, 1000 * err)
    body = BodyModel(apply_build(perturbed_shape(rng, fit_model.shape, lengths=0.0), build), dtype=torch.float64)
    low = foot_heights(body, poses).min(-1).values
    poses[:, DOF_INDEX["tz"]] -= float(low.median())          # feet on the floor
    return poses, body, f"{path.name} frames {start}-{start + frames - 1} at {fps:g} fps"


# ---- background-subtraction artefacts ----------------------------------------------------

def _floor_shadows(body: BodyModel, poses: torch.Tensor, joints: torch.Tensor, cams: Cameras,
                   level: float) -> np.ndarray:
    """Pixel outlines of the foot shadows: (F, V, 2, M, 2), NaN for a foot off the floor."""
    M = 24
    heights = foot_heights(body, poses).numpy()                              # (F, 2)
    J = joints.numpy()
    phi = np.linspace(0, 2 * math.pi, M, endpoint=False)
    pts = np.zeros((J.shape[0], 2, M, 3))
    for k, s in enumerate("lr"):
        ank, toe = J[:, JOINT_INDEX[f"{s}_ankle"], :2], J[:, JOINT_INDEX[f"{s}_toe"], :2]
        d = toe - ank
        length = np.linalg.norm(d, axis=-1, keepdims=True).clip(min=1e-3)
        u = d / length
        v = np.stack([-u[:, 1], u[:, 0]], -1)
        fade = np.clip(1 - heights[:, k] / 0.05, 0, 1)[:, None]
        a = (0.6 * length + 0.12 * level) * fade
        b = (0.03 + 0.06 * level) * fade
        centre = ank + 0.3 * d
        xy = centre[:, None] + a[:, None] * np.cos(phi)[None, :, None] * u[:, None] \
            + b[:, None] * np.sin(phi)[None, :, None] * v[:, None]
        pts[:, k, :, :2] = xy
        pts[:, k][fade[:, 0] <= 0.05] = np.nan
    uv = cams.project(torch.tensor(pts.reshape(J.shape[0], 1, 2 * M, 3), dtype=cams.K.dtype))
    return uv.numpy().reshape(J.shape[0], len(cams), 2, M, 2)


def _handrail(cams: Cameras) -> list:
    """Per view: the handrail's pixel polygon where it is between camera and subject, else None."""
    x, (y0, y1), z, r = HANDRAIL
    ys = np.linspace(y0, y1, 16)
    top = np.stack([np.full_like(ys, x), ys, np.full_like(ys, z + r)], -1)
    bottom = np.stack([np.full_like(ys, x), ys[::-1], np.full_like(ys, z - r)], -1)
    uv = cams.project(torch.tensor(np.concatenate([top, bottom])[None], dtype=cams.K.dtype)).numpy()
    centres = cams.centers.numpy()
    return [np.round(uv[v] * 16).astype(np.int32) if centres[v, 0] > x + 0.5 else None for v in range(len(cams))]


def add_noise(mask: np.ndarray, level: float, rng: np.random.Generator, shadows=(), rail=None) -> np.ndarray:
    """Background-subtraction artefacts of strength ``level`` on a (H, W) {0, 1} mask.

    shadows: pixel polygons (M, 2) filled as foreground first; then the boundary is jittered
    (smooth random displacement of std 0.7 ``level`` px, within ~2 px at level 1), ~2 ``level``
    holes and ~2 ``level`` blobs (2-6 px ellipses) are punched in and scattered around, and the
    handrail polygon (1/16 px fixed point) is cleared. Level 0 returns the mask unchanged."""
    if level <= 0:
        return mask.copy()
    m = mask.copy()
    for poly in shadows:
        if poly is not None and np.isfinite(poly).all():
            cv2.fillPoly(m, [np.round(poly * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    ys, xs = np.nonzero(m)
    if ys.size == 0:
        return m
    H, W = m.shape
    pad = 40
    y0, y1 = max(0, ys.min() - pad), min(H, ys.max() + pad + 1)
    x0, x1 = max(0, xs.min() - pad), min(W, xs.max() + pad + 1)
    roi = m[y0:y1, x0:x1]
    inside = cv2.distanceTransform(roi, cv2.DIST_L2, 3)
    outside = cv2.distanceTransform(1 - roi, cv2.DIST_L2, 3)
    sdf = np.where(roi > 0, inside - 0.5, 0.5 - outside)
    field = cv2.GaussianBlur(rng.standard_normal(roi.shape).astype(np.float32), (0, 0), 3.5)
    field *= 0.7 * level / max(float(field.std()), 1e-6)
    roi[:] = (sdf + field > 0).astype(np.uint8)
    inner = np.argwhere(inside > 4)
    for _ in range(min(rng.poisson(2.0 * level), 20)):
        if inner.size == 0:
            break
        cy, cx = inner[rng.integers(len(inner))]
        ax = rng.uniform(2.0, 3.0 + 3.0 * min(level, 2.0))
        cv2.ellipse(roi, (int(cx), int(cy)), (int(round(ax)), int(round(ax * rng.uniform(0.6, 1.0)))),
                    float(rng.uniform(0, 180)), 0, 360, 0, -1)
    for _ in range(min(rng.poisson(2.0 * level), 20)):
        cx, cy = rng.integers(0, roi.shape[1]), rng.integers(0, roi.shape[0])
        ax = rng.uniform(1.5, 2.0 + 2.0 * min(level, 2.0))
        cv2.ellipse(roi, (int(cx), int(cy)), (int(round(ax)), int(round(ax * rng.uniform(0.5, 1.0)))),
                    float(rng.uniform(0, 180)), 0, 360, 1, -1)
    if rail is not None:
        cv2.fillPoly(m, [rail], 0, lineType=cv2.LINE_8, shift=4)
    return m


# ---- the command ---------------------------------------------------------------------------

def synthesize(out_dir: str | Path, motion: str | Path = "gait", views: list[str] | str | None = None,
               frames: int = 120, noise: float = 1.0, seed: int = 0, layout: str = "native",
               fps: float = 30.0, distortion: bool = True, gait: str = "slow", start: int = 0,
               unit: str | None = None, build: str = "average", body_model: str = "paper") -> Path:
    """Write a synthetic multi-view silhouette sequence with ground truth; returns the folder
    that ``Sequence.open`` takes.

    motion: 'gait' (the built-in gait of preset ``gait``: 'slow', 'normal' or 'fast') or a BVH
    file (``start``: first frame after resampling to ``fps``; ``unit``: its length unit, None
    to detect; ``body_model``: "bending" bends the trunk as the BVH's spine, "paper" keeps it
    rigid); views: names of ``VIEWS`` (None: all six); noise: artefact level (0 clean,
    1 realistic); build: a key of ``BUILDS``; layout: 'native' (OUT/masks/<view>/000000.png) or
    'mobo' (OUT/moboBgSub/synth01/<slowWalk|fastWalk>/<view>_7/sil1NNNN.pbm, calibration in
    OUT); both as ``io.sequence`` reads them. Deterministic given the arguments."""
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    if build not in BUILDS:
        raise InputError(f"--build {build!r}: expected one of {', '.join(BUILDS)}")
    if layout not in ("native", "mobo"):
        raise InputError(f"--layout: expected 'native' or 'mobo', got {layout!r}")
    if frames < 1:
        raise InputError(f"--frames: must be at least 1, got {frames}")
    if noise < 0:
        raise InputError(f"--noise: must be >= 0, got {noise}")
    if fps <= 0:
        raise InputError(f"--fps: must be positive, got {fps}")
    cams = mobo_rig(views, distortion)
    rig_index = [VIEWS.index(v) for v in cams.names]
    rng = np.random.default_rng([seed, 0])
    if str(motion) == "gait":
        if gait not in PRESETS:
            raise InputError(f"gait preset {gait!r} unknown (expected one of {', '.join(PRESETS)})")
        body = BodyModel(apply_build(perturbed_shape(rng), build), dtype=torch.float64)
        poses = gait_poses(frames, fps, gait, model=body, phase0=float(rng.uniform(0, 1)), dtype=torch.float64)
        source = f"built-in gait '{gait}'"
    else:
        poses, body, source = _bvh_motion(Path(motion), frames, start, fps, rng, unit, build, body_model)
    n = poses.shape[0]
    joints = forward_kinematics(body, poses).joints
    logger.info("synthesizing %d frames x %d views (%s, noise %g, seed %d)", n, len(cams), source, noise, seed)

    if layout == "native":
        seq_dir = out_dir
        calib_dir = out_dir
        dirs = [out_dir / "masks" / v for v in cams.names]
        name = lambda i: f"{i:06d}.png"
    else:
        condition = CONDITIONS.get(gait, "slowWalk") if str(motion) == "gait" else "slowWalk"
        seq_dir = out_dir / "moboBgSub" / SUBJECT / condition
        calib_dir = out_dir
        dirs = [seq_dir / f"{v}_7" for v in cams.names]
        name = lambda i: f"sil1{i:04d}.pbm"
    for d in dirs:
        d.mkdir(parents=True, exist_ok=True)
        for old in d.glob("*.png" if layout == "native" else "sil1*.pbm"):
            old.unlink()
    write_easymocap(cams, calib_dir / "intri.yml", calib_dir / "extri.yml")

    shadows = _floor_shadows(body, poses, joints, cams, noise) if noise > 0 else None
    rail = _handrail(cams) if noise > 0 else [None] * len(cams)
    parts = list(range(len(PART_NAMES)))
    chunk = 4
    for c0 in range(0, n, chunk):
        masks = render_silhouettes(body, poses[c0:c0 + chunk], cams, parts).numpy()
        for b in range(masks.shape[0]):
            f = c0 + b
            for v in range(len(cams)):
                m = masks[b, v]
                if noise > 0:
                    r = np.random.default_rng([seed, 1, rig_index[v], f])
                    m = add_noise(m, noise, r, shadows[f, v], rail[v])
                write_image(dirs[v] / name(f), m * np.uint8(255))
        done = min(n, c0 + chunk)
        if done // 30 > c0 // 30 or done == n:
            logger.info("%d of %d frames written", done, n)

    gt = {"fps": fps, "source": f"torchtrack synth: {source}, noise {noise:g}, seed {seed}",
          "joint_names": list(JOINT_NAMES),
          "joints3d": np.round(joints.numpy(), 5).tolist(),
          "dof_names": list(DOF_NAMES), "poses": poses.numpy().tolist(),          # exact: re-renders the masks
          "body": {k: float(v) for k, v in body.shape.items()}}
    write_bytes(seq_dir / "groundtruth.json", json.dumps(gt))
    logger.info("wrote %s in %.1f s", seq_dir, time.perf_counter() - t_start)
    return seq_dir
