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
The trunk's two parts (``TRUNK_PARTS``) are one frustum cut in two: their generators are
sampled as one curve, so that with the lumbar angles 0 the samples are those of one torso,
and the ambiguity test takes neither's edges for another part's (``ContourTemplate.surface``).

Image normals point out of the part: perpendicular to the projected tangent, on the side of
the projected radial direction (from the part's axis to the sample).

Layout: a template bound to a model (``SamplePlan``) holds every pose-independent per-sample
constant; the samples are computed in each camera's frame with the coordinate axis first
((3, B, V, N): each coordinate a contiguous array, rather than a trailing size-3 axis), and the
projection's Jacobian stays factored (``camera.PixelJacobian``). ``SamplePlan.projected`` and
``outline_points`` are the references of the fused CPU kernels ``project_samples`` and
``outline_points`` (``torchtrack.kernels``), which run instead for CPU tensors that need no
gradient; the masks and blends written with multiply-adds here are the kernels' arithmetic too.
"""
from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field

import torch

from torchtrack import kernels
from torchtrack.body.kinematics import Kinematics
from torchtrack.body.model import PART_INDEX, TRUNK_PARTS, BodyModel
from torchtrack.geometry.camera import Cameras, PixelJacobian, matvec

GEN0, GEN1, RIM0, RIM1, ELLIPSOID = range(5)

#: Parts whose (near end, far end) rims are tracked (paper §4.1: "individual body parts are
#: flagged if either end should be tracked"). The others end inside a neighbour.
END_FLAGS = {"l_hand": (False, True), "r_hand": (False, True), "l_foot": (True, True), "r_foot": (True, True)}


@dataclass
class ContourTemplate:
    """Where samples sit on the model, independent of pose: N samples.

    part: (N,) part index;  kind: (N,) one of GEN0, GEN1, RIM0, RIM1, ELLIPSOID;
    u: (N,) position in [0, 1] along its curve;  segments: (S, 2) sample pairs joined into
    polyline segments (``polylines`` templates; empty for ``build``);  surface: (N,) the part
    index with the trunk's parts as one (the ambiguity test's idea of "another part")
    """
    part: torch.Tensor
    kind: torch.Tensor
    u: torch.Tensor
    segments: torch.Tensor

    num_frusta: int = field(init=False)  # samples on frusta; they come first, the ellipsoids' after
    surface: torch.Tensor = field(init=False)

    def __post_init__(self):
        self.num_frusta = int((self.kind != ELLIPSOID).sum())
        bottom, top = (PART_INDEX[n] for n in TRUNK_PARTS)
        self.surface = torch.where(self.part == top, bottom, self.part)

    def to(self, device, dtype=None) -> "ContourTemplate":
        """The template on ``device``, ``u`` in ``dtype`` (done once, not per evaluation)."""
        return ContourTemplate(self.part.to(device), self.kind.to(device), self.u.to(device, dtype or self.u.dtype),
                               self.segments.to(device))

    def subset(self, keep: torch.Tensor) -> "ContourTemplate":
        """The samples where ``keep`` (N,) bool, in order (a template without segments)."""
        if len(self.segments):
            raise ValueError("subset: a template with segments (polylines) cannot be cut")
        return ContourTemplate(self.part[keep], self.kind[keep], self.u[keep], self.segments)

    @staticmethod
    def build(model: BodyModel, parts: list[int], samples_per_metre: float, spacing: float = 1.0,
              min_samples: int = 3, part_spacing: dict[int, float] | None = None) -> "ContourTemplate":
        """Samples about ``spacing`` pixels apart at an image scale of ``samples_per_metre``
        (pixels per metre at the subject), at the middles of equal steps along each curve;
        ``part_spacing``: another spacing for some parts (part index -> pixels)."""
        gaps = part_spacing or {}
        count = lambda p, kind, length: max(min_samples, math.ceil(length * samples_per_metre / gaps.get(p, spacing)))
        return ContourTemplate._make(model, parts, count, polyline=False)

    @staticmethod
    def polylines(model: BodyModel, parts: list[int], arc_segments: int = 12,
                  rim_segments: int = 4) -> "ContourTemplate":
        """The predicted edges as polylines (for distances to them): a contour generator is
        one segment (a straight line in 3D), the head's contour ``arc_segments``, an end's rim
        (a hand's or a foot's visible half ellipse, a few cm across) ``rim_segments``: 4 keep
        within 0.08 of its radius, under 1 px at full size, where more segments would only make
        the ambiguity test slower."""
        count = lambda p, kind, length: (1 if kind in (GEN0, GEN1) else rim_segments if kind in (RIM0, RIM1)
                                         else arc_segments)
        return ContourTemplate._make(model, parts, count, polyline=True)

    @staticmethod
    def _make(model: BodyModel, parts: list[int], count, polyline: bool) -> "ContourTemplate":
        """count(part, kind, length in metres) -> steps along that curve; with ``polyline`` the curve
        ends are included and consecutive samples form segments."""
        names = list(PART_INDEX)
        part, kind, u, segs = [], [], [], []

        def add(p, k, length):
            n = count(p, k, length)
            t = torch.linspace(0, 1, n + 1, dtype=torch.float64) if polyline else (torch.arange(n) + 0.5) / n
            start = len(part)
            part.extend([p] * len(t))
            kind.extend([k] * len(t))
            u.extend(t.tolist())
            if polyline:
                segs.extend([(start + i, start + i + 1) for i in range(len(t) - 1)])

        trunk = [PART_INDEX[n] for n in TRUNK_PARTS]
        one_trunk = not polyline and all(p in parts for p in trunk)   # polylines: two collinear segments

        def add_trunk():
            """The trunk's generators as one curve each (module docstring), cut between its parts."""
            (bottom, top), (h0, h1) = trunk, (float(model.part_params[p, 0]) for p in trunk)
            for k in (GEN0, GEN1):
                n = count(bottom, k, h0 + h1)
                t = ((torch.arange(n, dtype=torch.float64) + 0.5) / n * (h0 + h1)).tolist()
                below = [x / h0 for x in t if x < h0]
                above = [(x - h0) / h1 for x in t if x >= h0]
                part.extend([bottom] * len(below) + [top] * len(above))
                kind.extend([k] * len(t))
                u.extend(below + above)

        for p in parts:
            if bool(model.is_ellipsoid[p]):
                continue
            if one_trunk and p in trunk:
                if p == trunk[0]:
                    add_trunk()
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
    (normals and jac are None when not asked for; the tracker's own, ``Linearization.contours``,
    hold no points nor jac: it works in each camera's frame, see ``SamplePlan``)
    """
    points: torch.Tensor
    uv: torch.Tensor
    normals: torch.Tensor
    jac: torch.Tensor
    valid: torch.Tensor


def frustum_surface(h, a, b, m, s, phi) -> torch.Tensor:
    """Points ``P(s, phi)`` on frusta (h, a, b, m) in their shape frames (module docstring);
    tensor arguments broadcast together -> (..., 3)."""
    scale = 1 + (m - 1) * s
    return torch.stack(torch.broadcast_tensors(scale * a * torch.cos(phi), scale * b * torch.sin(phi), s * h), -1)


def _positive(x: torch.Tensor) -> torch.Tensor:
    """1.0 where x > 0, else 0.0: a float mask for blending by multiply-adds (``sign`` and ``relu``
    cost a fraction of a comparison and a cast to float on large arrays)."""
    return torch.sign(x).relu_()


def _camera_in_shape_frames(kin: Kinematics, cams: Cameras) -> torch.Tensor:
    """Camera centres in every part's shape frame: (B, V, P, 3)."""
    R, o = kin.frames[..., :3, :3], kin.frames[..., :3, 3]               # (B, P, 3, 3), (B, P, 3)
    d = cams.centers[None, :, None, :] - o[:, None]                      # (B, V, P, 3)
    return (R.transpose(-1, -2)[:, None] @ d[..., None])[..., 0]


def _ellipsoid_local(axes: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, C: torch.Tensor):
    """Shape-frame contour points of ellipsoid samples (polar-plane construction), coordinates
    first like ``SamplePlan.camera_frame``.

    axes: (3, n) the samples' semi-axes (a, b, c) along x, y, z;  cos, sin: (n,) of the angle
    2 pi u along the contour;  C: (3, B, V, n) the camera centre in each sample's shape frame
    ->  point, tangent (3, B, V, n); valid (B, V, n)
    """
    axes = axes[:, None, None]                                           # (3, 1, 1, n)
    y = C / axes                                                         # camera in unit-sphere coords
    r2 = (y * y).sum(0).clamp(min=1e-12)
    valid = r2 > 1 + 1e-9
    inv = 1 / r2
    radius = torch.sqrt((1 - inv).clamp(min=0))
    d = y * torch.sqrt(inv)
    # e1 = d x helper: the z axis as helper unless d is within ~25 deg of it, then the x axis
    z = _positive(0.9 - d[2].abs())                                      # 1.0: the z axis as the helper
    x = 1 - z
    e1 = torch.stack([z * d[1], x * d[2] - z * d[0], -x * d[1]])
    e1 = e1 / torch.sqrt((e1 * e1).sum(0))
    e2 = torch.linalg.cross(d, e1, dim=0)
    point = axes * (y * inv + radius * (e1 * cos + e2 * sin))
    tangent = axes * radius * (e2 * cos - e1 * sin)
    return point, tangent, valid


def _ellipsoid_terms(params: torch.Tensor, part: torch.Tensor, u: torch.Tensor):
    """``_ellipsoid_local``'s per-sample constants: semi-axes (3, n) from ``params`` rows
    (c, a, b, _) and cos, sin (n,) of 2 pi u."""
    phi = 2 * math.pi * u
    return params[part][:, [1, 2, 0]].T, torch.cos(phi), torch.sin(phi)


#: The per-sample constants of frustum samples (rows of ``SamplePlan.frustum``): with
#: s = u on a contour generator, 0 / 1 on the near / far rim, and k = m - 1:
#: h b, h a, a b h, a b k (for f(phi)); the cap's plane z and facing sign (rims); the generator's
#: sign of alpha (+1 GEN0, -1 GEN1, 0 rims); u on rims (0 on generators); the point's
#: ((1 + k s) a, (1 + k s) b, s h); the tangent's (cos, sin) coefficients of x and y and its z.
FRUSTUM_ROWS = ("hb", "ha", "abh", "abk", "cap_z", "cap_sign", "gen_sign", "rim_u", "sa", "sb", "sh",
                "tx_cos", "tx_sin", "ty_cos", "ty_sin", "tz")


@dataclass
class SamplePlan:
    """A template bound to a body model: what the contour of each sample needs that does
    not depend on the pose, computed once (per pyramid level in the tracker) instead of on
    every call. The template's n frustum samples come first, then its ellipsoid samples.

    part: (N,) part index;  frustum: (len(FRUSTUM_ROWS), n) constants;  is_gen, is_rim: (n,)
    1.0 on contour generators / rims, else 0;
    ellipsoid: the ellipsoid samples' semi-axes (3, N - n) and cos, sin (N - n,) of their
    angles (``_ellipsoid_terms``);  pick: (P, N) one-hot of ``part``: per-part values gathered
    per sample as a matrix product (exact, and far faster than indexing a last axis)
    """
    part: torch.Tensor
    frustum: torch.Tensor
    is_gen: torch.Tensor
    is_rim: torch.Tensor
    ellipsoid: tuple
    pick: torch.Tensor

    @staticmethod
    def of(model: BodyModel, tpl: ContourTemplate) -> "SamplePlan":
        dev, dt = model.part_params.device, model.part_params.dtype
        part, kind, u = tpl.part.to(dev), tpl.kind.to(dev), tpl.u.to(device=dev, dtype=dt)
        n = tpl.num_frusta
        kf, uf = kind[:n], u[:n]
        h, a, b, m = model.part_params[part[:n]].unbind(-1)
        k = m - 1
        is_gen, rim1 = kf <= GEN1, kf == RIM1
        one, zero = torch.ones_like(uf), torch.zeros_like(uf)
        s = torch.where(is_gen, uf, rim1.to(dt))
        sa, sb = (1 + k * s) * a, (1 + k * s) * b
        rows = dict(hb=h * b, ha=h * a, abh=a * b * h, abk=a * b * k, cap_z=torch.where(rim1, h, zero),
                    cap_sign=torch.where(rim1, one, -one),
                    gen_sign=torch.where(kf == GEN0, one, torch.where(kf == GEN1, -one, zero)),
                    rim_u=torch.where(is_gen, zero, uf), sa=sa, sb=sb, sh=s * h,
                    tx_cos=torch.where(is_gen, k * a, zero), tx_sin=torch.where(is_gen, zero, -sa),
                    ty_cos=torch.where(is_gen, zero, sb), ty_sin=torch.where(is_gen, k * b, zero),
                    tz=torch.where(is_gen, h, zero))
        pick = torch.nn.functional.one_hot(part, len(model.part_params)).T.to(dt)
        return SamplePlan(part, torch.stack([rows[r] for r in FRUSTUM_ROWS]), is_gen.to(dt), (~is_gen).to(dt),
                          _ellipsoid_terms(model.part_params, part[n:], u[n:]), pick)

    @property
    def num_frusta(self) -> int:
        return self.frustum.shape[1]

    def projected(self, kin: Kinematics, cams: Cameras, jacobian: bool = True) -> "ProjectedSamples":
        """The samples in each camera's frame, projected, with their image normals and the
        rows' directions J^T n (what a Gauss-Newton step needs of them); ``jacobian``: also
        d(uv)/d(points) (``ProjectedSamples.dj``; else None where the fused kernel runs). The
        reference is ``camera_frame``, then ``Cameras.project_camera_frame``, ``image_normals``
        and ``PixelJacobian.apply_transposed``; the kernel ``project_samples`` runs instead where
        ``kernels.usable`` says so of every tensor it reads (frames, cameras, the plan's
        constants). kin: B poses' ``Kinematics``;  cams: V views  ->  (3 or 2, B, V, N) arrays."""
        if kernels.usable(kin.frames, cams.R, cams.T, cams.K, cams.dist, self.part, self.frustum, self.is_gen,
                          *self.ellipsoid):
            out, valid = kernels.project_samples(self, kin.frames, cams, jacobian)
            points, uv, normals, jtn = out[:3], out[3:5], out[5:7], out[7:10]
            dj = PixelJacobian(out[10:14].unflatten(0, (2, 2)), out[14:16], out[16]) if jacobian else None
            return ProjectedSamples(points, uv, normals, valid, dj, jtn)
        cs = self.camera_frame(kin, cams)
        uv, dj = cams.project_camera_frame(cs.points)
        normals = image_normals(dj, cs.tangent, cs.radial)
        return ProjectedSamples(cs.points, uv, normals, cs.valid, dj, dj.apply_transposed(normals))

    def camera_frame(self, kin: Kinematics, cams: Cameras) -> "CameraSamples":
        """The samples' contour points, tangents and radial directions in each camera's frame."""
        ext = torch.cat([cams.R, cams.T[..., None]], -1)                     # (V, 3, 4)
        G = ext[None, :, None] @ kin.frames[:, None]                         # shape frame -> camera (B, V, P, 3, 4)
        C = -(G[..., :3].transpose(-1, -2) @ G[..., 3:])[..., 0]             # camera in shape frames (B, V, P, 3)
        B, V, P = C.shape[:3]
        per_part = torch.cat([G.flatten(-2), C], -1).permute(3, 0, 1, 2)      # (15, B, V, P)
        per_sample = (per_part.reshape(-1, P) @ self.pick).reshape(15, B, V, -1)   # per_part[..., part]
        Gs = per_sample[:12].unflatten(0, (3, 4))                            # (3, 4, B, V, N)
        n, pieces, valids = self.num_frusta, [], []
        if n:
            vec, valid = self._frustum(per_sample[12:, ..., :n])
            pieces.append(vec)
            valids.append(valid)
        if n < len(self.part):
            point, tangent, valid = _ellipsoid_local(*self.ellipsoid, per_sample[12:, ..., n:])
            pieces.append(torch.cat([point, tangent, torch.zeros_like(point[:1])]))   # the centre: axis z 0
            valids.append(valid)
        # point and tangent (x, y, z) in the shape frame and the axis point's z: (7, B, V, N)
        L = torch.cat(pieces, -1) if len(pieces) > 1 else pieces[0]
        cam = Gs[:, None, 0] * L[None, 0:4:3] + Gs[:, None, 1] * L[None, 1:5:3] + Gs[:, None, 2] * L[None, 2:6:3]
        points = cam[:, 0] + Gs[:, 3]                                        # (3, B, V, N)
        radial = cam[:, 0] - Gs[:, 2] * L[6]                                 # from the axis point (0, 0, z)
        valid = (torch.cat(valids, -1) if len(valids) > 1 else valids[0]) & (points[2] > 1e-2)  # in front
        return CameraSamples(points, cam[:, 1], radial, valid)

    def _frustum(self, C: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Contour generators and rims (module docstring). C: (3, B, V, n) camera centres in
        the samples' shape frames -> (point, tangent, radial) x (x, y, z): (3, 3, B, V, n);
        valid (B, V, n)."""
        (hb, ha, abh, abk, cap_z, cap_sign, gen_sign, rim_u, sa, sb, sh,
         tx_cos, tx_sin, ty_cos, ty_sin, tz) = self.frustum
        A, Bq = hb * C[0], ha * C[1]
        ratio = torch.addcmul(abh, abk, C[2]) / torch.sqrt(A * A + Bq * Bq).clamp(min=1e-12)
        alpha = torch.acos(ratio.clamp(-1.0, 1.0))
        # 0/1 masks as floats, blended by multiply-adds (the same arithmetic as the fused kernel)
        front = _positive((C[2] - cap_z) * cap_sign)                       # the cap faces the camera
        # generators at phi0 -+ alpha; rims: the back-facing arc of a front-facing cap, else the front-facing arc
        two_alpha = 2 * alpha
        arc = torch.addcmul(two_alpha, front, 2 * math.pi - 2 * two_alpha)
        sign = torch.addcmul(gen_sign, self.is_rim, 2 * front - 1)
        phi = torch.addcmul(torch.addcmul(torch.atan2(Bq, A), sign, alpha), rim_u, arc)
        gen_ok = _positive((1 - 1e-6) - ratio.abs())
        rim_ok = _positive(arc - 1e-6)
        valid = torch.addcmul(rim_ok, self.is_gen, gen_ok - rim_ok).bool()
        cos, sin = torch.cos(phi), torch.sin(phi)
        x, y = sa * cos, sb * sin
        z = torch.zeros_like(x)
        tx, ty = tx_cos * cos + tx_sin * sin, ty_cos * cos + ty_sin * sin
        return torch.stack([x, y, z + sh, tx, ty, z + tz, z + sh]), valid


@dataclass
class CameraSamples:
    """Contour samples in each camera's frame, coordinates first: points, tangent, radial
    (3, B, V, N) (radial: from the part's axis or centre to the sample); valid (B, V, N)."""
    points: torch.Tensor
    tangent: torch.Tensor
    radial: torch.Tensor
    valid: torch.Tensor


@dataclass
class ProjectedSamples:
    """Contour samples projected into their views, coordinates first: points (3, B, V, N)
    camera frame;  uv (2, B, V, N) pixels;  normals (2, B, V, N) unit outward image normals;
    valid (B, V, N);  dj d(uv)/d(points) (``PixelJacobian``; may be None unless asked for,
    ``SamplePlan.projected``);  jtn (3, B, V, N) ``dj``
    transposed applied to the normals (the camera-frame direction of a line residual's row)."""
    points: torch.Tensor
    uv: torch.Tensor
    normals: torch.Tensor
    valid: torch.Tensor
    dj: PixelJacobian | None
    jtn: torch.Tensor


def image_normals(dj: PixelJacobian, tangent: torch.Tensor, radial: torch.Tensor) -> torch.Tensor:
    """Unit outward image normals: perpendicular to the projected tangent, on the side of the
    projected radial direction. tangent, radial: (3, B, V, N) camera frame -> (2, B, V, N)."""
    t, r = dj.apply(tangent), dj.apply(radial)
    n = torch.stack([-t[1], t[0]]) / torch.sqrt(t[0] * t[0] + t[1] * t[1]).clamp(min=1e-12)
    flip = _positive(-(r * n).sum(0))                                    # 1 where n points to the axis
    return n * (1 - 2 * flip)


def occluding_contours(model: BodyModel, kin: Kinematics, cams: Cameras, tpl: ContourTemplate,
                       normals: bool = True) -> Contours:
    """Sample the occluding contours of the template's N samples for the B poses of ``kin``
    in the V views of ``cams`` -> Contours with (B, V, N, ...) tensors (see ``Contours``).
    Without ``normals`` only points, pixels and validity are computed (normals, jac: None)."""
    cs = SamplePlan.of(model, tpl).camera_frame(kin, cams)
    world = matvec(cams.R.transpose(-1, -2)[:, None], cs.points.movedim(0, -1) - cams.T[:, None])
    if not normals:
        return Contours(world, cams.project_camera_frame(cs.points, jacobian=False).movedim(0, -1), None, None,
                        cs.valid)
    uv, dj = cams.project_camera_frame(cs.points)
    nrm = image_normals(dj, cs.tangent, cs.radial)
    return Contours(world, uv.movedim(0, -1), nrm.movedim(0, -1), dj.matrix(cams.R[:, None]), cs.valid)


@dataclass(frozen=True)
class _OutlineTemplate:
    """The pose-independent part of ``outline_points`` for one model, parts and n: idx (P,)
    the parts; local (P, 2n, 3) the frusta's end ellipses in their shape frames; axes (P, 3)
    the ellipsoids' semi-axes (a, b, c), 0 for a frustum; cos, sin (2n,) of the ellipsoids'
    contour angles."""
    idx: torch.Tensor
    local: torch.Tensor
    axes: torch.Tensor
    cos: torch.Tensor
    sin: torch.Tensor


#: per model (a model's shape never changes after it is built), its outline templates
_OUTLINES: "weakref.WeakKeyDictionary[BodyModel, dict]" = weakref.WeakKeyDictionary()


def _outline_template(model: BodyModel, parts: list[int], n: int) -> _OutlineTemplate:
    """``_OutlineTemplate`` of ``parts``, built once per model: the pose-independent work of every
    rendering."""
    per_model = _OUTLINES.setdefault(model, {})
    key = (tuple(parts), n)
    if key not in per_model:
        dev, dt = model.part_params.device, model.part_params.dtype
        idx = torch.tensor(parts, device=dev, dtype=torch.long)
        phi = torch.arange(n, device=dev, dtype=dt) * (2 * math.pi / n)
        ends = torch.tensor([[0.0], [1.0]], device=dev, dtype=dt)
        h, a, b, m = (x[:, None, None] for x in model.part_params[idx].unbind(-1))   # (P, 1, 1)
        local = frustum_surface(h, a, b, m, ends, phi).reshape(len(parts), 2 * n, 3)   # both end ellipses
        angle = torch.arange(2 * n, device=dev, dtype=dt) * (math.pi / n)
        axes = torch.where(model.is_ellipsoid[idx][:, None], model.part_params[idx][:, [1, 2, 0]], 0)
        per_model[key] = _OutlineTemplate(idx, local, axes, torch.cos(angle), torch.sin(angle))
    return per_model[key]


def outline_points(model: BodyModel, kin: Kinematics, cams: Cameras, parts: list[int], n: int = 24) -> torch.Tensor:
    """Points whose convex hull is each part's projected outline (for rendering).

    Frusta: both end ellipses (n points each); ellipsoids: the contour (2n points).
    -> pixels (B, V, len(parts), 2n, 2)
    """
    dev, dt = kin.frames.device, kin.frames.dtype
    B, V, P = kin.frames.shape[0], len(cams), len(parts)
    template = _outline_template(model, parts, n)
    idx, local = template.idx, template.local
    if kernels.usable(kin.frames, cams.R, cams.T, cams.K, cams.dist, idx, local, template.axes, template.cos,
                      template.sin):
        # one loop on the CPU (torchtrack.kernels); what follows is the reference
        return kernels.outline_points(kin.frames, cams, idx, local, template.axes, template.cos, template.sin)
    F = kin.frames[:, idx]                                                 # (B, P, 4, 4)
    world = (F[:, :, None, :3, :3] @ local[None, :, :, :, None])[..., 0] + F[:, :, None, :3, 3]  # (B, P, 2n, 3)
    world = world[:, None].expand(B, V, P, 2 * n, 3)
    ell = [i for i, p in enumerate(parts) if bool(model.is_ellipsoid[p])]
    if ell:                                                                # their contour depends on the view
        t = idx[ell].repeat_interleave(2 * n)
        u = (torch.arange(2 * n, device=dev, dtype=dt) / (2 * n)).repeat(len(ell))
        C = _camera_in_shape_frames(kin, cams)[:, :, t].movedim(-1, 0)     # (3, B, V, E 2n)
        pts = _ellipsoid_local(*_ellipsoid_terms(model.part_params, t, u), C)[0].movedim(0, -1)
        Fe = kin.frames[:, None, t]                                        # (B, 1, E 2n, 4, 4)
        world = world.clone()
        world[:, :, ell] = (matvec(Fe[..., :3, :3], pts) + Fe[..., :3, 3]).unflatten(2, (len(ell), 2 * n))
    return cams.project(world.flatten(2, 3)).unflatten(2, (P, 2 * n))
