"""Model silhouettes and the silhouette error E_S (paper eq. 12), batched over poses.

Each part's projected outline is convex (the convex hull of its projected end ellipses for a
frustum, the projected contour for the ellipsoid), with its vertices at 1/16 pixel precision;
a pixel is foreground when its centre (integer coordinates, OpenCV's convention) lies inside
or on the hull of any part. On the CPU with the fused kernels (``torchtrack.kernels``:
``fill_outlines``, ``xor_counts``) that rule is decided exactly, in integer arithmetic, with
one call for all poses and views. Without them (no compiler, ``TORCHTRACK_FUSED=0``) the hulls
are filled with ``cv2.fillConvexPoly``, which fills the rounded span ``[round(x_left),
round(x_right)]`` of the rows ``round(y_min) .. round(y_max)`` and so also takes pixels whose
centres lie up to half a pixel outside (tests/fit/test_render_reference.py compares it with
exact rasterizations); the intersection of four fills with the outline moved half a pixel left,
right, up and down cancels most of that, so E_S differs from the exact rule only along the
boundaries. Lens distortion bends the outlines by far less than a pixel over one part. Which of
the two rules draws follows the kernels' dispatch (``kernels.usable``): the exact one wherever
the kernels run.
"""
from __future__ import annotations

import cv2
import numpy as np
import torch

from torchtrack import kernels
from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, LUMBAR_DOFS, PART_INDEX, TRUNK_PARTS, BodyModel
from torchtrack.fit.contour import outline_points
from torchtrack.geometry.camera import Cameras
from torchtrack.geometry.pyramid import binary_level

_SHIFT = 4
_HALF_PIXEL = np.array([(1, 0), (-1, 0), (0, 1), (0, -1)], np.int32) << (_SHIFT - 1)   # (4, 2) fixed point


def _outline_pixels(model: BodyModel, pose: torch.Tensor, cams: Cameras, parts: list[int],
                    outline: int = 24) -> np.ndarray:
    """Outline vertices in cv2's fixed point (1/16 px): (B, V, P', M, 2) int32, M = 2 ``outline``
    (``contour.outline_points``' n); P' = P, or P + 1 where both trunk parts are drawn and a pose bends
    the trunk (``_with_trunk``)."""
    uv = outline_points(model, forward_kinematics(model, pose), cams, parts, outline).detach().cpu().double().numpy()
    uv = _with_trunk(uv, pose, parts, outline)
    return np.round(np.nan_to_num(uv, nan=-1e4).clip(-1e5, 1e5) * (1 << _SHIFT)).astype(np.int32)


_LUMBAR = [DOF_INDEX[d] for d in LUMBAR_DOFS]


def _with_trunk(uv: np.ndarray, pose: torch.Tensor, parts: list[int], n: int) -> np.ndarray:
    """The trunk's outlines where both its parts are drawn. The hull of the pelvis's lower end and the
    chest's upper end is the paper's torso exactly; the two parts' own hulls poke out of it by single
    pixels along the cut (polygonal end ellipses, lens distortion). So a straight trunk (lumbar angles
    exactly 0: always, for the paper's body) is drawn as that one hull (the chest's slot a point on
    it), and a bent one as the parts' own hulls plus that hull, which fills the bend's inner wedge.
    uv: (B, V, P, 2n, 2), each frustum's near end first;  pose: (B, 36) -> (B, V, P or P + 1, 2n, 2)"""
    bottom, top = (PART_INDEX[name] for name in TRUNK_PARTS)
    if bottom not in parts or top not in parts:
        return uv
    i, j = parts.index(bottom), parts.index(top)
    whole = np.concatenate([uv[:, :, i, :n], uv[:, :, j, n:]], -2)                 # (B, V, 2n, 2)
    straight = (pose[:, _LUMBAR] == 0).all(-1).cpu().numpy()                     # (B,)
    out = uv.copy() if straight.all() else np.concatenate([uv, whole[:, :, None]], 2)
    out[straight, :, i] = whole[straight]
    out[straight, :, j] = whole[straight][:, :, :1]
    return out


def _fill_layers(layers: np.ndarray, hulls: list, origin: tuple[int, int] = (0, 0)) -> None:
    """Draw the convex ``hulls`` (fixed point, image pixels) into the four ``layers`` (4, h, w),
    each moved half a pixel one way (module docstring); ``layers[:, 0, 0]`` is image pixel
    ``origin`` (x, y). Their AND is the fill: ``_fill``."""
    shifts = _HALF_PIXEL[:, None, None, :] - (np.array(origin, np.int32) << _SHIFT)    # (4, 1, 1, 2)
    for h in hulls:
        for layer, moved in zip(layers, h[None] + shifts):                # (n, 1, 2) each: one numpy op per hull
            cv2.fillConvexPoly(layer, moved, 1, lineType=cv2.LINE_8, shift=_SHIFT)


def _exact() -> bool:
    """Whether the fused kernels draw (the exact rule), else cv2's four fills (module docstring)."""
    return kernels.usable()


def _draw(layers: np.ndarray, pts: np.ndarray, origin: tuple[int, int]) -> None:
    """Draw n poses' parts ``pts`` (n, P, M, 2) fixed point into ``layers`` (n, L, h, w): L = 1,
    the exact rule (``kernels.fill_outlines``, one call), or cv2's four half-pixel-moved layers
    (L = 4) to be AND-ed (``_fill_layers``); ``layers[..., 0, 0]`` is image pixel ``origin``."""
    if layers.shape[1] == 1:
        kernels.fill_outlines(pts, layers.reshape(len(layers), *layers.shape[2:]), origin)
    else:
        for layer, parts in zip(layers, pts):
            _fill_layers(layer, [cv2.convexHull(q) for q in parts], origin)


def _fill(canvas: np.ndarray, hulls: list, origin: tuple[int, int] = (0, 0)) -> None:
    """Set to 1 the pixels of ``canvas`` whose centres lie inside any of the convex ``hulls``
    (fixed point, image pixels; ``canvas[0, 0]`` is image pixel ``origin`` (x, y)): the
    intersection of four fills moved half a pixel each way (module docstring)."""
    layers = np.zeros((len(_HALF_PIXEL),) + canvas.shape, np.uint8)
    _fill_layers(layers, hulls, origin)
    np.bitwise_and.reduce(layers, axis=0, out=canvas)


def own_sizes(cams: Cameras, canvas: tuple[int, int]) -> np.ndarray:
    """Each view's own image size within a canvas of masks (``io.sequence.Sequence.masks`` pads
    smaller images right and bottom): (V, 2) int (h, w), the cameras' sizes, the canvas's where
    a size is unknown (0) or larger."""
    H, W = canvas
    own = cams.sizes.cpu().numpy().astype(np.int64).reshape(-1, 2)
    return np.stack([np.where((own[:, 0] > 0) & (own[:, 0] < H), own[:, 0], H),
                     np.where((own[:, 1] > 0) & (own[:, 1] < W), own[:, 1], W)], 1)


def render_silhouettes(model: BodyModel, pose: torch.Tensor, cams: Cameras, parts: list[int],
                       size: tuple[int, int] | None = None) -> torch.Tensor:
    """Binary model silhouettes. pose: (B, 36) -> (B, V, H, W) uint8 in {0, 1}.

    ``size`` (H, W) defaults to the largest image of the views (the canvas of
    ``Sequence.masks``); pixels past a view's own image are 0."""
    pts = _outline_pixels(model, pose, cams, parts)
    H, W = size or (int(cams.sizes[:, 0].max()), int(cams.sizes[:, 1].max()))
    B, V, P = pts.shape[:3]
    out = np.zeros((B, V, H, W), np.uint8)
    if _exact():
        kernels.fill_outlines(pts.reshape(B * V, *pts.shape[2:]), out.reshape(B * V, H, W))
    else:
        for b in range(B):
            for v in range(V):
                _fill(out[b, v], [cv2.convexHull(pts[b, v, p]) for p in range(P)])
    for v, (h, w) in enumerate(own_sizes(cams, (H, W))):
        out[:, v, h:] = 0
        out[:, v, :, w:] = 0
    return torch.from_numpy(out).to(pose.device)


def _areas(observed: np.ndarray) -> np.ndarray:
    """Foreground pixels of each (S, V, H, W) uint8 {0, 1} mask (cv2's count: one pass over bytes,
    without numpy's widening) -> (S, V) int64"""
    return np.array([[cv2.countNonZero(m) for m in views] for views in observed], np.int64).reshape(observed.shape[:2])


def _xor_counts(pts: np.ndarray, observed: np.ndarray, area: np.ndarray) -> np.ndarray:
    """|model XOR observed| without keeping B model masks: each (hypothesis, view) is drawn
    into one scratch canvas, and only inside the box around its outlines (outside it the
    model is empty, so the XOR there is the observed area).

    pts: (B, V, P, M, 2) from ``_outline_pixels``;  observed: (S, V, H, W) uint8 {0, 1},
    B = S * K sequence-major;  area: (S, V) ``_areas(observed)``  ->  (B, V) int64"""
    if _exact():
        return kernels.xor_counts(pts, observed, area)
    B, V = pts.shape[:2]
    S, _, H, W = observed.shape
    K = B // S
    canvas = np.zeros((H, W), np.uint8)
    out = np.empty((B, V), np.int64)
    lo = np.floor(pts.min(axis=(2, 3)) / (1 << _SHIFT)).astype(np.int64) - 2       # (B, V, 2) x, y
    hi = np.ceil(pts.max(axis=(2, 3)) / (1 << _SHIFT)).astype(np.int64) + 3
    for b in range(B):
        s = b // K
        for v in range(V):
            x0, y0 = max(int(lo[b, v, 0]), 0), max(int(lo[b, v, 1]), 0)
            x1, y1 = min(int(hi[b, v, 0]), W), min(int(hi[b, v, 1]), H)
            if x1 <= x0 or y1 <= y0:
                out[b, v] = area[s, v]
                continue
            roi = canvas[y0:y1, x0:x1]
            _fill(roi, [cv2.convexHull(pts[b, v, p]) for p in range(pts.shape[2])], (x0, y0))
            o = observed[s, v, y0:y1, x0:x1]
            out[b, v] = area[s, v] - cv2.countNonZero(o) + cv2.countNonZero(cv2.bitwise_xor(roi, o))
    return out


def silhouette_error(model_masks: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
    """E_S = |model XOR observed| / |observed| per view (a fraction, not %).

    model_masks: (B, V, H, W);  observed: (V, H, W), or (S, V, H, W) for S sequences batched
    sequence-major (B = S * K), uint8 in {0, 1} or any dtype (nonzero = foreground)
    ->  (B, V); views with an empty observed mask score the model's area over one pixel.
    """
    B, V = model_masks.shape[:2]
    o = _binary(observed).reshape(-1, 1, V, *observed.shape[-2:])       # (S, 1, V, H, W)
    m = _binary(model_masks).reshape(o.shape[0], -1, V, *model_masks.shape[-2:])
    xor = (m ^ o).flatten(3).sum(-1, dtype=torch.int32).to(torch.float64)   # uint8 xor, int32 sums:
    area = o.flatten(3).sum(-1, dtype=torch.int32).clamp(min=1).to(torch.float64)  # the fast path
    return (xor / area).reshape(B, V)


def _observed_at(cams: Cameras, observed: torch.Tensor, factor: float) -> tuple[Cameras, np.ndarray, np.ndarray]:
    """The cameras and silhouettes of pyramid level ``factor``: the observed masks area-averaged
    and thresholded at 0.5. observed: (V, H, W) or (S, V, H, W) full size -> cameras, (S, V, h, w)
    uint8 {0, 1} and their areas (S, V) (``_areas``)."""
    if factor != 1.0:
        observed, cams = binary_level(observed, factor), cams.scaled(factor)
    obs = _binary(observed)
    obs = np.ascontiguousarray(obs.reshape(-1, *obs.shape[-3:]).cpu().numpy())       # (S, V, H, W)
    if len(cams) != obs.shape[1]:
        raise ValueError(f"observed: {obs.shape[1]} views, cameras: {len(cams)}")
    return cams, obs, _areas(obs)


def silhouette_error_at(model: BodyModel, pose: torch.Tensor, cams: Cameras, parts: list[int],
                        observed: torch.Tensor, factor: float = 1.0, outline: int = 24) -> torch.Tensor:
    """E_S at a pyramid level: the one place E_S is computed from poses (tracking, selection
    among hypotheses, initialization, metrics; ``silhouette_error_product`` is the same for a
    grid of poses). The observed masks are area-averaged to ``factor`` (1, 1/2, 1/4, ...) and
    thresholded at 0.5; the model is rendered with the cameras of that level at the same size.
    On a canvas of views of different sizes (``Sequence.masks``) each view counts the pixels of
    its own image only, as it would alone.

    pose: (B, 36);  cams: full-resolution;  observed: (V, H, W) or (S, V, H, W) full-size
    silhouettes (sequence-major, B = S * K);  outline: points per end ellipse of each part's
    outline (``contour.outline_points``; fewer for many poses on small images)  ->  (B, V) fractions"""
    cams, obs, area = _observed_at(cams, observed, factor)
    pts = _outline_pixels(model, pose, cams, parts, outline)
    own = own_sizes(cams, obs.shape[-2:])
    if (own == obs.shape[-2:]).all():
        xor = _xor_counts(pts, obs, area)
    else:   # views of a smaller image on a padded canvas: each size's views on their own images only
        xor = np.empty((pts.shape[0], len(cams)), np.int64)
        for hw in np.unique(own, axis=0):
            v = np.flatnonzero((own == hw).all(1))
            xor[:, v] = _xor_counts(np.ascontiguousarray(pts[:, v]),
                                    np.ascontiguousarray(obs[:, v, :hw[0], :hw[1]]), area[:, v])
    area = area.clip(min=1)
    K = pose.shape[0] // obs.shape[0]
    return torch.from_numpy(xor / np.repeat(area, K, axis=0)).to(pose.device)


def silhouette_error_product(model: BodyModel, base: torch.Tensor, groups: list[tuple[list[int], torch.Tensor]],
                             cams: Cameras, parts: list[int], observed: torch.Tensor,
                             factor: float = 1.0) -> torch.Tensor:
    """``silhouette_error_at`` of every combination of independent alternatives, each part drawn
    once per alternative of the group that moves it instead of once per combination: for a
    grid of both legs' poses (initialization) 15 + 15 renders of three parts replace 225 of
    all. Equal to ``silhouette_error_at`` on the combined poses: the four half-pixel layers
    (``_fill_layers``) of the groups are OR-ed before their AND, as one pose's parts are.

    base: (36,) the pose outside the groups;  groups: G pairs (DOF indices d_g, values (n_g, d_g)),
    the DOFs of different groups moving different ``parts``;  observed: (V, H, W) full size
    ->  (n_1, ..., n_G, V) fractions"""
    cams, obs, area = _observed_at(cams, observed, factor)
    obs, area = obs[0], area[0]
    moved = [model.ancestors[parts][:, dofs].any(1).tolist() for dofs, _ in groups]    # per group: (len(parts),)
    if any(sum(col) > 1 for col in zip(*moved)):
        raise ValueError("silhouette_error_product: a part is moved by two groups")
    V = obs.shape[0]
    own = own_sizes(cams, obs.shape[-2:])                                # drawn within each view's own image
    L = 1 if _exact() else len(_HALF_PIXEL)                              # layers per drawing (_draw)

    def pixels(poses, chosen):                                            # (n, V, len(chosen), M, 2)
        return _outline_pixels(model, poses, cams, chosen) if chosen else np.zeros((len(poses), V, 0, 1, 2), np.int32)

    rest = pixels(base[None], [p for i, p in enumerate(parts) if not any(m[i] for m in moved)])
    drawn = []
    for (dofs, values), m in zip(groups, moved):
        poses = base.expand(len(values), -1).clone()
        poses[:, dofs] = values.to(poses)
        drawn.append(pixels(poses, [p for p, keep in zip(parts, m) if keep]))
    counts = [len(values) for _, values in groups]
    out = np.empty((V, *counts), np.float64)
    present = [r for r in [rest, *drawn] if r.shape[2]]
    for v in range(V):
        if present:                                                       # the box around every outline
            lo = np.floor(np.min([r[:, v].min(axis=(0, 1, 2)) for r in present], 0) / (1 << _SHIFT)).astype(int) - 2
            hi = np.ceil(np.max([r[:, v].max(axis=(0, 1, 2)) for r in present], 0) / (1 << _SHIFT)).astype(int) + 3
            x0, y0, x1, y1 = max(lo[0], 0), max(lo[1], 0), min(hi[0], own[v, 1]), min(hi[1], own[v, 0])
        if not present or x1 <= x0 or y1 <= y0:
            out[v] = area[v]
            continue
        box = (L, y1 - y0, x1 - x0)
        combined = np.zeros((1, *box), np.uint8)
        _draw(combined, rest[:, v], (x0, y0))
        layers = []
        for r in drawn:
            layers.append(np.zeros((len(r), *box), np.uint8))
            _draw(layers[-1], r[:, v], (x0, y0))
        o = obs[v, y0:y1, x0:x1]
        mismatch = _combined_mismatches if L == 1 else _layered_mismatches
        out[v] = area[v] - cv2.countNonZero(o) + mismatch(combined[0], layers, o)
    out /= area.clip(min=1).reshape(V, *[1] * len(groups))
    return torch.from_numpy(np.moveaxis(out, 0, -1)).to(base.device)


def _combined_mismatches(rest: np.ndarray, layers: list[np.ndarray], observed: np.ndarray) -> np.ndarray:
    """|rest OR a_1 OR ... OR a_G  XOR  observed| for every combination of one drawing a_g per
    group, without drawing the combinations. Outside ``rest``, with a' = 1 - a and w = 1 - 2 o,
    a pixel's mismatch is (1 - o) - w * a'_1 ... a'_G: a sum over pixels of a product of one
    factor per group, i.e. a chain of matrix products (exact in float32: its terms are -1, 0 or
    1 and its sums whole numbers far below 2^24). Only pixels that some drawing fills and
    ``rest`` does not need the product; elsewhere every combination is the same.

    rest: (1, h, w) uint8 {0, 1} (the parts no group moves);  layers: G arrays (n_g, 1, h, w),
    each group's drawings;  observed: (h, w) uint8 {0, 1}  ->  (n_1, ..., n_G) int64"""
    rest = rest[0].astype(bool)
    own = [a.reshape(len(a), -1) for a in layers]                           # (n_g, h * w) each
    some = np.zeros(rest.size, bool)
    for a in own:
        some |= np.bitwise_or.reduce(a, axis=0).astype(bool)
    rest, obs = rest.ravel(), observed.ravel().astype(bool)
    free = some & ~rest
    fixed = int(np.count_nonzero(rest & ~obs) + np.count_nonzero(~rest & ~free & obs)
                + np.count_nonzero(free & ~obs))
    idx = np.flatnonzero(free)
    empty = [1.0 - a[:, idx].astype(np.float32) for a in own]               # a' (n_g, p) each
    chain = empty[0] * (1.0 - 2.0 * obs[idx]).astype(np.float32)
    for a in empty[1:-1]:
        chain = (chain[:, None, :] * a[None]).reshape(-1, len(idx))
    term = chain @ empty[-1].T if len(empty) > 1 else chain.sum(1)
    return fixed - np.rint(term).astype(np.int64).reshape([len(a) for a in own])


def _layered_mismatches(rest: np.ndarray, layers: list[np.ndarray], observed: np.ndarray) -> np.ndarray:
    """``_combined_mismatches`` for cv2's four half-pixel layers (L = 4, ``_draw``), whose AND after
    the groups' OR does not factor: every combination drawn by broadcasting.

    rest: (L, h, w);  layers: G arrays (n_g, L, h, w);  observed: (h, w)  ->  (n_1, ..., n_G) int64"""
    combined = rest
    for g, a in enumerate(layers):
        shape = [1] * len(layers) + list(a.shape[1:])
        shape[g] = len(a)
        combined = combined | a.reshape(shape)                             # (n_1 or 1, ..., L, h, w)
    xor = np.bitwise_and.reduce(combined, axis=-3) ^ observed
    return xor.sum(axis=(-1, -2), dtype=np.int64)


def _binary(mask: torch.Tensor) -> torch.Tensor:
    """uint8 in {0, 1}: uint8 masks are taken to be 0/1 already (as rendered and as read)."""
    return mask if mask.dtype == torch.uint8 else (mask != 0).to(torch.uint8)
