"""Initialization in any posture: seated, on one leg, leaning, crouching, arms raised.

The standing search of ``search.init`` finds where the person is, which way they face and how
tall the silhouettes are, for a body standing or walking. From there this search places the
body part by part, each step one batch of hypotheses scored by E_S (``fit.render``) at a
pyramid level where the person is about ``SEARCH_PX`` pixels tall:

1. the trunk alone (torso and head drawn), from a rest pose at the start's place and heading:
   forward and sideways lean, the heading around the start's (and, searched apart, facing the
   other way), the pelvis from standing height down to a seat or a crouch, shifted forwards or
   backwards along the heading (a lean moves the silhouettes' centroid away from the pelvis);
2. each leg in turn, the other held (hip flexion, abduction, knee), the trunk and both legs
   drawn: a coarse grid (with each pose's own leg among the alternatives, so that the beam keeps
   a leg the grid does not beat), then a finer one around each of the beam's choices;
3. each arm in the same way, every tracked part drawn.

A limb a grid step away from its silhouette overlaps none of it, so every wrong alternative
scores alike and the grid's choice is noise. The limbs' grids are therefore scored with a
wider basin: the body inflated by a margin (``inflated``; ``WIDEN`` m for the coarse grid,
``WIDEN_FINE`` for the fine one) against the silhouettes dilated by that margin in pixels.

A beam of the ``BEAM`` best bodies is carried from step to step (distinct trunk placements
after step 1); the tracker fits the last beam at its own levels and the lowest E_S at the
finest wins. Every hypothesis is within the joint limits. Which body heights are searched,
and when the result replaces the standing one: ``search.init.any_posture``. The same limb
steps from a tracked pose search a frame the body cannot explain again (``replaced_limbs``).
"""
from __future__ import annotations

import itertools
import math

import cv2
import numpy as np
import torch

from torchtrack.body.model import DOF_INDEX, GIRTH_KINDS, PART_INDEX, TRUNK_PARTS, BodyModel, DofSet
from torchtrack.fit.render import silhouette_error_at
from torchtrack.fit.tracker import Tracker, TrackerConfig
from torchtrack.geometry.camera import Cameras
from torchtrack.geometry.pyramid import binary_level

SEARCH_PX = 128           # the person's height in pixels at the search's level (at least)
BEAM = 6                  # bodies carried from step to step
OUTLINE = 8               # points per end ellipse of a part's outline at the search's level (the tracker's 24)
WIDEN, WIDEN_FINE = 0.08, 0.03                # margins (m) of the limbs' coarse and fine grids
LEAN = (-0.2, 0.0, 0.3, 0.6, 0.9, 1.2)        # forward lean (ry, rad)
SIDE_LEAN = (-0.3, 0.0, 0.3)                  # sideways lean (rx, rad)
TURN = (-0.4, 0.0, 0.4)                       # heading around the searched one (rad), both ways
DROP = (0.0, 0.15, 0.3, 0.45)                 # pelvis below its standing height (m)
SHIFT = (-0.2, 0.0, 0.2)                      # pelvis along the heading from the start (m)
LEG = tuple(itertools.product((-0.5, -0.1, 0.3, 0.7, 1.1, 1.5, 1.9), (-0.2, 0.15, 0.5), (0.0, 0.5, 1.0, 1.6, 2.2)))
ARM = tuple(itertools.product((-0.8, -0.2, 0.4, 1.0, 1.6, 2.2, 2.8), (-0.1, 0.5, 1.1, 1.7, 2.3), (0.1, 0.8, 1.5, 2.2)))
FINE = tuple(itertools.product((-0.15, 0.0, 0.15), repeat=3))    # the fine grid: offsets around a choice (rad)
LEG_DOFS = {s: [DOF_INDEX[f"{s}_hip_flex"], DOF_INDEX[f"{s}_hip_abd"], DOF_INDEX[f"{s}_knee_flex"]] for s in "lr"}
ARM_DOFS = {s: [DOF_INDEX[f"{s}_shoulder_flex"], DOF_INDEX[f"{s}_shoulder_abd"], DOF_INDEX[f"{s}_elbow_flex"]]
            for s in "lr"}
TRUNK_AND_HEAD = [PART_INDEX[p] for p in TRUNK_PARTS + ("head",)]
LEG_PARTS = {s: [PART_INDEX[f"{s}_{p}"] for p in ("thigh", "calf", "foot")] for s in "lr"}
ARM_PARTS = {s: [PART_INDEX[f"{s}_{p}"] for p in ("upper_arm", "lower_arm", "hand")] for s in "lr"}


def search_factor(cams: Cameras, centre: torch.Tensor, height: float, coarsest: float) -> float:
    """The smallest power of 1/2, at most ``coarsest``, at which a person ``height`` m tall at
    ``centre`` (3,) is at least ``SEARCH_PX`` pixels tall in the nearest view."""
    pixels = cams.pixels_per_metre(centre) * height
    steps = max(0, math.floor(math.log2(max(pixels * coarsest / SEARCH_PX, 1.0))))
    return coarsest * 0.5 ** steps


def inflated(shape: dict[str, float], margin: float) -> dict[str, float]:
    """The body with every part ``margin`` m thicker all round: each frustum's semi-axes at both
    ends (its magnification adjusted so that its far end grows by the same margin) and the
    head's semi-axes; the lengths unchanged."""
    out = dict(shape)
    for part in GIRTH_KINDS:
        a, b = f"{part}_a", f"{part}_b"
        if f"{part}_m" in shape:
            out[f"{part}_m"] = (shape[a] * shape[f"{part}_m"] + margin) / (shape[a] + margin)
        out[a], out[b] = shape[a] + margin, shape[b] + margin
    out["head_c"] = shape["head_c"] + margin
    return out


class PostureSearch:
    """The search of the module docstring for one frame. cams: the tracking views (full size);
    masks: (V, H, W) full-size silhouettes;  config: the tracking settings (its DOF set says
    which parts are drawn and which limbs searched);  centre: (3,) where the person is."""

    def __init__(self, model: BodyModel, cams: Cameras, masks: torch.Tensor, config: TrackerConfig,
                 centre: torch.Tensor):
        self.model, self.config = model, config.resolved(len(cams))
        self.cams = cams.to(dtype=model.dtype, device=model.device)
        self.masks = masks.to(model.device)
        self.parts = DofSet.named(self.config.dof).part_indices
        factor = search_factor(self.cams, centre, model.shape["height"], self.config.levels()[0])
        # the search level's silhouettes and cameras, made once (E_S at factor 1 on them)
        self.small = binary_level(self.masks, factor)
        self.small_cams = self.cams.scaled(factor)
        distance = (self.small_cams.centers - centre.to(self.small_cams.K)).norm(dim=-1)
        self.pixels_per_metre = (self.small_cams.K[:, 0, 0] / distance).tolist()    # per view, at the person
        self.widened = {m: self._widened(m) for m in (WIDEN, WIDEN_FINE)}

    def _widened(self, margin: float) -> tuple[BodyModel, torch.Tensor]:
        """The body inflated by ``margin`` and the search level's silhouettes dilated by as many
        pixels in each view (module docstring)."""
        model = BodyModel(inflated(self.model.shape, margin), dtype=self.model.dtype, device=self.model.device)
        masks = []
        for m, ppm in zip(self.small.cpu().numpy(), self.pixels_per_metre):
            r = max(1, round(margin * ppm))
            masks.append(cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))))
        return model, torch.from_numpy(np.stack(masks)).to(self.small.device)

    def _at(self, poses: torch.Tensor, parts: list[int]) -> torch.Tensor:
        """E_S of poses (B, 36) with ``parts`` drawn, mean over views -> (B,)"""
        return silhouette_error_at(self.model, poses, self.small_cams, parts, self.small, outline=OUTLINE).mean(-1)

    def trunks(self, start: torch.Tensor, flip: float) -> torch.Tensor:
        """The ``BEAM`` best distinct trunk placements around ``start``'s place and heading (1, 36),
        turned by ``flip`` (0 or pi), limbs at rest: (BEAM, 36), best first."""
        heading = float(start[0, DOF_INDEX["rz"]])
        grid = list(itertools.product((flip,), TURN, LEAN, SIDE_LEAN, DROP, SHIFT))
        g = torch.tensor(grid, dtype=start.dtype, device=start.device)
        poses = self.model.rest_pose(len(g)).to(start)      # only the place and heading are the start's
        rz = heading + g[:, 0] + g[:, 1]
        poses[:, DOF_INDEX["rz"]] = rz
        poses[:, DOF_INDEX["ry"]] = g[:, 2]
        poses[:, DOF_INDEX["rx"]] = g[:, 3]
        poses[:, DOF_INDEX["tz"]] = self.model.shape["pelvis_height"] - g[:, 4]
        poses[:, 0] = start[0, 0] + g[:, 5] * torch.cos(rz)
        poses[:, 1] = start[0, 1] + g[:, 5] * torch.sin(rz)
        for s in "lr":                   # thighs kept vertical under the leaning pelvis, knees straight
            poses[:, LEG_DOFS[s][0]] = g[:, 2]
            poses[:, LEG_DOFS[s][1]] = 0.0
            poses[:, LEG_DOFS[s][2]] = 0.0
        poses = self.model.clamp_to_limits(poses)
        es = self._at(poses, TRUNK_AND_HEAD)
        kept: list[int] = []
        for i in torch.argsort(es).tolist():
            if all(not _similar(g[i], g[j]) for j in kept):
                kept.append(i)
            if len(kept) == BEAM:
                break
        return poses[kept]

    def _stage(self, poses: torch.Tensor, dofs: list[int], grid: tuple, parts: list[int], margin: float,
               around: bool) -> torch.Tensor:
        """Every pose (M, 36) with the limb's DOFs set to each alternative of ``grid`` (offsets
        from its own values when ``around``, else the grid and its own values), scored with the
        ``margin``'s widened body and silhouettes, the rest drawn as it is; the ``BEAM`` best of
        all: (BEAM, 36), best first."""
        model, masks = self.widened[margin]
        g = torch.tensor(grid, dtype=poses.dtype, device=poses.device)
        # a pose's own values are among its alternatives: the beam keeps a limb the grid does not beat
        values = [self.model.clamp_to_limits(g + p[dofs] if around else torch.cat([p[dofs][None], g]), dofs)
                  for p in poses]
        every = poses.repeat_interleave(len(values[0]), 0)
        every[:, dofs] = torch.cat(values)
        es = silhouette_error_at(model, every, self.small_cams, parts, masks, outline=OUTLINE).mean(-1)
        return every[torch.argsort(es)[:BEAM]]

    def limbs(self, poses: torch.Tensor) -> torch.Tensor:
        """Each tracked leg then each tracked arm placed in turn (module docstring), coarse grid
        then fine: (M, 36) -> (BEAM, 36), best first."""
        legs = [s for s in "lr" if LEG_PARTS[s][0] in self.parts]
        arms = [s for s in "lr" if ARM_PARTS[s][0] in self.parts]
        drawn = TRUNK_AND_HEAD + [p for s in legs for p in LEG_PARTS[s] if p in self.parts]
        for sides, dofs, grid, parts in ((legs, LEG_DOFS, LEG, drawn), (arms, ARM_DOFS, ARM, self.parts)):
            for s in sides:
                poses = self._stage(poses, dofs[s], grid, parts, WIDEN, around=False)
            for s in sides:
                poses = self._stage(poses, dofs[s], FINE, parts, WIDEN_FINE, around=True)
        return poses

    def place(self, start: torch.Tensor, keep: bool = False) -> torch.Tensor:
        """The beams' bodies facing ``start``'s way (1, 36) and the opposite: (2 BEAM, 36), each
        facing's best first. The two facings are searched apart: a body
        facing backwards with its limbs exchanged outlines much the same, and only the fit
        tells them apart. ``keep``: ``start`` itself joins its facing's trunk placements (limbs
        and all), so that the search can refine it as well as replace it."""
        first = self.trunks(start, 0.0)
        first = torch.cat([first, start.to(first)]) if keep else first
        return torch.cat([self.limbs(first), self.limbs(self.trunks(start, math.pi))])

    def fit(self, placed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Bodies (B, 36) fitted by the tracker at its levels -> poses (B, 36) and their E_S at
        the finest level (B,), best first."""
        start = placed[:1]
        tracker = Tracker(self.model, self.cams, self.config, start[0, :3].detach().cpu())
        fitted, _ = tracker.fit(placed, self.masks)
        es = tracker.score(fitted, self.masks)
        order = torch.argsort(es)
        return fitted[order], es[order]


def replaced_limbs(tracker: Tracker, pose: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """A frame the body cannot explain (``search.recovery.unexplained``) searched again with
    this module's limb steps (2 and 3) from the tracked pose, its trunk kept, and fitted: the
    best of the beam (1, 36). A limb the tracking lost (an arm taken into the torso's outline,
    a leg on the wrong side) has no edges left to pull it back; the recovery's hypotheses move
    the legs only. pose: (1, 36);  masks: (V, H, W) full size"""
    search = PostureSearch(tracker.model, tracker.cams, masks, tracker.config, pose[0, :3].detach().cpu())
    poses, _ = search.fit(search.limbs(pose))
    return poses[:1]


def _similar(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Two trunk grid rows (flip, turn, lean, side lean, drop, shift) one step apart or less."""
    steps = torch.tensor([0.1, 0.45, 0.35, 0.35, 0.16, 0.21], dtype=a.dtype)
    return bool(((a - b).abs() < steps).all())
