"""Silhouette edge search along contour normals (paper §4.1, Figure 4) and the
de-weighting of ambiguous edges (§4.4).

Each contour sample at pixel p with outward normal n looks at the mask at ``p + k n`` for
``k = -w .. w`` (one ``grid_sample`` call for all hypotheses, views and samples). If p is
inside the silhouette the search runs outwards for the first background sample, otherwise
inwards for the first foreground one; the edge is where the (bilinearly interpolated) mask
crosses 0.5 between the last sample on p's side and the first one beyond. Its signed
displacement along n is the residual of the fit; no crossing within the window means the
sample carries no weight.

``search_edges`` and ``ambiguity_weights`` are the references (the specification, and what runs
on CUDA or for tensors that need gradients) of the fused CPU kernels of the same names
(``torchtrack.kernels``), which the tracker's ``Tracker.edgels`` runs as one loop with the feet's
shadows.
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

    What follows is the reference; the fused kernel runs instead where ``kernels.usable`` says so
    of the masks, pixels and normals.
    """
    masks = masks.to(uv.dtype)
    if kernels.usable(masks, uv, normals):
        return kernels.search_edges(masks, uv, normals, window)
    from kornia.geometry.conversions import normalize_pixel_coordinates  # here: the fused path never needs it
    B, V, N, _ = uv.shape
    H, W = masks.shape[-2:]
    S = masks.shape[0] if masks.dim() == 4 else 1
    K = B // S
    images = masks.reshape(S * V, 1, H, W)
    # the samples of each (sequence, view) image together: (S V, 1, K N, 2)
    per_image = lambda x: x.reshape(S, K, V, N, 2).transpose(1, 2).reshape(S * V, 1, K * N, 2)
    # grid_sample's normalized coordinates (align_corners=True: -1 and 1 at the outer pixel centres):
    # the samples by kornia's pixel normalization, their normals by its scale alone
    scale = torch.tensor([2 / max(W - 1, 1), 2 / max(H - 1, 1)], dtype=uv.dtype, device=uv.device)
    centre, step = normalize_pixel_coordinates(per_image(uv), H, W), per_image(normals) * scale
    lookup = lambda grid: F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=True)[:, 0]
    v0 = lookup(centre)                                                  # (S V, 1, K N) the mask at p
    inside = v0 >= 0.5
    sign = torch.where(inside, 1.0, -1.0).to(uv.dtype)                   # search outwards from inside, else inwards
    k = torch.arange(1, window + 1, dtype=uv.dtype, device=uv.device)[:, None, None]
    vals = lookup(torch.addcmul(centre, k, sign[..., None] * step))     # (S V, w, K N) at p + sign k n
    beyond = (vals >= 0.5) != inside                                     # the offsets across the edge
    # j: how many offsets come before the first one across (window where none does)
    j = torch.zeros_like(v0, dtype=torch.long)
    before = torch.ones_like(inside)
    for i in range(window):
        before = before & ~beyond[:, i:i + 1]
        j += before
    found = ~before
    v2 = vals.gather(1, j.clamp(max=window - 1))                         # the first across ...
    v1 = torch.where(j == 0, v0, vals.gather(1, (j - 1).clamp(min=0)))  # ... and the last on p's side
    denom = v1 - v2
    denom = torch.where(denom.abs() < 1e-6, 1e-6, denom)
    frac = ((v1 - 0.5) / denom).clamp(0, 1)                              # where the mask crosses 0.5
    disp = torch.where(found, sign * (j + frac), 0.0)
    back = lambda x: x.reshape(S, V, K, N).transpose(1, 2).reshape(B, V, N)
    return back(disp), back(found)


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

    What follows is the reference; the fused kernel runs instead where ``kernels.usable`` says so
    of every tensor argument.
    """
    B, V, N, _ = edgels.shape
    chunks = sample_chunks(sample_part) if chunks is None else chunks
    if kernels.usable(edgels, disp, sample_part, seg_a, seg_b, seg_part, seg_valid, chunks):
        return kernels.ambiguity_weights(edgels, disp, sample_part, seg_a, seg_b, seg_part, seg_valid, reach, chunks)
    filled = torch.where(chunks >= 0, chunks, chunks[:, :1])             # padding repeats the chunk's first sample
    pts = edgels[:, :, filled]                                           # (B, V, C, L, 2)
    lo = pts.nan_to_num(nan=torch.inf).amin(3)                           # chunk boxes (B, V, C, 2), NaN edgels left out
    hi = pts.nan_to_num(nan=-torch.inf).amax(3)
    seg_lo, seg_hi = torch.minimum(seg_a, seg_b) - reach, torch.maximum(seg_a, seg_b) + reach  # (B, V, S, 2)
    boxes_meet = ((lo[:, :, :, None] <= seg_hi[:, :, None]) & (hi[:, :, :, None] >= seg_lo[:, :, None])).all(-1)
    other_part = sample_part[chunks[:, 0]][:, None] != seg_part[None, :]   # (C, S)
    near = other_part & seg_valid[:, :, None, :] & boxes_meet             # (B, V, C, S)
    b, v, c, s = near.nonzero(as_tuple=True)                             # M candidate pairs
    d2 = point_segment_distance2(pts[b, v, c], seg_a[b, v, s][:, None], seg_b[b, v, s][:, None])  # (M, L)
    flat = (b * V + v)[:, None] * N + filled[c]                          # a repeated sample: the same distance again
    nearest = torch.full((B * V * N,), torch.inf, dtype=edgels.dtype, device=edgels.device)
    nearest = nearest.scatter_reduce(0, flat.flatten(), d2.flatten(), "amin").reshape(B, V, N)
    d_b = nearest.nan_to_num(nan=torch.inf).sqrt().clamp(max=2 * reach)    # no other edge near: beyond reach
    w = d_b / (2 * (disp.abs() + d_b)).clamp(min=1e-9)
    return torch.where(d_b <= reach, w, 1.0)
