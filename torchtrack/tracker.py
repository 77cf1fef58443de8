"""The per-frame fit of the paper (§4, Figure 2), batched over B pose hypotheses.

For each frame the previous pose is the prediction (the paper found no use for a velocity
model). At each pyramid level, coarse to fine, and for each iteration: forward kinematics ->
occluding contours in every view -> edge search along the normals -> ambiguity weights ->
one damped Gauss-Newton step on the active DOFs with joint-limit penalties.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from .body.kinematics import directional_jacobian, forward_kinematics
from .body.model import DEFAULT_DOF_SET, DOF_INDEX, DOF_NAMES, LEG_JOINTS, BodyModel, DofSet
from .camera import Cameras
from .contour import ContourTemplate, occluding_contours
from .edges import ambiguity_weights, search_edges
from .pyramid import mask_pyramid
from .render import render_silhouettes, silhouette_error
from .solver import compute_delta, limit_penalty, normal_equations


@dataclass
class TrackerConfig:
    """Settings of the fit; defaults are the paper's (2 scales a factor 2 apart, 3 iterations
    each, an 8-pixel search window at every scale, ambiguity de-weighting on).

    finest: resolution of the finest level relative to the images. The paper tracked MoBo's
    640x486 masks at half size, i.e. at 1/2 and 1/4; here the default is the full size and
    1/2, because at 1/4 a calf is 2-3 pixels wide and with two views the legs were confused
    where they cross (dev_walk1: 15 swapped frames against none). ``spacing``: pixels between
    contour samples at each level (2 at full size costs what 1 at half size does);
    residual: "line" (one row per sample, along the normal) or "point" (the paper's two rows
    per sample, eq. 9);  hypotheses: poses fitted in parallel each frame, the best E_S kept.
    """
    scales: int = 2
    iterations: int = 3
    finest: float = 1.0
    window: int = 8
    ambiguity: bool = True
    residual: str = "line"
    dof: str = DEFAULT_DOF_SET
    hypotheses: int = 1
    spacing: float = 2.0
    damping: float = 1e-2
    limit_stiffness: float = 10.0
    seed: int = 0

    def template(self, model: BodyModel, parts: list[int], pixels_per_metre: float, factor: float) -> ContourTemplate:
        """The contour samples of the pyramid level ``factor``: ``spacing`` pixels apart at the
        full-resolution image scale ``pixels_per_metre`` times ``factor`` (on the CPU, float64)."""
        return ContourTemplate.build(model, parts, pixels_per_metre * factor, self.spacing)

    def levels(self) -> list[float]:
        """Pyramid factors, coarse to fine (``finest`` must be 1, 1/2, 1/4, ...)."""
        if self.finest <= 0 or not math.log2(self.finest).is_integer() or self.finest > 1:
            raise ValueError(f"finest must be 1, 1/2, 1/4, ... (the pyramid halves), got {self.finest}")
        return [self.finest * 0.5 ** i for i in reversed(range(self.scales))]


@dataclass
class _Level:
    """One pyramid level: its cameras and contour samples."""
    factor: float
    cams: Cameras
    samples: ContourTemplate


@dataclass
class FitInfo:
    """What one ``Tracker.fit`` call did: per-level mean used edgels per view and hypothesis."""
    edgels: list = field(default_factory=list)


class Tracker:
    """Fits B pose hypotheses to one frame's silhouettes in V views.

    model: the sized body;  cams: the tracking views at full image resolution
    """

    def __init__(self, model: BodyModel, cams: Cameras, config: TrackerConfig, reference: torch.Tensor):
        """reference: (3,) a world point near the subject; sets the sample spacing in pixels."""
        self.model, self.config = model, config
        self.cams = cams.to(dtype=model.dtype, device=model.device)
        self.dofset = DofSet.named(config.dof)
        self.dofs = torch.tensor(self.dofset.indices, device=model.device)
        self.parts = self.dofset.part_indices
        self.pixels_per_metre = self.cams.pixels_per_metre(reference)
        self.levels = []
        for f in config.levels():
            samples = config.template(model, self.parts, self.pixels_per_metre, f).to(model.device, model.dtype)
            self.levels.append(_Level(f, self.cams.scaled(f), samples))
        # the predicted edges of every part, for the ambiguity test (the same at every level)
        self.edges = ContourTemplate.polylines(model, self.parts).to(model.device, model.dtype)
        self.edge_segments = self.edges.segments
        self.edge_part = self.edges.part[self.edge_segments[:, 0]]

    def fit(self, pose: torch.Tensor, masks: torch.Tensor) -> tuple[torch.Tensor, FitInfo]:
        """Coarse-to-fine fit. pose: (B, 29) prediction;  masks: (V, H, W) full-size silhouettes
        -> fitted pose (B, 29) and FitInfo."""
        pyramid = mask_pyramid(masks.to(self.model.device), [lv.factor for lv in self.levels])
        info = FitInfo()
        pose = pose.clone()
        for level, m in zip(self.levels, pyramid):
            m = m.to(self.model.dtype)
            for _ in range(self.config.iterations):
                pose, used = self.step(pose, m, level)
            info.edgels.append(used)
        return pose, info

    def step(self, pose: torch.Tensor, masks: torch.Tensor, level: _Level) -> tuple[torch.Tensor, torch.Tensor]:
        """One Gauss-Newton iteration at one level. pose: (B, 29);  masks: (V, h, w)
        -> new pose (B, 29) and the number of edgels used per hypothesis and view (B, V)."""
        cfg, model = self.config, self.model
        kin = forward_kinematics(model, pose)
        c = occluding_contours(model, kin, level.cams, level.samples)
        disp, found = search_edges(masks, c.uv, c.normals, cfg.window)
        w = (found & c.valid).to(pose.dtype)
        parts = level.samples.part
        if cfg.ambiguity:
            e = occluding_contours(model, kin, level.cams, self.edges, normals=False)
            s0, s1 = self.edge_segments[:, 0], self.edge_segments[:, 1]
            edgels = c.uv + disp[..., None] * c.normals
            w = w * ambiguity_weights(edgels, disp, parts, e.uv[:, :, s0], e.uv[:, :, s1], self.edge_part,
                                      e.valid[:, :, s0] & e.valid[:, :, s1], reach=float(cfg.window))
        V = disp.shape[1]
        all_parts = parts.repeat(V)
        points = c.points.flatten(1, 2)
        if cfg.residual == "line":
            dirs = (c.normals[..., None, :] @ c.jac)[..., 0, :]                      # n^T dproj/dX
            rows = directional_jacobian(kin, model, points, dirs.flatten(1, 2), all_parts, self.dofs)
            target, weight = disp.flatten(1), w.flatten(1)
        elif cfg.residual == "point":
            rows = torch.cat([directional_jacobian(kin, model, points, c.jac[..., i, :].flatten(1, 2), all_parts,
                                                   self.dofs) for i in range(2)], 1)
            target = torch.cat([(disp * c.normals[..., i]).flatten(1) for i in range(2)], 1)
            weight = w.flatten(1).repeat(1, 2)
        else:
            raise ValueError(f"unknown residual {cfg.residual!r} (expected 'line' or 'point')")
        H, g = normal_equations(rows, target, weight)
        theta = pose[:, self.dofs]
        mu, gp = limit_penalty(theta, model.lower[self.dofs], model.upper[self.dofs], H, cfg.limit_stiffness)
        delta = compute_delta(H + torch.diag_embed(mu), g + gp, cfg.damping)
        pose = pose.clone()
        pose[:, self.dofs] = theta + delta
        return pose, (w > 0).sum(-1)

    def hypotheses(self, pose: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """K starting poses around a prediction: itself, the legs swapped (every hip, knee and
        ankle DOF exchanged between the sides), then random
        perturbations of the active angles (0.15 rad) and translation (3 cm).

        pose: (1, 29) -> (K, 29)"""
        K = self.config.hypotheses
        if K <= 1:
            return pose
        hyps = [pose]
        swapped = pose.clone()
        left = [i for i, n in enumerate(DOF_NAMES) if n.startswith("l_") and n[2:].split("_")[0] in LEG_JOINTS]
        right = [DOF_INDEX["r_" + DOF_NAMES[i][2:]] for i in left]
        swapped[:, left], swapped[:, right] = pose[:, right], pose[:, left]
        hyps.append(swapped)
        rest = K - 2
        if rest > 0:
            noise = torch.randn(rest, len(self.dofs), generator=generator, dtype=pose.dtype).to(pose.device)
            is_translation = torch.tensor([d in ("tx", "ty", "tz") for d in self.dofset.dofs])
            scale = torch.where(is_translation, 0.03, 0.15).to(pose)
            p = pose.expand(rest, -1).clone()
            p[:, self.dofs] += noise * scale
            hyps.append(self.model.clamp_to_limits(p))
        return torch.cat(hyps)[:K]

    def score(self, pose: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
        """E_S at the finest tracking level, averaged over views.
        pose: (B, 29);  masks: (V, H, W) full-size silhouettes  ->  (B,)"""
        level = self.levels[-1]
        m = mask_pyramid(masks.to(self.model.device), [level.factor])[0]
        h, w = m.shape[-2:]
        sil = render_silhouettes(self.model, pose, level.cams, self.parts, size=(h, w))
        return silhouette_error(sil, m > 0.5).mean(-1)

