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


def binary_level(masks: torch.Tensor, factor: float) -> torch.Tensor:
    """Silhouettes at pyramid level ``factor`` (1, 1/2, 1/4, ...): ``mask_pyramid``'s area averages
    of the binary masks thresholded at 0.5, i.e. a pixel is foreground where more than half of
    its block is. On the CPU the blocks are counted in integers, by adding strided views (the same
    pixels, ~4x faster than the float averages for 1080p masks, and no float copy of them).
    masks: (..., H, W), nonzero = foreground  ->  (..., H >> k, W >> k) uint8 {0, 1}"""
    binary = masks.ne(0)
    if factor == 1.0:
        return binary.to(torch.uint8)
    if masks.device.type != "cpu":
        small = mask_pyramid(binary.reshape(-1, *masks.shape[-2:]), [factor])[0]
        return (small > 0.5).to(torch.uint8).reshape(*masks.shape[:-2], *small.shape[-2:])
    count, n = binary.numpy().view(np.uint8), 1
    while n * factor < 1.0 - 1e-9:
        h, w = count.shape[-2] // 2, count.shape[-1] // 2
        if n == 8:                                               # 4 x 4 x 16 would overflow uint8
            count = count.astype(np.uint16)
        count = ((count[..., 0:2 * h:2, 0:2 * w:2] + count[..., 1:2 * h:2, 0:2 * w:2])
                 + (count[..., 0:2 * h:2, 1:2 * w:2] + count[..., 1:2 * h:2, 1:2 * w:2]))
        n *= 2
    return torch.from_numpy((count > n * n // 2).view(np.uint8))


#: The person's height in pixels that the tracker's pixel settings (the edge search's window, the
#: contour samples' spacing) were made for: the paper's MoBo people at 640x486, ~330 px tall.
PERSON_PX = 300
LOWEST = 0.125     # the lowest resolution ``finest_level`` chooses


def finest_level(masks: torch.Tensor, person_px: int = PERSON_PX) -> float:
    """The lowest resolution (1, 1/2, ... down to ``LOWEST`` of the images) at which the person is
    still ``person_px`` tall wherever seen: the rows the silhouettes span, the fewest over the views
    and frames that see someone; 1 where none does. Cameras of 1080p or 4K see a person 3-10x
    larger than the tracker needs, and full size there costs time and buys no accuracy.
    masks: (..., H, W) silhouettes (nonzero = person)"""
    rows = masks.reshape(-1, *masks.shape[-2:]).ne(0).any(-1)                 # (N, H)
    seen = rows.any(-1)
    if not bool(seen.any()):
        return 1.0
    index = torch.arange(rows.shape[-1])
    top = torch.where(rows, index, rows.shape[-1]).min(-1).values
    bottom = torch.where(rows, index, -1).max(-1).values
    fewest = int((bottom - top + 1)[seen].min())
    factor = 1.0
    while factor > LOWEST and fewest * factor / 2 >= person_px:
        factor /= 2
    return factor


def mask_pyramid(masks: torch.Tensor, factors: list[float]) -> list[torch.Tensor]:
    """Area-averaged masks at each factor (powers of 1/2). masks: (V, H, W) -> [(V, h, w)] float32"""
    out, cur, f = {}, masks.to(torch.float32), 1.0
    for target in sorted(factors, reverse=True):
        while f > target * 1.0001:
            cur, f = _halve(cur), f / 2
        out[target] = cur
    return [out[t] for t in factors]
