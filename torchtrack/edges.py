"""Silhouette edge search along contour normals (paper §4.1, Figure 4) and the
de-weighting of ambiguous edges (§4.4).

Each contour sample at pixel p with outward normal n looks at the mask at ``p + k n`` for
``k = -w .. w`` (one ``grid_sample`` call for all hypotheses, views and samples). If p is
inside the silhouette the search runs outwards for the first background sample, otherwise
inwards for the first foreground one; the edge is where the (bilinearly interpolated) mask
crosses 0.5 between the last sample on p's side and the first one beyond. Its signed
displacement along n is the residual of the fit; no crossing within the window means the
sample carries no weight.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.geometry.conversions import normalize_pixel_coordinates


def search_edges(masks: torch.Tensor, uv: torch.Tensor, normals: torch.Tensor, window: int = 8
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance along the normal to the nearest silhouette edge.

    masks: (V, H, W) float in [0, 1];  uv, normals: (B, V, N, 2) pixels / unit vectors
    -> displacement (B, V, N) in pixels (positive = outwards), found (B, V, N) bool
    """
    B, V, N, _ = uv.shape
    H, W = masks.shape[-2:]
    k = torch.arange(-window, window + 1, dtype=uv.dtype, device=uv.device)
    centre = normalize_pixel_coordinates(uv, H, W)                       # the map is affine:
    step = normalize_pixel_coordinates(uv + normals, H, W) - centre      # normalize p + k n term by term
    grid = centre.transpose(0, 1)[..., None, :] + k[:, None] * step.transpose(0, 1)[..., None, :]
    grid = grid.reshape(V, B * N, len(k), 2)                             # (V, B*N, K, 2)
    vals = F.grid_sample(masks[:, None].to(uv.dtype), grid, mode="bilinear", padding_mode="zeros",
                         align_corners=True)[:, 0]                        # (V, B*N, K)
    vals = vals.reshape(V, B, N, -1).transpose(0, 1)                     # (B, V, N, K)
    fg = vals >= 0.5
    inside = fg[..., window]
    outward = ~fg[..., window + 1:]                                      # first bg after the centre
    inward = fg[..., :window].flip(-1)                                   # first fg before the centre
    hit = torch.where(inside[..., None], outward, inward)               # (B, V, N, w)
    found = hit.any(-1)
    step = hit.to(torch.int8).argmax(-1)                                 # 0-based: offset step + 1
    sign = torch.where(inside, 1, -1)
    o2 = sign * (step + 1)                                               # first offset beyond the edge
    o1 = o2 - sign                                                       # last offset on p's side
    v1 = vals.gather(-1, (o1 + window)[..., None].long())[..., 0]
    v2 = vals.gather(-1, (o2 + window)[..., None].long())[..., 0]
    denom = v1 - v2                                                      # nonzero where found
    frac = ((v1 - 0.5) / torch.where(denom.abs() < 1e-6, torch.full_like(denom, 1e-6), denom)).clamp(0, 1)
    disp = o1.to(uv.dtype) + sign.to(uv.dtype) * frac
    return torch.where(found, disp, torch.zeros_like(disp)), found


def point_segment_distance2(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared distance of points to segments. p: (..., N, 1, 2);  a, b: (..., 1, S, 2) -> (..., N, S)"""
    abx, aby = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]   # x and y apart: reductions over a
    apx, apy = p[..., 0] - a[..., 0], p[..., 1] - a[..., 1]   # size-2 axis are slow in torch
    t = ((apx * abx + apy * aby) / (abx * abx + aby * aby).clamp(min=1e-12)).clamp(0, 1)
    dx, dy = apx - t * abx, apy - t * aby
    return dx * dx + dy * dy


def ambiguity_weights(edgels: torch.Tensor, disp: torch.Tensor, sample_part: torch.Tensor,
                      seg_a: torch.Tensor, seg_b: torch.Tensor, seg_part: torch.Tensor, seg_valid: torch.Tensor,
                      reach: float) -> torch.Tensor:
    """Weights of found edgels given the predicted edges of the *other* parts (§4.4).

    An edgel at distance d_a = |disp| from its own part's edge and d_b from the nearest
    predicted edge of another part, with d_b <= reach, is ambiguous and weighs
    d_b / (2 (d_a + d_b)); other edgels weigh 1.

    edgels: (B, V, N, 2);  disp: (B, V, N);  sample_part: (N,);  seg_a, seg_b: (B, V, S, 2)
    segment ends;  seg_part: (S,);  seg_valid: (B, V, S)  ->  (B, V, N)
    """
    dist2 = point_segment_distance2(edgels[..., :, None, :], seg_a[..., None, :, :], seg_b[..., None, :, :])
    other = (sample_part[:, None] != seg_part[None, :])                  # (N, S)
    dist2 = dist2.masked_fill(~(other & seg_valid[..., None, :]), float("inf"))
    d_b = dist2.min(-1).values.sqrt()
    d_a = disp.abs()
    w = d_b / (2 * (d_a + d_b)).clamp(min=1e-9)
    return torch.where(d_b <= reach, w, torch.ones_like(w))
