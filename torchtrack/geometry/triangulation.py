"""Rays through pixels and the points they meet: where a person stands (the silhouettes'
centroids triangulated) and how tall the silhouettes reach."""
from __future__ import annotations

import cv2
import numpy as np
import torch

from torchtrack.checks import InputError
from torchtrack.geometry.camera import Cameras


def pixel_ray(cams: Cameras, i: int, u: float, v: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre and unit direction (world, float64) of the ray through pixel (u, v) of view i."""
    K, dist = cams.K[i].double().cpu().numpy(), cams.dist[i].double().cpu().numpy()
    xy = cv2.undistortPoints(np.array([[[u, v]]], dtype=np.float64), K, dist)[0, 0]
    d = cams.R[i].double().cpu().numpy().T @ np.array([xy[0], xy[1], 1.0])
    return cams.centers[i].double().cpu().numpy(), d / np.linalg.norm(d)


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
        c, d = pixel_ray(cams, i, xs.mean(), ys.mean())
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c
    if seen < 2:
        raise InputError("automatic initialization needs the person in at least two views of the first frame")
    return torch.from_numpy(np.linalg.solve(A, b))


def silhouette_top(cams: Cameras, masks: torch.Tensor, centre: torch.Tensor) -> float:
    """Height (z, metres) of the top of the silhouettes above ``centre``: in each view the ray
    through the topmost foreground row meets the vertical line through ``centre`` (3,); the
    median over the views. masks: (V, H, W)"""
    tops = []
    for i in range(len(cams)):
        m = masks[i].cpu().numpy() > 0.5
        rows = np.nonzero(m.any(1))[0]
        if m.sum() < 20:
            continue
        y = rows[0]
        c, d = pixel_ray(cams, i, float(np.nonzero(m[y])[0].mean()), float(y))
        # closest points of the ray c + t d and the vertical line (cx, cy, z)
        w = c[:2] - centre[:2].double().cpu().numpy()
        t = -(w @ d[:2]) / max(d[:2] @ d[:2], 1e-12)
        tops.append(c[2] + t * d[2])
    return float(np.median(tops))
