"""Occluding contours of the model's ellipsoid and elliptic frusta (paper §4.1, Figure 3).

Geometry in a part's shape frame (see ``torchtrack.body.model``): a frustum surface is
``P(s, phi) = ((1 + k s) a cos(phi), (1 + k s) b sin(phi), s h)`` with ``k = m - 1``. Its
outward normal ``n(phi) = (h b cos(phi), h a sin(phi), -k a b)`` is constant along each
ruling, so a ruling is either front- or back-facing to a camera at C (shape frame), with

    f(phi) = n(phi) . (C - P(0, phi)) = R cos(phi - phi0) - c,
    R cos(phi0) = h b C_x,  R sin(phi0) = h a C_y,  c = a b (h + k C_z).

The two contour generators (the "curved sides", always tracked) are the rulings at
``phi0 +- alpha`` with ``alpha = acos(c / R)``. A rim (end ellipse) point is on the contour
where its cap and the side disagree in facing: the back-facing arc of a front-facing cap or
the front-facing arc of a back-facing cap. The head's contour is the ellipsoid cut by the
polar plane of the camera centre. Rims are sampled only for parts flagged in ``END_FLAGS``.

Image normals point out of the part: perpendicular to the projected tangent, on the side of
the projected radial direction (from the part's axis to the sample).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from .body.kinematics import Kinematics
from .body.model import PART_INDEX, BodyModel
from .camera import Cameras, matvec

GEN0, GEN1, RIM0, RIM1, ELLIPSOID = range(5)

#: Parts whose (near end, far end) rims are tracked (paper §4.1: "individual body parts are
#: flagged if either end should be tracked"). The others end inside a neighbour.
END_FLAGS = {"l_hand": (False, True), "r_hand": (False, True), "l_foot": (True, True), "r_foot": (True, True)}


@dataclass
class ContourTemplate:
    """Where samples sit on the model, independent of pose: N samples.

    part: (N,) part index;  kind: (N,) one of GEN0, GEN1, RIM0, RIM1, ELLIPSOID;
    u: (N,) position in [0, 1] along its curve;  segments: (S, 2) sample pairs joined into
    polyline segments (``polylines`` templates; empty for ``build``)
    """
    part: torch.Tensor
    kind: torch.Tensor
    u: torch.Tensor
    segments: torch.Tensor

    num_frusta: int = field(init=False)  # samples on frusta; they come first, the ellipsoids' after

    def __post_init__(self):
        self.num_frusta = int((self.kind != ELLIPSOID).sum())

    def to(self, device, dtype=None) -> "ContourTemplate":
        """The template on ``device``, ``u`` in ``dtype`` (done once, not per evaluation)."""
        return ContourTemplate(self.part.to(device), self.kind.to(device), self.u.to(device, dtype or self.u.dtype),
                               self.segments.to(device))

    @staticmethod
    def build(model: BodyModel, parts: list[int], samples_per_metre: float, spacing: float = 1.0,
              min_samples: int = 3) -> "ContourTemplate":
        """Samples about ``spacing`` pixels apart at an image scale of ``samples_per_metre``
        (pixels per metre at the subject), at the middles of equal steps along each curve."""
        count = lambda kind, length: max(min_samples, math.ceil(length * samples_per_metre / spacing))
        return ContourTemplate._make(model, parts, count, polyline=False)

    @staticmethod
    def polylines(model: BodyModel, parts: list[int], arc_segments: int = 12, rim_segments: int = 4) -> "ContourTemplate":
        """The predicted edges as polylines (for distances to them): a contour generator is
        one segment (a straight line in 3D), the head's contour ``arc_segments``, an end's rim
        (a hand's or a foot's visible half ellipse, a few cm across) ``rim_segments``: 4 keep
        within 0.08 of its radius, under 1 px at full size (with 12 the whole body's ambiguity
        test took 6.6 instead of 5.4 ms per frame)."""
        count = lambda kind, length: 1 if kind in (GEN0, GEN1) else rim_segments if kind in (RIM0, RIM1) else arc_segments
        return ContourTemplate._make(model, parts, count, polyline=True)

    @staticmethod
    def _make(model: BodyModel, parts: list[int], count, polyline: bool) -> "ContourTemplate":
        """count(kind, length in metres) -> steps along that curve; with ``polyline`` the curve
        ends are included and consecutive samples form segments."""
        names = list(PART_INDEX)
        part, kind, u, segs = [], [], [], []

        def add(p, k, length):
            n = count(k, length)
            t = torch.linspace(0, 1, n + 1, dtype=torch.float64) if polyline else (torch.arange(n) + 0.5) / n
            start = len(part)
            part.extend([p] * len(t))
            kind.extend([k] * len(t))
            u.extend(t.tolist())
            if polyline:
                segs.extend([(start + i, start + i + 1) for i in range(len(t) - 1)])

        for p in parts:
            if bool(model.is_ellipsoid[p]):
                continue
            h, a, b, m = model.part_params[p].tolist()
            add(p, GEN0, h)
            add(p, GEN1, h)
            near, far = END_FLAGS.get(names[p], (False, False))
            perimeter = math.pi * (a + b)                      # a half ellipse: the visible arc at most
            if near:
                add(p, RIM0, perimeter)
            if far:
                add(p, RIM1, perimeter * m)
        for p in parts:                                        # ellipsoids after all frusta
            if bool(model.is_ellipsoid[p]):
                c, a, b, _ = model.part_params[p].tolist()
                add(p, ELLIPSOID, 2 * math.pi * max(a, b, c))
        return ContourTemplate(torch.tensor(part), torch.tensor(kind), torch.tensor(u, dtype=torch.float64),
                               torch.tensor(segs, dtype=torch.long).reshape(-1, 2))

    @staticmethod
    def joined(inner: "ContourTemplate", outer: "ContourTemplate") -> tuple["ContourTemplate", slice]:
        """One template that evaluates two in a single ``occluding_contours`` call: outer's
        frusta, all of inner, outer's ellipsoids (frusta stay first, inner stays contiguous).

        -> the template (its segments are outer's, renumbered) and the slice of inner's samples"""
        n_in, n_fr = len(inner.part), outer.num_frusta
        cat = lambda name: torch.cat([getattr(outer, name)[:n_fr], getattr(inner, name), getattr(outer, name)[n_fr:]])
        where = torch.arange(len(outer.part), device=outer.part.device)
        where = torch.where(where < n_fr, where, where + n_in)
        joined = ContourTemplate(cat("part"), cat("kind"), cat("u"), where[outer.segments])
        return joined, slice(n_fr, n_fr + n_in)


@dataclass
class Contours:
    """Contour samples of B poses in V views (N samples of a template).

    points: (B, V, N, 3) world positions;  uv: (B, V, N, 2) pixels;  normals: (B, V, N, 2) unit
    outward image normals;  jac: (B, V, N, 2, 3) d(uv)/d(points);  valid: (B, V, N) bool
    (normals and jac are None when not asked for)
    """
    points: torch.Tensor
    uv: torch.Tensor
    normals: torch.Tensor
    jac: torch.Tensor
    valid: torch.Tensor

    def subset(self, samples: slice) -> "Contours":
        """The contours of a slice of the samples (views, no copies)."""
        sub = lambda x: None if x is None else x[:, :, samples]
        return Contours(sub(self.points), sub(self.uv), sub(self.normals), sub(self.jac), sub(self.valid))



def frustum_surface(h, a, b, m, s, phi) -> torch.Tensor:
    """Points ``P(s, phi)`` on frusta (h, a, b, m) in their shape frames (module docstring);
    tensor arguments broadcast together -> (..., 3)."""
    scale = 1 + (m - 1) * s
    return torch.stack(torch.broadcast_tensors(scale * a * torch.cos(phi), scale * b * torch.sin(phi), s * h), -1)


def _camera_in_shape_frames(kin: Kinematics, cams: Cameras) -> torch.Tensor:
    """Camera centres in every part's shape frame: (B, V, P, 3)."""
    R, o = kin.frames[..., :3, :3], kin.frames[..., :3, 3]               # (B, P, 3, 3), (B, P, 3)
    d = cams.centers[None, :, None, :] - o[:, None]                      # (B, V, P, 3)
    return (R.transpose(-1, -2)[:, None] @ d[..., None])[..., 0]


def _frustum_local(tpl_part, kind, u, params, C):
    """Shape-frame sample points, tangents and axis points of frustum samples.

    params: (P, 4);  C: (B, V, P, 3) -> point, tangent, axis point: (B, V, n, 3); valid (B, V, n)
    """
    h, a, b, m = (params[tpl_part, i] for i in range(4))                 # (n,)
    k = m - 1
    Cs = C[:, :, tpl_part]                                               # (B, V, n, 3)
    A = h * b * Cs[..., 0]
    Bq = h * a * Cs[..., 1]
    R = torch.sqrt(A * A + Bq * Bq).clamp(min=1e-12)
    c = a * b * (h + k * Cs[..., 2])
    ratio = c / R
    alpha = torch.acos(ratio.clamp(-1.0, 1.0))
    phi0 = torch.atan2(Bq, A)
    is_gen = kind <= GEN1
    s = torch.where(is_gen, u, (kind == RIM1).to(u.dtype)).expand_as(alpha)
    cap_front = torch.where(kind == RIM1, Cs[..., 2] > h, Cs[..., 2] < 0)
    # rims: the back-facing arc of a front-facing cap, else the front-facing arc
    arc_start = torch.where(cap_front, phi0 + alpha, phi0 - alpha)
    arc_len = torch.where(cap_front, 2 * math.pi - 2 * alpha, 2 * alpha)
    phi_gen = phi0 + torch.where(kind == GEN0, alpha, -alpha)
    phi = torch.where(is_gen, phi_gen, arc_start + u * arc_len)
    valid = torch.where(is_gen, ratio.abs() < 1 - 1e-6, arc_len > 1e-6)
    scale = 1 + k * s
    cos, sin = torch.cos(phi), torch.sin(phi)
    point = torch.stack([scale * a * cos, scale * b * sin, s * h], -1)
    t_gen = torch.stack([k * a * cos, k * b * sin, h.expand_as(cos)], -1)
    t_rim = torch.stack([-scale * a * sin, scale * b * cos, torch.zeros_like(cos)], -1)
    tangent = torch.where(is_gen[..., None], t_gen, t_rim)
    axis = torch.stack([torch.zeros_like(s), torch.zeros_like(s), s * h], -1)
    return point, tangent, axis, valid


def _ellipsoid_local(tpl_part, u, params, C):
    """Shape-frame contour points of ellipsoid samples (polar-plane construction).

    -> point, tangent, centre (B, V, n, 3); valid (B, V, n)
    """
    c, a, b = params[tpl_part, 0], params[tpl_part, 1], params[tpl_part, 2]
    S = torch.stack([a, b, c], -1)                                       # (n, 3)
    y = C[:, :, tpl_part] / S                                            # camera in unit-sphere coords
    r2 = (y * y).sum(-1, keepdim=True).clamp(min=1e-12)
    valid = r2[..., 0] > 1 + 1e-9
    centre = y / r2
    radius = torch.sqrt((1 - 1 / r2).clamp(min=0))
    d = y / torch.sqrt(r2)
    helper = torch.where(d[..., 2:].abs() < 0.9, torch.tensor([0.0, 0.0, 1.0], dtype=y.dtype, device=y.device),
                         torch.tensor([1.0, 0.0, 0.0], dtype=y.dtype, device=y.device))
    e1 = torch.cross(d, helper, dim=-1)
    e1 = e1 / e1.norm(dim=-1, keepdim=True)
    e2 = torch.cross(d, e1, dim=-1)
    phi = (2 * math.pi * u)[..., None]
    point = S * (centre + radius * (e1 * torch.cos(phi) + e2 * torch.sin(phi)))
    tangent = S * radius * (-e1 * torch.sin(phi) + e2 * torch.cos(phi))
    return point, tangent, torch.zeros_like(point), valid


def occluding_contours(model: BodyModel, kin: Kinematics, cams: Cameras, tpl: ContourTemplate,
                       normals: bool = True) -> Contours:
    """Sample the occluding contours of the template's N samples for the B poses of ``kin``
    in the V views of ``cams`` -> Contours with (B, V, N, ...) tensors (see ``Contours``).
    Without ``normals`` only points, pixels and validity are computed (normals, jac: None)."""
    dev, dt = kin.frames.device, kin.frames.dtype
    part, kind, u = tpl.part.to(dev), tpl.kind.to(dev), tpl.u.to(device=dev, dtype=dt)
    C = _camera_in_shape_frames(kin, cams)                                # (B, V, P, 3)
    n_fr = tpl.num_frusta  # templates hold frusta first, then ellipsoids
    pieces = []
    if n_fr:
        pieces.append(_frustum_local(part[:n_fr], kind[:n_fr], u[:n_fr], model.part_params, C))
    if n_fr < len(part):
        pieces.append(_ellipsoid_local(part[n_fr:], u[n_fr:], model.part_params, C))
    local, tangent, axis, valid = (torch.cat(x, dim=2) for x in zip(*pieces))
    F = kin.frames[:, None, part]                                         # (B, 1, N, 4, 4)
    Rf, of = F[..., :3, :3], F[..., :3, 3]
    world = matvec(Rf, local) + of
    depth = matvec(cams.R[:, None, 2:], world)[..., 0] + cams.T[:, None, 2]
    valid = valid & (depth > 1e-2)                                        # in front of the camera
    if not normals:
        return Contours(world, cams.project(world), None, None, valid)
    uv, J = cams.project_with_jacobian(world)
    # image tangent and radial (axis -> point) directions through the projection Jacobian
    t_img = matvec(J, matvec(Rf, tangent))
    radial = matvec(J, matvec(Rf, local - axis))
    nrm = torch.stack([-t_img[..., 1], t_img[..., 0]], -1)
    nrm = nrm / nrm.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    nrm = torch.where((radial * nrm).sum(-1, keepdim=True) < 0, -nrm, nrm)
    return Contours(world, uv, nrm, J, valid)


def outline_points(model: BodyModel, kin: Kinematics, cams: Cameras, parts: list[int], n: int = 24) -> torch.Tensor:
    """Points whose convex hull is each part's projected outline (for rendering).

    Frusta: both end ellipses (n points each); ellipsoids: the contour (2n points).
    -> pixels (B, V, len(parts), 2n, 2)
    """
    dev, dt = kin.frames.device, kin.frames.dtype
    phi = torch.arange(n, device=dev, dtype=dt) * (2 * math.pi / n)
    out = []
    C = None
    for p in parts:
        if bool(model.is_ellipsoid[p]):
            if C is None:
                C = _camera_in_shape_frames(kin, cams)
            t = torch.full((2 * n,), p, device=dev, dtype=torch.long)
            local, _, _, _ = _ellipsoid_local(t, torch.arange(2 * n, device=dev, dtype=dt) / (2 * n),
                                              model.part_params, C)        # (B, V, 2n, 3)
        else:
            ends = torch.tensor([[0.0], [1.0]], device=dev, dtype=dt)
            local = frustum_surface(*model.part_params[p], ends, phi).reshape(-1, 3)   # both end ellipses
            local = local[None, None].expand(kin.frames.shape[0], len(cams), -1, -1)
        F = kin.frames[:, None, p, None]                                  # (B, 1, 1, 4, 4)
        out.append((F[..., :3, :3] @ local[..., None])[..., 0] + F[..., :3, 3])
    return cams.project(torch.stack(out, 2).flatten(2, 3)).unflatten(2, (len(parts), 2 * n))
