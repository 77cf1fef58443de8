"""Silhouette edge search along contour normals (paper §4.1, Figure 4) and the
de-weighting of ambiguous edges (§4.4).

Each contour sample at pixel p with outward normal n looks at the mask at ``p + k n`` for
``k = -w .. w`` (one ``grid_sample`` call for all hypotheses, views and samples). If p is
inside the silhouette the search runs outwards for the first background sample, otherwise
inwards for the first foreground one; the edge is where the (bilinearly interpolated) mask
crosses 0.5 between the last sample on p's side and the first one beyond. Its signed
displacement along n is the residual of the fit; no crossing within the window means the
sample carries no weight.

Speed note (measured on the CPU build in use, one thread): on tensors of 10^5 elements
``torch.where`` costs ~20x a multiplication and a comparison ~5x, while ``floor``,
``sign``, ``relu``, ``clamp`` and float->bool casts cost about one; the hot paths here build
0/1 masks from those and blend with multiply-adds.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from torchtrack import kernels


def search_edges(masks: torch.Tensor, uv: torch.Tensor, normals: torch.Tensor, window: int = 8
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance along the normal to the nearest silhouette edge.

    The centre is looked up first; the ``window`` steps are then sampled on the side the
    search runs to only (half the lookups of sampling ``-w .. w``, the same answer).

    masks: (V, H, W) float in [0, 1], or (S, V, H, W) for S sequences whose hypotheses are
    batched together (B = S * K, sequence-major);  uv, normals: (B, V, N, 2) pixels / unit
    vectors  ->  displacement (B, V, N) in pixels (positive = outwards), found (B, V, N) bool

    On the CPU this runs as one fused loop (``torchtrack.kernels``); what follows is the reference.
    """
    if kernels.usable(uv, normals) and masks.device == uv.device:
        return kernels.search_edges(masks.to(uv.dtype), uv, normals, window)
    B, V, N, _ = uv.shape
    H, W = masks.shape[-2:]
    S = masks.shape[0] if masks.dim() == 4 else 1
    K = B // S
    m = masks.reshape(S * V, 1, H, W).to(uv.dtype)
    # one grid_sample input per (sequence, view), the window offsets outermost: grids
    # (S*V, ., K*N, 2) in grid_sample's normalized coordinates (align_corners=True: -1 and 1
    # at the outer pixel centres), built x and y apart (elementwise work on a trailing size-2
    # or size-w axis is slow)
    split = lambda x: x.reshape(S, K, V, N, 2).permute(4, 0, 2, 1, 3).reshape(2, S * V, 1, K * N)
    scale = torch.tensor([2 / max(W - 1, 1), 2 / max(H - 1, 1)], dtype=uv.dtype, device=uv.device)
    centre, step = split(uv * scale - 1), split(normals * scale)      # (2, S*V, 1, K*N)
    sample = lambda grid: F.grid_sample(m, grid, mode="bilinear", padding_mode="zeros", align_corners=True)[:, 0]
    v0 = sample(torch.stack([centre[0], centre[1]], -1))                # (S*V, 1, K*N)
    # masks as 0/1 floats (floor(2 v) clamped is [v >= 0.5] for v in [0, 1]) blended with
    # multiply-adds: comparisons and torch.where are 5-25x slower (module docstring)
    at_least_half = lambda v: torch.floor(v * 2).clamp_(max=1)
    inside = at_least_half(v0)
    sign = 2 * inside - 1                                                # +1 inside: search outwards
    k = torch.arange(1, window + 1, dtype=uv.dtype, device=uv.device)[:, None]
    grid = torch.empty(S * V, window, K * N, 2, dtype=uv.dtype, device=uv.device)
    for c in range(2):                                                   # written in place: no stack copy
        torch.addcmul(centre[c], k, sign * step[c], out=grid[..., c])    # p + sign k n
    vals = sample(grid)                                                  # (S*V, w, K*N)
    miss = torch.addcmul(1 - inside, at_least_half(vals), sign)         # 1 on p's side, 0 beyond
    run, j = miss[:, :1], miss[:, :1].clone()                            # j: offsets before the first beyond
    for i in range(1, window):
        run = run * miss[:, i:i + 1]
        j += run
    found = 1 - run                                                      # 1 where an offset lies beyond
    at = j.clamp(max=window - 1).long()                                  # first offset beyond: sign * (j + 1)
    v2 = vals.gather(1, at)
    before = vals.gather(1, (at - 1).clamp(min=0))
    v1 = torch.addcmul(before, 1 - miss[:, :1], v0 - before)            # last on p's side (v0 when j = 0)
    denom = v1 - v2                                                      # nonzero where found
    tiny = torch.sign(1e-6 - denom.abs()).relu_()                        # |denom| < 1e-6
    frac = ((v1 - 0.5) / torch.addcmul(denom, tiny, 1e-6 - denom)).clamp(0, 1)
    disp = found * sign * (j + frac)
    back = lambda x: x.reshape(S, V, K, N).transpose(1, 2).reshape(B, V, N)
    return back(disp), back(found.bool())


def point_segment_distance2(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared distance of points to segments. p: (..., N, 1, 2);  a, b: (..., 1, S, 2) -> (..., N, S)"""
    abx, aby = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]   # x and y apart: reductions over a
    apx, apy = p[..., 0] - a[..., 0], p[..., 1] - a[..., 1]   # size-2 axis are slow in torch
    t = ((apx * abx + apy * aby) / (abx * abx + aby * aby).clamp(min=1e-12)).clamp(0, 1)
    dx, dy = apx - t * abx, apy - t * aby
    return dx * dx + dy * dy


def sample_chunks(sample_part: torch.Tensor, length: int = 16) -> torch.Tensor:
    """Runs of at most ``length`` consecutive samples of one part (neighbours along a contour,
    so a chunk's edgels cover a small box): (C, length) sample indices, -1 padding.

    sample_part: (N,)"""
    part = sample_part.tolist()
    chunks, start = [], 0
    for i in range(1, len(part) + 1):
        if i == len(part) or part[i] != part[start] or i - start == length:
            chunks.append(list(range(start, i)) + [-1] * (length - (i - start)))
            start = i
    return torch.tensor(chunks, dtype=torch.long, device=sample_part.device).reshape(-1, length)


def ambiguity_weights(edgels: torch.Tensor, disp: torch.Tensor, sample_part: torch.Tensor,
                      seg_a: torch.Tensor, seg_b: torch.Tensor, seg_part: torch.Tensor, seg_valid: torch.Tensor,
                      reach: float, chunks: torch.Tensor | None = None) -> torch.Tensor:
    """Weights of found edgels given the predicted edges of the *other* parts (§4.4).

    An edgel at distance d_a = |disp| from its own part's edge and d_b from the nearest
    predicted edge of another part, with d_b <= reach, is ambiguous and weighs
    d_b / (2 (d_a + d_b)); other edgels weigh 1.

    Bounding-box culling, exact: a segment can be within ``reach`` of an edgel only if its
    box grown by ``reach`` meets the box of the edgel's chunk (``sample_chunks``, hoisted by
    the caller or built here), so distances are computed for those (chunk, segment) pairs only.

    edgels: (B, V, N, 2);  disp: (B, V, N);  sample_part: (N,);  seg_a, seg_b: (B, V, S, 2)
    segment ends;  seg_part: (S,);  seg_valid: (B, V, S);  chunks: (C, L)  ->  (B, V, N)

    On the CPU this runs as one fused loop (``torchtrack.kernels``); what follows is the reference.
    """
    B, V, N, _ = edgels.shape
    chunks = sample_chunks(sample_part) if chunks is None else chunks
    if kernels.usable(edgels, disp, seg_a, seg_b):
        return kernels.ambiguity_weights(edgels, disp, sample_part, seg_a, seg_b, seg_part, seg_valid, reach, chunks)
    filled = torch.where(chunks >= 0, chunks, chunks[:, :1])             # padding repeats the chunk's first sample
    pts = edgels[:, :, filled]                                           # (B, V, C, L, 2)
    lo = pts.nan_to_num(nan=torch.inf).amin(3)                           # chunk boxes (B, V, C, 2), NaN edgels left out
    hi = pts.nan_to_num(nan=-torch.inf).amax(3)
    seg_lo, seg_hi = torch.minimum(seg_a, seg_b) - reach, torch.maximum(seg_a, seg_b) + reach  # (B, V, S, 2)
    near = (sample_part[chunks[:, 0]][:, None] != seg_part[None, :]) & seg_valid[:, :, None, :]
    for k in range(2):                                                   # x and y apart (size-2 axes are slow)
        near = near & (lo[:, :, :, None, k] <= seg_hi[:, :, None, :, k]) \
            & (hi[:, :, :, None, k] >= seg_lo[:, :, None, :, k])
    b, v, c, s = near.nonzero(as_tuple=True)                             # M candidate pairs
    d2 = point_segment_distance2(pts[b, v, c], seg_a[b, v, s][:, None], seg_b[b, v, s][:, None])  # (M, L)
    flat = (b * V + v)[:, None] * N + filled[c]                          # a repeated sample: the same distance again
    nearest = torch.full((B * V * N,), torch.inf, dtype=edgels.dtype, device=edgels.device)
    nearest = nearest.scatter_reduce(0, flat.flatten(), d2.flatten(), "amin").reshape(B, V, N)
    d_b = nearest.nan_to_num(nan=torch.inf).sqrt().clamp(max=2 * reach)    # no other edge near: beyond reach
    near_other = 1 - torch.sign(d_b - reach).relu_()                    # d_b <= reach (masks by sign: see above)
    w = d_b / (2 * (disp.abs() + d_b)).clamp(min=1e-9)
    return torch.addcmul(torch.ones_like(w), near_other, w - 1)
