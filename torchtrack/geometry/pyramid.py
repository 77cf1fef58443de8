"""The image side of the scale pyramid (paper §4: coarse to fine): silhouettes area-averaged
by factors of 1/2. The camera side is ``Cameras.scaled``; pixel centres map as stated in
``torchtrack.geometry.camera``.
"""
from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F


def _halve(m: torch.Tensor) -> torch.Tensor:
    """2x2 area average (odd sizes drop the last row/column). m: (V, H, W) float -> (V, H//2, W//2)"""
    if m.device.type == "cpu":  # cv2's INTER_AREA is much faster than avg_pool2d on the CPU
        h, w = m.shape[-2] // 2, m.shape[-1] // 2
        return torch.from_numpy(np.stack([cv2.resize(x[:2 * h, :2 * w], (w, h), interpolation=cv2.INTER_AREA)
                                          for x in m.numpy()]))
    return F.avg_pool2d(m[:, None], 2)[:, 0]


def mask_pyramid(masks: torch.Tensor, factors: list[float]) -> list[torch.Tensor]:
    """Area-averaged masks at each factor (powers of 1/2). masks: (V, H, W) -> [(V, h, w)] float32"""
    out, cur, f = {}, masks.to(torch.float32), 1.0
    for target in sorted(factors, reverse=True):
        while f > target * 1.0001:
            cur, f = _halve(cur), f / 2
        out[target] = cur
    return [out[t] for t in factors]
