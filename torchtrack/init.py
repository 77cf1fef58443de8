"""Initialization: the paper's protocol (§4.6, model sized and posed from ground truth) and
automatic initialization by hypothesis testing ("multiple different poses can be
hypothesized and tested"), batched.

Automatic: the silhouette centroids of all views are triangulated to place the body; then
for each body height of a grid, a batch of leg poses (hip and knee flexion of both legs) is
rendered at the coarsest tracking level and scored by E_S; the best hypotheses of the best
height are refined by the tracker itself, each at a few forward torso leans, and the
refined pose with the lowest E_S wins.
"""
from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from .body.fit import pose_from_joints, shape_from_joints
from .body.model import DOF_INDEX, BodyModel, DofSet, default_shape
from .camera import Cameras
from .checks import InputError
from .render import render_silhouettes, silhouette_error
from .pyramid import mask_pyramid
from .tracker import Tracker, TrackerConfig

log = logging.getLogger(__name__)

HEIGHTS = tuple(np.round(np.arange(1.50, 1.96, 0.05), 2))
HIP_FLEX = (-0.4, -0.2, 0.0, 0.2, 0.4)
KNEE_FLEX = (0.05, 0.45, 0.9)
LEAN = (0.0, 0.08, 0.16)  # torso pitch forwards (rad) tried when refining


@dataclass
class Initialization:
    """A sized model and its first pose (1, 29), with the E_S (mean over views) it scored."""
    model: BodyModel
    pose: torch.Tensor
    es: float


def from_groundtruth(joints: torch.Tensor, dtype=torch.float32, device="cpu") -> Initialization:
    """Size the model from frame-0 joints and fit its pose to them. joints: (17, 3)"""
    if not torch.isfinite(joints).all(-1).sum() >= 10:
        raise InputError("groundtruth.json: frame 0 has too few known joints to size the model")
    try:
        shape = shape_from_joints(joints)
    except ValueError as e:
        raise InputError(f"groundtruth.json: cannot size the model from frame 0 ({e})") from None
    model = BodyModel(shape, dtype=dtype, device=device)
    return Initialization(model, pose_from_joints(model, joints[None].to(dtype)), float("nan"))


def triangulate_centroid(cams: Cameras, masks: torch.Tensor) -> torch.Tensor:
    """The world point closest to the rays through each view's silhouette centroid.

    masks: (V, H, W) -> (3,); InputError if fewer than two views see anything."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    seen = 0
    for i in range(len(cams)):
        ys, xs = np.nonzero(masks[i].cpu().numpy())
        if len(xs) < 20:
            continue
        seen += 1
        K, dist = cams.K[i].double().cpu().numpy(), cams.dist[i].double().cpu().numpy()
        xy = cv2.undistortPoints(np.array([[[xs.mean(), ys.mean()]]]), K, dist)[0, 0]
        R = cams.R[i].double().cpu().numpy()
        d = R.T @ np.array([xy[0], xy[1], 1.0])
        d /= np.linalg.norm(d)
        c = cams.centers[i].double().cpu().numpy()
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c
    if seen < 2:
        raise InputError("automatic initialization needs the person in at least two views of the first frame")
    return torch.from_numpy(np.linalg.solve(A, b))


def leg_hypotheses(model: BodyModel, centre: torch.Tensor) -> torch.Tensor:
    """Poses standing at ``centre`` (x, y) with every combination of the hip and knee grid:
    (len(HIP_FLEX)^2 * len(KNEE_FLEX)^2, 29)."""
    combos = torch.tensor(list(itertools.product(HIP_FLEX, HIP_FLEX, KNEE_FLEX, KNEE_FLEX)), dtype=model.dtype)
    pose = model.rest_pose(len(combos))
    pose[:, 0] = float(centre[0])
    pose[:, 1] = float(centre[1])
    pose[:, 2] = model.shape["pelvis_height"] - 0.02
    for col, name in enumerate(("l_hip_flex", "r_hip_flex", "l_knee_flex", "r_knee_flex")):
        pose[:, DOF_INDEX[name]] = combos[:, col]
    return pose.to(model.device)


def automatic(cams: Cameras, masks: torch.Tensor, config: TrackerConfig, dtype=torch.float32, device="cpu",
              refine: int = 8) -> Initialization:
    """Hypothesize and test (see the module docstring). masks: (V, H, W) of the first frame."""
    centre = triangulate_centroid(cams, masks)
    factor = config.levels()[0]
    small = mask_pyramid(masks, [factor])[0].to(device) > 0.5
    h, w = small.shape[-2:]
    cams_small = cams.scaled(factor).to(dtype=dtype, device=device)
    parts = DofSet.named(config.dof).part_indices
    best = None
    for height in HEIGHTS:
        model = BodyModel(default_shape(float(height)), dtype=dtype, device=device)
        poses = leg_hypotheses(model, centre)
        es = silhouette_error(render_silhouettes(model, poses, cams_small, parts, size=(h, w)), small).mean(-1)
        order = torch.argsort(es)
        if best is None or float(es[order[0]]) < best[0]:
            best = (float(es[order[0]]), model, poses[order[:refine]])
        log.debug("init: height %.2f m best coarse E_S %.1f%%", height, 100 * float(es[order[0]]))
    _, model, starts = best
    # walkers lean forwards a little; the leg grid was scored upright, so refine each start
    # at a few torso pitches too (the gait DOF set keeps the pitch it starts with)
    n = len(starts)
    starts = starts.repeat(len(LEAN), 1)
    starts[:, DOF_INDEX["ry"]] = torch.tensor(LEAN, dtype=dtype, device=device).repeat_interleave(n)
    tracker = Tracker(model, cams, config, centre.to(dtype))
    fitted, _ = tracker.fit(starts, masks)
    es = tracker.score(fitted, masks.to(device))
    i = int(torch.argmin(es))
    log.info("automatic initialization: height %.2f m, E_S %.1f%% after refining %d hypotheses",
             model.shape["height"], 100 * float(es[i]), len(starts))
    return Initialization(model, fitted[i:i + 1], float(es[i]))
