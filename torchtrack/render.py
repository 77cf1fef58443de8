"""Model silhouettes and the silhouette error E_S (paper eq. 12), batched over poses.

Each part's projected outline is convex (the convex hull of its projected end ellipses for a
frustum, the projected contour for the ellipsoid), so it is filled with ``cv2.fillConvexPoly``
at 1/16 pixel vertex precision; a pixel is foreground when its centre is inside. OpenCV fills
the rounded span ``[round(x_left), round(x_right)]`` of the rows ``round(y_min) ..
round(y_max)``, which also takes the pixels whose centres lie up to half a pixel outside (a
silhouette 0.45 px too wide on every side, measured against exact rasterizations in
tests/test_render_reference.py); the intersection of four fills with the outline moved half a
pixel left, right, up and down cancels that (0.07 px mean boundary error). Lens distortion bends
the outlines by far less than a pixel over one part.
"""
from __future__ import annotations

import cv2
import numpy as np
import torch

from .body.kinematics import forward_kinematics
from .body.model import BodyModel
from .camera import Cameras
from .contour import outline_points

_SHIFT = 4
_HALF_PIXEL = np.array([(1, 0), (-1, 0), (0, 1), (0, -1)], np.int32) << (_SHIFT - 1)   # (4, 2) fixed point


def render_silhouettes(model: BodyModel, pose: torch.Tensor, cams: Cameras, parts: list[int],
                       size: tuple[int, int] | None = None) -> torch.Tensor:
    """Binary model silhouettes. pose: (B, 29) -> (B, V, H, W) uint8 in {0, 1}.

    ``size`` (H, W) defaults to the cameras' image size (all views must share it)."""
    kin = forward_kinematics(model, pose)
    uv = outline_points(model, kin, cams, parts).detach().cpu().double().numpy()  # (B, V, P, M, 2)
    H, W = size or tuple(int(x) for x in cams.sizes[0])
    B, V, P = uv.shape[:3]
    out = np.zeros((B, V, H, W), np.uint8)
    pts = np.round(np.nan_to_num(uv, nan=-1e4).clip(-1e5, 1e5) * (1 << _SHIFT)).astype(np.int32)
    layers = np.zeros((len(_HALF_PIXEL), H, W), np.uint8)
    for b in range(B):
        for v in range(V):
            layers[:] = 0
            for p in range(P):
                hull = cv2.convexHull(pts[b, v, p])
                for layer, offset in zip(layers, _HALF_PIXEL):
                    cv2.fillConvexPoly(layer, hull + offset, 1, lineType=cv2.LINE_8, shift=_SHIFT)
            np.bitwise_and.reduce(layers, axis=0, out=out[b, v])
    return torch.from_numpy(out).to(pose.device)


def silhouette_error(model_masks: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
    """E_S = |model XOR observed| / |observed| per view (a fraction, not %).

    model_masks: (B, V, H, W);  observed: (V, H, W), uint8 in {0, 1} or any dtype (nonzero =
    foreground)  ->  (B, V); views with an empty
    observed mask score the model's area over one pixel.
    """
    m, o = _binary(model_masks), _binary(observed)[None]
    xor = (m ^ o).flatten(2).sum(-1, dtype=torch.int32).to(torch.float64)   # uint8 xor, int32 sums:
    area = o.flatten(2).sum(-1, dtype=torch.int32).clamp(min=1).to(torch.float64)  # the fast path
    return xor / area


def _binary(mask: torch.Tensor) -> torch.Tensor:
    """uint8 in {0, 1}: uint8 masks are taken to be 0/1 already (as rendered and as read)."""
    return mask if mask.dtype == torch.uint8 else (mask != 0).to(torch.uint8)
