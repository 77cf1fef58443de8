"""E_S of many poses at once for one frame, at the coarsest tracking level: what the automatic
initialization, the recovery and the limb searches score their hypotheses with; and the grid of
standing leg poses they start from."""
from __future__ import annotations

import itertools

import torch

from torchtrack.body.model import DOF_INDEX, BodyModel, DofSet
from torchtrack.fit.render import silhouette_error_at, silhouette_error_product
from torchtrack.fit.tracker import TrackerConfig
from torchtrack.geometry.camera import Cameras
from torchtrack.geometry.pyramid import binary_level

HIP_FLEX = (-0.4, -0.2, 0.0, 0.2, 0.4)
KNEE_FLEX = (0.05, 0.45, 0.9)
LEG_DOFS = tuple([DOF_INDEX[f"{side}_hip_flex"], DOF_INDEX[f"{side}_knee_flex"]] for side in "lr")


def leg_hypotheses(model: BodyModel, centre: torch.Tensor, heading: float = 0.0,
                   hips=HIP_FLEX, knees=KNEE_FLEX) -> torch.Tensor:
    """Poses standing at ``centre`` (x, y), facing ``heading`` (rad about z from +x), with every
    combination of the hip and knee grid of both legs: (len(hips)^2 * len(knees)^2, 36),
    ordered (left hip, right hip, left knee, right knee) as ``itertools.product``."""
    combos = torch.tensor(list(itertools.product(hips, hips, knees, knees)), dtype=model.dtype)
    pose = model.rest_pose(len(combos))
    pose[:, 0] = float(centre[0])
    pose[:, 1] = float(centre[1])
    pose[:, 2] = model.shape["pelvis_height"] - 0.02
    pose[:, DOF_INDEX["rz"]] = heading
    for col, name in enumerate(("l_hip_flex", "r_hip_flex", "l_knee_flex", "r_knee_flex")):
        pose[:, DOF_INDEX[name]] = combos[:, col]
    return pose.to(model.device)


class CoarseScorer:
    """E_S of many poses at the coarsest tracking level, averaged over views, for one frame.

    cams: the tracking views (full size);  masks: (V, H, W) full-size silhouettes of the frame.
    The level's silhouettes and cameras are made once (``silhouette_error_at`` at factor 1 on
    them is the same E_S as at the level's factor on the full-size ones)."""

    def __init__(self, cams: Cameras, masks: torch.Tensor, config: TrackerConfig, dtype, device):
        factor = config.levels()[0]
        masks, cams = masks.to(device), cams.to(dtype=dtype, device=device)
        self.masks = masks if factor == 1.0 else binary_level(masks, factor)
        self.cams = cams if factor == 1.0 else cams.scaled(factor)
        self.parts = DofSet.named(config.resolved(len(cams)).dof).part_indices

    def __call__(self, model: BodyModel, poses: torch.Tensor) -> torch.Tensor:
        """poses: (B, 36) -> (B,)"""
        return silhouette_error_at(model, poses, self.cams, self.parts, self.masks).mean(-1)

    def product(self, model: BodyModel, base: torch.Tensor,
                groups: list[tuple[list[int], torch.Tensor]]) -> torch.Tensor:
        """Scores of every combination of the groups' alternatives (``silhouette_error_product``):
        base (36,) -> (n_1, ..., n_G)"""
        return silhouette_error_product(model, base, groups, self.cams, self.parts, self.masks).mean(-1)

    def legs(self, model: BodyModel, centre: torch.Tensor, heading: float, hips=HIP_FLEX,
             knees=KNEE_FLEX) -> torch.Tensor:
        """The scores of ``leg_hypotheses(model, centre, heading, hips, knees)``, in its order,
        each leg drawn once per (hip, knee) pair (``product``; much faster for the full grid).
        -> (len(hips)^2 * len(knees)^2,)"""
        base = leg_hypotheses(model, centre, heading, hips[:1], knees[:1])[0]
        one_leg = torch.tensor(list(itertools.product(hips, knees)), dtype=model.dtype, device=model.device)
        es = self.product(model, base, [(dofs, one_leg) for dofs in LEG_DOFS])   # (left (hip, knee), right (hip, knee))
        nh, nk = len(hips), len(knees)
        return es.reshape(nh, nk, nh, nk).permute(0, 2, 1, 3).flatten()
