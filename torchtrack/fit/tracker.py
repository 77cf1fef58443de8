"""The per-frame fit of the paper (§4, Figure 2), batched over B pose hypotheses.

For each frame the previous pose is the prediction (the paper found no use for a velocity
model). At each pyramid level, coarse to fine, and for each iteration: forward kinematics ->
occluding contours in every view -> edge search along the normals -> ambiguity weights ->
one damped Gauss-Newton step on the active DOFs with joint-limit penalties.
"""
from __future__ import annotations

import copy
import functools
import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
import torch

from torchtrack import kernels
from torchtrack.body.kinematics import Kinematics, directional_jacobian, forward_kinematics
from torchtrack.body.model import (DEFAULT_MODEL, DOF_INDEX, DOF_NAMES, LEG_JOINTS, PART_INDEX, BodyModel, DofSet,
                                   default_dof_set)
from torchtrack.body.twists import adjoint_apply
from torchtrack.fit.contour import Contours, ContourTemplate, ProjectedSamples, SamplePlan
from torchtrack.fit.edges import ambiguity_weights, sample_chunks, search_edges
from torchtrack.fit.render import own_sizes, silhouette_error_at
from torchtrack.fit.shadows import FLOOR_REACH, floor_facing, shadowed
from torchtrack.fit.solver import pose_prior, with_prior
from torchtrack.fit.stages import solve_stages, stage_blocks, stage_rows
from torchtrack.geometry.camera import Cameras
from torchtrack.geometry.pyramid import mask_pyramid

_LEFT_LEG = [i for i, n in enumerate(DOF_NAMES) if n.startswith("l_") and n[2:].split("_")[0] in LEG_JOINTS]
_RIGHT_LEG = [DOF_INDEX["r_" + DOF_NAMES[i][2:]] for i in _LEFT_LEG]
_LEG_DOFS = set(_LEFT_LEG + _RIGHT_LEG)


@dataclass
class TrackerConfig:
    """Settings of one frame's fit (``PipelineConfig`` in ``torchtrack.pipeline`` holds the
    sequence loop's). The paper's defaults but for ``finest``: 2 scales a factor 2 apart, 3
    iterations each, an 8-pixel search window at every scale, ambiguity de-weighting on.

    scales, iterations: pyramid levels and Gauss-Newton iterations per level;  finest: resolution
    of the finest level relative to the images (1, 1/2, 1/4, ...). The paper tracked at 1/2 and
    1/4; the default is full size and 1/2, because at 1/4 a calf is 2-3 pixels wide and two views
    confuse the legs where they cross (README, Method); ``track``'s ``--finest auto`` lowers it
    for people much larger than that (``geometry.pyramid.finest_level``);  window: the edge search's half-length
    in pixels;  ambiguity: de-weight edgels that other parts could explain (the paper's ambiguity test);
    residual: "line" (one row per sample, along the normal) or "point" (the paper's two rows
    per sample, eq. 9);  dof: a DOF set of ``body.model.DofSet`` or "auto" (``default_dof_set``
    for the number of views; ``body`` where the sequence loop carries hypotheses through time:
    ``pipeline.PipelineConfig.asked``);  hypotheses: poses fitted in parallel each frame, the best E_S
    kept: 1 the previous pose (the paper), 2 also the constant-velocity prediction, 3 also the
    legs swapped, more add random perturbations (``Tracker.hypotheses``);  spacing: pixels
    between contour samples at every level;  damping, limit_stiffness: the Gauss-Newton step's
    damping and the joint limits' penalty (``fit.solver``);  shadows: drop the lower legs'
    samples that face the floor, where the feet's shadows are (``fit.shadows``); None: with three
    views or more, or when the DOF set fits the feet (with two views and no feet the calves'
    lower ends are what keeps the legs apart);  end_spacing: ``spacing`` at the finest level on
    the parts of a staged set's last stage (``body``: head, arms, hands, feet);  body_model:
    the body of ``body.model.MODELS`` (``paper``: the rigid torso; ``bending``: the DOF set
    frees the lumbar angles where it frees the trunk, ``DofSet.named``).
    """
    scales: int = 2
    iterations: int = 3
    finest: float = 1.0
    window: int = 8
    ambiguity: bool = True
    residual: str = "line"
    dof: str = "auto"
    hypotheses: int = 1
    spacing: float = 2.0
    damping: float = 1e-2
    limit_stiffness: float = 10.0
    shadows: bool | None = None
    end_spacing: float = 2.0
    body_model: str = DEFAULT_MODEL

    def resolved(self, views: int) -> "TrackerConfig":
        """This config with ``dof`` "auto" replaced by the default set for ``views`` views, and
        ``shadows`` None by whether there are three views or more or the set fits the feet
        (whose other sides then place them; ``torchtrack.fit.shadows``)."""
        dof = default_dof_set(views) if self.dof == "auto" else self.dof
        feet = PART_INDEX["l_foot"] in DofSet.named(dof).part_indices
        return replace(self, dof=dof, shadows=(views >= 3 or feet) if self.shadows is None else self.shadows)

    def template(self, model: BodyModel, parts: list[int], pixels_per_metre: float, factor: float) -> ContourTemplate:
        """The contour samples of the pyramid level ``factor``: ``spacing`` pixels apart at the
        full-resolution image scale ``pixels_per_metre`` times ``factor`` (on the CPU, float64);
        at the finest level ``end_spacing`` on the parts of a staged set's last stage (an
        unresolved "auto": none)."""
        stages = () if self.dof == "auto" else DofSet.named(self.dof).stages
        at_finest = bool(stages) and factor == self.finest
        wide = {p: self.end_spacing for p in stages[-1].part_indices} if at_finest else None
        return ContourTemplate.build(model, parts, pixels_per_metre * factor, self.spacing, part_spacing=wide)

    def levels(self) -> list[float]:
        """Pyramid factors, coarse to fine (``finest`` must be 1, 1/2, 1/4, ...)."""
        if self.finest <= 0 or not math.log2(self.finest).is_integer() or self.finest > 1:
            raise ValueError(f"finest must be 1, 1/2, 1/4, ... (the pyramid halves), got {self.finest}")
        return [self.finest * 0.5 ** i for i in reversed(range(self.scales))]


def _boxes(masks: torch.Tensor) -> np.ndarray:
    """Bounding boxes of the nonzero pixels: masks (M, H, W) -> (M, 4) int64 as (x, y, w, h),
    (0, 0, 0, 0) for an empty mask (cv2.boundingRect on the CPU, ``_reduced_boxes`` elsewhere)."""
    fg = masks if masks.dtype == torch.uint8 else (masks != 0).to(torch.uint8)
    if fg.device.type == "cpu":
        return np.array([cv2.boundingRect(np.ascontiguousarray(m)) for m in fg.numpy()], np.int64).reshape(-1, 4)
    return _reduced_boxes(fg)


def _reduced_boxes(fg: torch.Tensor) -> np.ndarray:
    """``_boxes`` by tensor reductions, on any device: fg (M, H, W) uint8 -> (M, 4) int64."""
    out = []
    for along in (fg.amax(1), fg.amax(2)):                              # columns (M, W), rows (M, H)
        first = along.argmax(1)
        size = torch.where(along.amax(1) > 0, along.shape[1] - along.flip(1).argmax(1) - first, 0)
        out.append(torch.stack([torch.where(size > 0, first, 0), size], 1))
    (x, w), (y, h) = (o.unbind(1) for o in out)
    return torch.stack([x, y, w, h], 1).cpu().numpy().astype(np.int64)


def cropped_pyramid(masks: torch.Tensor, factors: list[float], sizes: np.ndarray | None = None
                    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``mask_pyramid`` of the part of each mask that holds its silhouette: the same pixels
    where any foreground is (outside its box a mask is 0, which is also what the edge search's
    zero padding reads), without converting and halving whole images.

    Each mask's box of nonzero pixels is widened to a common size and its origin aligned to
    the coarsest level's pixels, so halving a crop gives exactly the full pyramid's pixels;
    pixels past a level's image (the full pyramid drops odd last rows and columns) are zeroed,
    the image being each mask's own where ``sizes`` says it is smaller than the masks (a view
    padded onto a larger canvas, ``Sequence.masks``): its level holds what it would alone.

    masks: (M, H, W);  sizes: (M, 2) int (h, w) or None  ->  per factor: crops (M, h, w) float32
    and their origins (M, 2) as (x, y) pixels of that level (``crops[m, 0, 0]`` is level pixel
    ``origins[m]``)"""
    M, H, W = masks.shape
    a = round(1 / min(factors))                                          # origins on the coarsest grid
    boxes = _boxes(masks)
    origin = boxes[:, :2] // a * a                                       # (M, 2) x, y
    size = np.maximum(-(-(boxes[:, :2] + boxes[:, 2:] - origin).max(0) // a) * a, a)   # common (w, h)
    own = np.array([[W, H]] * M) if sizes is None else np.asarray(sizes, np.int64).reshape(M, 2)[:, ::-1]
    smaller = (own < [W, H]).any(1)                                      # (M,) on a padded canvas
    if masks.dtype == torch.uint8 and kernels.usable(masks):                    # one loop (torchtrack.kernels)
        levels = kernels.crop_pyramid(masks, torch.from_numpy(origin), (int(size[0]), int(size[1])),
                                    round(math.log2(a)) + 1)
        out = [(levels[round(math.log2(1 / f))].view(M, int(size[1] * f), int(size[0] * f)),
                torch.from_numpy((origin * f).round().astype(np.int64))) for f in factors]
        if smaller.any():
            for f, (level, o) in zip(factors, out):
                _zero_past(level, o.numpy(), own >> round(math.log2(1 / f)), np.flatnonzero(smaller))
        return out
    crops = torch.zeros(M, int(size[1]), int(size[0]), dtype=masks.dtype, device=masks.device)
    for m, (x, y) in enumerate(origin.tolist()):
        part = masks[m, y:y + int(size[1]), x:x + int(size[0])]
        crops[m, :part.shape[0], :part.shape[1]] = part
    out = []
    for f, level in zip(factors, mask_pyramid(crops, factors)):
        o = (origin * f).round().astype(np.int64)
        full = own >> round(math.log2(1 / f))                            # the full pyramid's size (floor halvings)
        _zero_past(level, o, full, np.flatnonzero((o + np.array(level.shape[:0:-1]) > full).any(1)))
        out.append((level, torch.from_numpy(o).to(masks.device)))
    return out


def _zero_past(level: torch.Tensor, origin: np.ndarray, full: np.ndarray, which) -> None:
    """Zero the pixels of crops ``level`` (M, h, w) at or past ``full`` (M, 2) (x, y), the
    level's image size of each mask, for the masks ``which``; origin: (M, 2) (x, y)."""
    for m in which:
        x, y = (full[m] - origin[m]).clip(min=0).tolist()
        level[m, y:] = 0
        level[m, :, x:] = 0


@dataclass
class _Level:
    """One pyramid level: its cameras and contour samples, and what each step reuses.

    both: the samples and the predicted-edge polylines in one template (one contour call per
    step);  inner: where the samples sit in it;  chunks: (C, L) sample runs for the
    ambiguity culling (``edges.sample_chunks``);  plan: ``both`` (with ambiguity, else
    ``samples``) bound to the model (``contour.SamplePlan``);  stage_rows: the rows of each
    stage (``stages.stage_rows``);  shadowed: (N,) bool the samples whose floor-facing
    edgels are dropped (``shadows.shadowed``)"""
    factor: float
    cams: Cameras
    samples: ContourTemplate
    both: ContourTemplate
    inner: slice
    chunks: torch.Tensor
    plan: SamplePlan
    stage_rows: list
    shadowed: torch.Tensor


@dataclass
class FitInfo:
    """What one ``Tracker.fit`` call did: per-level mean used edgels per view and hypothesis."""
    edgels: list = field(default_factory=list)


@dataclass
class Edgels:
    """One Gauss-Newton iteration's samples and the edges found for them (``Tracker.edgels``).

    kin: the hypotheses' kinematics;  samples: the level's whole template projected
    (``contour.ProjectedSamples``, (., B, V, N));  inner: which of them are the residual's Ni;
    contours: those Ni as ``Contours`` (pixels, normals, validity; (B, V, Ni, ...));  disp,
    weight: (B, V, Ni) displacement to the found edge (pixels, positive outwards) and its
    weight;  used: (B, V) edgels kept per view
    """
    kin: Kinematics
    samples: ProjectedSamples
    inner: slice
    contours: Contours
    disp: torch.Tensor
    weight: torch.Tensor
    used: torch.Tensor


@dataclass
class Linearization:
    """The weighted residual rows of B hypotheses at one level: M rows per hypothesis.

    rows: (B, M, D) d(displacement)/d(active DOFs);  target: (B, M) pixels to the found edge
    (positive outwards);  weight: (B, M);  contours: the samples' pixels, normals and validity
    (``Contours``, (B, V, N, ...); points and jac are not formed: None);  used: (B, V) edgels
    with weight per view
    """
    rows: torch.Tensor
    target: torch.Tensor
    weight: torch.Tensor
    contours: Contours
    used: torch.Tensor


class Tracker:
    """Fits B pose hypotheses to one frame's silhouettes in V views.

    model: the sized body;  cams: the tracking views at full image resolution
    """

    def __init__(self, model: BodyModel, cams: Cameras, config: TrackerConfig, reference: torch.Tensor):
        """reference: (3,) a world point near the subject; sets the sample spacing in pixels."""
        self.model, self.config = model, config.resolved(len(cams))
        self.cams = cams.to(dtype=model.dtype, device=model.device)
        self.dofset = DofSet.named(self.config.dof, self.config.body_model)
        self.dofs = torch.tensor(self.dofset.indices, device=model.device)
        self.parts = self.dofset.part_indices
        self.limits = self.model.lower[self.dofs], self.model.upper[self.dofs]   # (D,) each
        self.prior = pose_prior(self.dofset.dofs, model.dtype, model.device)     # (D,) or None
        legs = [i in _LEG_DOFS for i in self.dofset.indices]
        self.legs = (torch.tensor(legs, dtype=model.dtype, device=model.device)    # (D,) 1 on the legs' DOFs,
                     if any(legs) else None)                                      # None without any
        # the random hypotheses' spread per active DOF (``hypotheses``): 3 cm, 0.15 rad
        self.perturbation = torch.tensor([0.03 if d in ("tx", "ty", "tz") else 0.15 for d in self.dofset.dofs],
                                         dtype=model.dtype, device=model.device)   # (D,)
        self.blocks = stage_blocks(self.dofset, model.device)   # the stages (torchtrack.fit.stages); unstaged: one
        self.pixels_per_metre = self.cams.pixels_per_metre(reference)
        # the predicted edges of every part, for the ambiguity test (the same at every level)
        self.edges = ContourTemplate.polylines(model, self.parts).to(model.device, model.dtype)
        self.edge_part = self.edges.surface[self.edges.segments[:, 0]]   # the trunk one part (contour)
        self.moves = model.ancestors[:, self.dofs]              # which active DOFs move each part (P, D)
        self._stages_from_blocks()
        # the rigid motions world -> camera, to move the DOF twists into each camera's frame
        bottom = torch.eye(4, dtype=model.dtype, device=model.device)[3:].expand(len(cams), 1, 4)
        self.extrinsics = torch.cat([torch.cat([self.cams.R, self.cams.T[..., None]], -1), bottom], 1)   # (V, 4, 4)
        self.levels = [self._level(f, self.parts) for f in self.config.levels()]

    def _level(self, factor: float, parts: list[int]) -> _Level:
        """The pyramid level ``factor`` with contour samples on ``parts`` (the ambiguity test's
        predicted edges are always every tracked part's)."""
        model, cfg = self.model, self.config
        samples = cfg.template(model, parts, self.pixels_per_metre, factor).to(model.device, model.dtype)
        both, inner = ContourTemplate.joined(samples, self.edges)
        plan = SamplePlan.of(model, both if cfg.ambiguity else samples)
        rows = stage_rows(self.blocks, samples.part, len(self.cams) * (2 if cfg.residual == "point" else 1))
        return _Level(factor, self.cams.scaled(factor), samples, both, inner, sample_chunks(samples.part), plan,
                      rows, shadowed(samples.part))

    def _stages_from_blocks(self) -> None:
        """Each stage's columns (a list of (D_s,)) and parts (P, St) bool, from ``blocks``."""
        self.stage_columns = [cols for cols, _ in self.blocks]
        self.members = torch.stack([in_stage for _, in_stage in self.blocks], 1)

    def restrict_stages(self, keep: list[int]) -> None:
        """Solve only the stages ``keep`` (indices into ``blocks``) from now on, in that order:
        what one stage does alone (the others' DOFs stay where they are)."""
        self.blocks = [self.blocks[i] for i in keep]
        for level in self.levels:
            level.stage_rows = [level.stage_rows[i] for i in keep]
        self._stages_from_blocks()
        self.__dict__.pop("last_stage", None)

    @functools.cached_property
    def last_stage(self) -> "Tracker":
        """A tracker that solves only this one's last stage (``body``: the head, arms and feet
        given the trunk and legs) at this one's coarsest level, from that stage's parts'
        samples only (its solve reads no others' rows), sharing everything else. Built once."""
        last = copy.copy(self)
        last.blocks = self.blocks[-1:]
        last._stages_from_blocks()
        parts = [p for p in self.parts if bool(last.members[p, 0])]
        last.levels = [last._level(self.levels[0].factor, parts)]
        return last

    def crops(self, masks: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The masks' crops at this tracker's levels (``cropped_pyramid``), coarsest first: what
        ``fit`` searches. masks: (V, H, W) or (S, V, H, W) -> per level (S V, h, w), (S V, 2)"""
        flat = masks.to(self.model.device).flatten(0, -3)
        sizes = own_sizes(self.cams, masks.shape[-2:])                  # each view's image on the canvas
        return cropped_pyramid(flat, [lv.factor for lv in self.levels], np.tile(sizes, (len(flat) // len(sizes), 1)))

    def fit(self, pose: torch.Tensor, masks: torch.Tensor,
            crops: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
            motion: float = 0.0) -> tuple[torch.Tensor, FitInfo]:
        """Coarse-to-fine fit. pose: (B, 36) prediction;  masks: (V, H, W) full-size silhouettes,
        or (S, V, H, W) for S sequences of this rig and body fitted in lockstep (B = S * K,
        sequence-major);  crops: ``crops(masks)`` when the caller has them (a tracker whose
        levels are the first of another's, ``last_stage``, takes that one's first);  motion:
        the weight of the legs' pull towards ``pose`` (``solver.with_prior`` on the hip, knee
        and ankle DOFs) at every level but the finest, which refines freely: each start keeps
        its own reading of the legs where the coarse images cannot tell the readings apart
        (0: no pull, the paper's fit)  ->  fitted pose (B, 36) and FitInfo."""
        lead = masks.shape[:-2]
        pyramid = self.crops(masks) if crops is None else crops
        info = FitInfo()
        held = (motion * self.legs, pose[:, self.dofs].clone()) if motion and self.legs is not None else None
        pose = pose.clone()
        for n, (level, (m, origin)) in enumerate(zip(self.levels, pyramid)):
            pull = held if n < len(self.levels) - 1 else None
            m = m.reshape(*lead, *m.shape[-2:]).to(self.model.dtype)
            S = origin.shape[0] // len(self.cams)                          # per hypothesis: (B, V, 1, 2)
            origin = origin.to(self.model.dtype).reshape(S, 1, len(self.cams), 1, 2).expand(
                S, pose.shape[0] // S, -1, -1, -1).flatten(0, 1)
            for _ in range(self.config.iterations):
                pose, used = self.step(pose, m, level, origin, pull)
            info.edgels.append(used)
        return pose, info

    def edgels(self, pose: torch.Tensor, masks: torch.Tensor, level: _Level,
               origin: torch.Tensor | None = None) -> Edgels:
        """The samples and their found edges for one Gauss-Newton iteration at one level.
        pose: (B, 36);  masks: (V, h, w) or (S, V, h, w), the level's images or crops of them
        (``cropped_pyramid``) whose pixel [0, 0] is level pixel ``origin`` (B or 1, V, 1, 2) (x, y)."""
        cfg = self.config
        kin = forward_kinematics(self.model, pose)
        # contours in each camera's frame, coordinates first (3, B, V, N); the samples are ``inner``
        cs = level.plan.projected(kin, level.cams, jacobian=cfg.residual == "point")
        inner = level.inner if cfg.ambiguity else slice(None)
        aos = lambda x: x[..., inner].movedim(0, -1)                      # -> (B, V, N, k)
        c = Contours(None, aos(cs.uv), aos(cs.normals), None, cs.valid[..., inner])
        parts = level.samples.surface                                    # for the ambiguity test
        shadows = (level.cams.R, level.cams.T, level.shadowed, FLOOR_REACH) if cfg.shadows else None
        ambiguity = ((level.both.segments, self.edge_part, parts, level.chunks, float(cfg.window))
                     if cfg.ambiguity else None)
        if kernels.usable(cs.points, cs.jtn, cs.uv, cs.normals, cs.valid, masks, origin,
                          *(shadows[:3] if shadows else ()), *(ambiguity[:4] if ambiguity else ())):
            # one loop on the CPU (torchtrack.kernels); what follows is the reference
            disp, w, used = kernels.edgels(cs.points, cs.jtn, cs.uv, cs.normals, cs.valid, inner, masks, origin,
                                         cfg.window, shadows, ambiguity)
            return Edgels(kin, cs, inner, c, disp, w, used)
        at = c.uv if origin is None else c.uv - origin
        disp, found = search_edges(masks, at, c.normals, cfg.window)
        keep = found & c.valid
        if cfg.shadows:
            # the feet's shadows (torchtrack.fit.shadows); world +z in each camera's frame is R's 3rd column
            up = level.cams.R[:, :, 2].T[:, None, :, None]                           # (3, 1, V, 1)
            height = ((cs.points - level.cams.T.T[:, None, :, None]) * up).sum(0)     # world z (B, V, N)
            down = -(cs.jtn * up).sum(0)                                             # n^T d(uv)/d(-z)
            keep = keep & ~floor_facing(height[..., inner], down[..., inner], level.shadowed)
        w = keep.view(torch.uint8).to(pose.dtype)                     # via uint8: faster than bool -> float
        if cfg.ambiguity:
            s0, s1 = level.both.segments.unbind(1)
            ends = cs.uv.movedim(0, -1)
            edgels = c.uv + disp[..., None] * c.normals
            w = w * ambiguity_weights(edgels, disp, parts, ends[:, :, s0], ends[:, :, s1], self.edge_part,
                                      cs.valid[:, :, s0] & cs.valid[:, :, s1], reach=float(cfg.window),
                                      chunks=level.chunks)
        return Edgels(kin, cs, inner, c, disp, w, w.bool().sum(-1))

    def linearize(self, pose: torch.Tensor, masks: torch.Tensor, level: _Level,
                  origin: torch.Tensor | None = None) -> Linearization:
        """The residual rows of one Gauss-Newton iteration at one level (paper eq. 9-11); the
        arguments as ``edgels`` -> Linearization (rows over the active DOFs)."""
        return self._rows(self.edgels(pose, masks, level, origin), level)

    def _rows(self, e: Edgels, level: _Level) -> Linearization:
        cfg, model, cs, B = self.config, self.model, e.samples, e.disp.shape[0]
        # rows in each camera's frame: a . (w x x + v) is the same in any frame once the twists are moved there
        twists = adjoint_apply(self.extrinsics[None, :, None], e.kin.twists[:, None])   # (B, V, 36, 6)
        cam_kin = Kinematics(None, None, None, twists.flatten(0, 1))
        flat = lambda x: x[..., e.inner].permute(1, 2, 3, 0).flatten(0, 1)     # (3, B, V, N) -> (B V, N, 3)
        points = flat(cs.points)
        row = lambda dirs: directional_jacobian(cam_kin, model, points, flat(dirs), level.samples.part,
                                                self.dofs).reshape(B, -1, len(self.dofs))
        if cfg.residual == "line":
            rows = row(cs.jtn)                                                  # n^T d(uv)/d(x_cam)
            target, weight = e.disp.flatten(1), e.weight.flatten(1)
        elif cfg.residual == "point":
            axes = torch.eye(2, dtype=e.disp.dtype, device=e.disp.device).reshape(2, 2, *[1] * (cs.uv.dim() - 1))
            rows = torch.cat([row(cs.dj.apply_transposed(axes[i].expand_as(cs.uv))) for i in range(2)], 1)
            target = torch.cat([(e.disp * e.contours.normals[..., i]).flatten(1) for i in range(2)], 1)
            weight = e.weight.flatten(1).repeat(1, 2)
        else:
            raise ValueError(f"unknown residual {cfg.residual!r} (expected 'line' or 'point')")
        return Linearization(rows, target, weight, e.contours, e.used)

    def normal_systems(self, pose: torch.Tensor, masks: torch.Tensor, level: _Level,
                       origin: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The normal equations of one Gauss-Newton iteration at one level, per stage (one for
        an unstaged set): ``F_s = sum_i w_i [r_i; t_i] [r_i; t_i]^T`` over the rows of the
        stage's parts (``stages.stage_rows``), so ``H = F_s[:D, :D]`` and ``g = F_s[:D, D]``.
        The arguments as ``edgels`` -> F (B, St, D + 1, D + 1) and the edgels used per hypothesis
        and view (B, V). For the line residual on the CPU one fused loop (``torchtrack.kernels``)
        sums them without forming the rows; the reference is ``linearize``'s rows multiplied."""
        e = self.edgels(pose, masks, level, origin)
        cs = e.samples
        if self.config.residual == "line" and kernels.usable(cs.points, cs.jtn, e.disp, e.weight, e.kin.twists,
                                                             self.cams.R, self.cams.T, self.dofs, self.moves,
                                                             level.samples.part, self.members):
            return kernels.normal_systems(cs.points, cs.jtn, e.inner, e.disp, e.weight, e.kin.twists, self.cams.R,
                                        self.cams.T, self.dofs, self.moves, level.samples.part, self.members), e.used
        lin = self._rows(e, level)
        # rows and targets scaled by sqrt(w) once (weights are >= 0), then each stage's rows gathered:
        # its product runs over its own rows, not over all of them
        root = lin.weight.sqrt()
        B, M, D = lin.rows.shape
        rows = torch.empty(B, M, D + 1, dtype=lin.rows.dtype, device=lin.rows.device)      # (B, M, D + 1)
        torch.mul(lin.rows, root[..., None], out=rows[..., :D])                            # no cat: written in place
        torch.mul(lin.target, root, out=rows[..., D])
        per_stage = [rows.index_select(1, index) for index in level.stage_rows]             # (B, M_s, D + 1)
        return torch.stack([Rs.transpose(1, 2) @ Rs for Rs in per_stage], 1), e.used

    def step(self, pose: torch.Tensor, masks: torch.Tensor, level: _Level,
             origin: torch.Tensor | None = None,
             pull: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """One Gauss-Newton iteration at one level, stage by stage (``torchtrack.fit.stages``; an
        unstaged set is one stage). pose: (B, 36);  masks: (V, h, w) or (S, V, h, w) (crops at
        ``origin``: see ``edgels``);  pull: the weights (D,) and targets (B, D) of a pull on the
        active DOFs (``fit``'s ``motion``), or None -> new pose (B, 36) and the number of edgels
        used per hypothesis and view (B, V)."""
        F, used = self.normal_systems(pose, masks, level, origin)
        theta = pose[:, self.dofs]
        if pull is not None:
            F = with_prior(F, theta, *pull)
        delta = solve_stages(F, theta, *self.limits, self.stage_columns, self.config.limit_stiffness,
                             self.config.damping, self.prior)
        pose = pose.clone()
        pose[:, self.dofs] = theta + delta
        return pose, used

    def hypotheses(self, pose: torch.Tensor, generator: torch.Generator | None,
                   previous: torch.Tensor | None = None, kinds: tuple = ("velocity", "swap", "random"),
                   count: int | None = None) -> torch.Tensor:
        """Starting poses around a prediction: ``pose`` itself, then, in the order of ``kinds``,
        the constant-velocity prediction ``pose + (pose - previous)`` of the active DOFs (when
        ``previous`` is given), the legs swapped (every hip, knee and ankle DOF exchanged
        between the sides) and random perturbations of the active angles (0.15 rad) and
        translation (3 cm) filling the rest. ``count`` defaults to ``config.hypotheses``; with
        "random" in ``kinds`` exactly ``count`` poses come out (at least one), else one of each kind.

        pose, previous: (1, 36) -> (K, 36)"""
        K = self.config.hypotheses if count is None else count
        fill = "random" in kinds                                         # exactly K: none built beyond
        hyps = [pose]
        for kind in kinds:
            if fill and len(hyps) >= K:
                break
            if kind == "velocity" and previous is not None:
                p = pose.clone()
                p[:, self.dofs] += pose[:, self.dofs] - previous[:, self.dofs]
                hyps.append(self.model.clamp_to_limits(p))
            elif kind == "swap":
                swapped = pose.clone()
                swapped[:, _LEFT_LEG], swapped[:, _RIGHT_LEG] = pose[:, _RIGHT_LEG], pose[:, _LEFT_LEG]
                hyps.append(swapped)
            elif kind == "random":
                rest = K - len(hyps)
                noise = torch.randn(rest, len(self.dofs), generator=generator, dtype=pose.dtype).to(pose.device)
                p = pose.expand(rest, -1).clone()
                p[:, self.dofs] += noise * self.perturbation.to(pose)
                hyps.append(self.model.clamp_to_limits(p))
        return torch.cat(hyps)

    def score(self, pose: torch.Tensor, masks: torch.Tensor, few: int | None = None) -> torch.Tensor:
        """E_S at the finest tracking level, averaged over views.

        pose: (B, 36);  masks: (V, H, W) or (S, V, H, W) full-size silhouettes (B = S * K)
        ->  (B,). With ``few``, each sequence's K hypotheses are ranked by E_S at the coarsest
        level first and only its ``few`` best are rendered at the finest; the others score inf."""
        S = masks.shape[0] if masks.dim() == 4 else 1
        B = pose.shape[0]
        masks = masks.to(self.model.device)
        at = lambda p, level: silhouette_error_at(self.model, p, self.cams, self.parts, masks, level.factor).mean(-1)
        if few is None or few >= B // S or len(self.levels) == 1:
            return at(pose, self.levels[-1])
        coarse = at(pose, self.levels[0]).reshape(S, B // S)
        top = (coarse.topk(few, dim=1, largest=False).indices + torch.arange(S, device=pose.device)[:, None] * (B // S))
        out = torch.full((B,), torch.inf, dtype=coarse.dtype, device=coarse.device)
        out[top.flatten()] = at(pose[top.flatten()], self.levels[-1])
        return out

    def best(self, pose: torch.Tensor, masks: torch.Tensor, few: int | None = None) -> torch.Tensor:
        """Index into ``pose`` (B, 36) of each sequence's lowest-E_S hypothesis: (S,) (see
        ``score``). By default all are compared at the finest level: since E_S is drawn box by
        box that is as fast as the coarse ranking (``few``), which chose slightly worse (bench)."""
        S = masks.shape[0] if masks.dim() == 4 else 1
        K = pose.shape[0] // S
        es = self.score(pose, masks, few).reshape(S, K)
        return es.argmin(1) + torch.arange(S, device=es.device) * K
