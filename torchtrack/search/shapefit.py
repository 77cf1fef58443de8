"""Body dimensions fitted to the silhouettes of several frames (the paper's §7: "adapting
limb dimensions"), jointly with the poses of those frames.

Unknowns: the shared shape factors ``s`` (S,) of ``torchtrack.body.shape`` and one pose per
frame (K frames, the tracker's active DOFs). Each damped Gauss-Newton iteration takes, for
every frame, the tracker's own residual rows (``Tracker.linearize``: edge displacement along
the contour normals) for its pose, and for ``s`` the rows ``n^T d(uv)/ds`` by forward
differences of the contour samples: a template sample keeps its place on its part's surface
(curve parameter ``u``) while the part is rescaled, so the difference is how far that sample
moves along its normal. The normal equations are block-arrow shaped (frames only couple
through ``s``); they are assembled densely ((S + K D) unknowns, D the active DOFs) and
solved with the tracker's solver, joint limits, its pose prior (the lumbar and clavicle angles of
the bodies that move them) and a Gaussian prior on ``s`` included, and the floor: no sole
below z = 0. Edgels are weighted robustly (Tukey, ``ROBUST_PX``): blobs
of background subtraction otherwise stretch the legs; the rows come without the feet's
undersides, where the shadows are (``torchtrack.fit.shadows``). ``iterations`` per level
(default 10, more than the tracker's: with few the fit stops near where the first frames'
tracking left the body). Levels run coarse to fine, as in the tracker.

One frame does not identify proportions (a longer thigh and a more bent knee outline the same
leg), so several frames of different poses are used (``select_frames``).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

from torchtrack.body.kinematics import SOLE_PARTS, forward_kinematics, point_jacobian, sole_points
from torchtrack.body.model import PART_INDEX, BodyModel
from torchtrack.body.shape import BOUND, SHAPE_NAMES, apply_shape, prior_sigma
from torchtrack.fit.contour import occluding_contours
from torchtrack.fit.solver import compute_delta, limit_penalty, prior_pull
from torchtrack.fit.tracker import Tracker, TrackerConfig
from torchtrack.geometry.camera import Cameras
from torchtrack.geometry.pyramid import mask_pyramid

log = logging.getLogger(__name__)

FD_STEP = 1e-2        # log-scale step of the finite differences (1 %)
PRIOR_WEIGHT = 100.0  # the prior counts like this many unit-weight edgels at one sigma and 1 px
ROBUST_PX = 4.0      # Tukey weights on the displacement (pixels): shadows and blobs stay out
FLOOR_MARGIN = 0.01   # metres a sole may sink below z = 0 before the floor pushes back
FLOOR_WEIGHT = 1e6    # per m^2: a sole 1 cm under the floor costs like 100 edgels 1 px off


@dataclass
class ShapeFit:
    """Result of ``fit_shape``: the fitted shape dictionary, its factors ``{name: factor}`` and
    the refined poses (K, 36) of the frames used."""
    shape: dict
    factors: dict
    poses: torch.Tensor


def select_frames(num_frames: int, k: int) -> list[int]:
    """``k`` frames spread evenly over the first ``num_frames`` (the first included): over a
    gait cycle they hold both legs forwards and back, straight and bent. Frames chosen by pose
    instead (the farthest apart) would be those where tracking with the initial body went
    wrong, such as a fast knee raise, and fit the legs too long."""
    return sorted({round(i * (num_frames - 1) / max(k - 1, 1)) for i in range(k)})


def moved_parts(a: BodyModel, b: BodyModel) -> torch.Tensor:
    """Which parts two bodies place or shape differently in some pose: (P,) bool (a part
    moves with any DOF above it whose twist differs)."""
    dof = (a.twists != b.twists).any(-1)                                  # (36,)
    return ((a.rest_frames != b.rest_frames).flatten(1).any(1) | (a.part_params != b.part_params).any(1)
            | (a.ancestors & dof).any(1))


def _shape_rows(base: dict, s: torch.Tensor, indices: list[int], model: BodyModel, poses: torch.Tensor, level,
                normals: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward differences per shape factor of the samples' displacement along their normals
    and of the soles' heights. poses: (K, 36);  normals: (K, V, N, 2) -> (K, V*N, S), (K, 4, S).
    Only the samples of the parts a factor changes are evaluated again (the others' rows are 0:
    a factor of the head moves no leg)."""
    kin = forward_kinematics(model, poses)
    uv0 = occluding_contours(model, kin, level.cams, level.samples, normals=False).uv
    z0 = sole_points(model, kin)[..., 2]
    part = level.samples.part
    cols, zcols = [], []
    for j in range(len(indices)):
        sj = s.clone()
        sj[j] += FD_STEP
        mj = BodyModel(apply_shape(base, sj, indices), dtype=model.dtype, device=model.device)
        kj = forward_kinematics(mj, poses)
        keep = moved_parts(model, mj)[part]                                # (N,); none at its bound
        col = torch.zeros(normals.shape[:-1], dtype=normals.dtype, device=normals.device)   # (K, V, N)
        if bool(keep.any()):
            uv = occluding_contours(mj, kj, level.cams, level.samples.subset(keep), normals=False).uv
            col[..., keep] = ((uv - uv0[:, :, keep]) * normals[:, :, keep]).sum(-1) / FD_STEP
        cols.append(col.flatten(1))
        zcols.append((sole_points(mj, kj)[..., 2] - z0) / FD_STEP)
    return torch.stack(cols, -1), torch.stack(zcols, -1)


def _floor_rows(model: BodyModel, poses: torch.Tensor, dofs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sole heights below ``-FLOOR_MARGIN`` and their pose rows: the floor (z = 0) is not entered.
    poses: (K, 36) -> heights to remove (K, 4) (0 where above), rows (K, 4, D)"""
    kin = forward_kinematics(model, poses)
    soles = sole_points(model, kin)
    parts = torch.tensor([PART_INDEX[p] for p in SOLE_PARTS], device=poses.device)
    rows = point_jacobian(kin, model, soles, parts, dofs)[:, :, 2]
    z = soles[..., 2]
    return torch.where(z < -FLOOR_MARGIN, z + FLOOR_MARGIN, torch.zeros_like(z)), rows


def fit_shape(base: dict, cams: Cameras, masks: list[torch.Tensor], poses: torch.Tensor, config: TrackerConfig,
              indices: list[int], reference: torch.Tensor, iterations: int = 10, dtype=torch.float32,
              device="cpu") -> ShapeFit:
    """Fit the shape factors ``indices`` (into ``SHAPE_PARAMETERS``) and the poses of K frames.

    base: shape dictionary at s = 0;  cams: the tracking views;  masks: K tensors (V, H, W);
    poses: (K, 36) starting poses;  reference: (3,) a world point near the subject."""
    K = len(masks)
    s = torch.zeros(len(indices), dtype=torch.float64)
    sigma = prior_sigma(indices)
    poses = poses.to(dtype=dtype, device=device).clone()
    for li, factor in enumerate(config.levels()):
        pyr = torch.stack([mask_pyramid(m.to(device), [factor])[0].to(dtype) for m in masks])   # (K, V, h, w)
        for _ in range(iterations):
            model = BodyModel(apply_shape(base, s, indices), dtype=dtype, device=device)
            tracker = Tracker(model, cams, config, reference)
            level, dofs = tracker.levels[li], tracker.dofs
            D, S = len(dofs), len(indices)
            lin = tracker.linearize(poses, pyr, level)                   # the K frames as K sequences
            normals = lin.contours.normals
            # the small (S + K D) system is assembled and solved on the CPU in float64
            Js, Jz = (x.double().cpu() for x in _shape_rows(base, s, indices, model, poses, level, normals))
            below, Rz = (x.double().cpu() for x in _floor_rows(model, poses, dofs))
            wz = FLOOR_WEIGHT * (below != 0).double()                      # (K, 4)
            n = S + K * D
            H = torch.zeros(n, n, dtype=torch.float64)
            g = torch.zeros(n, dtype=torch.float64)
            H[:S, :S] = torch.diag(PRIOR_WEIGHT / sigma ** 2)
            g[:S] = -PRIOR_WEIGHT * s / sigma ** 2
            lo, hi = model.lower[dofs].double().cpu(), model.upper[dofs].double().cpu()
            prior = None if tracker.prior is None else tracker.prior.double().cpu()
            theta = poses[:, dofs].double().cpu()
            for k in range(K):
                R, t, w = (x[k].double().cpu() for x in (lin.rows, lin.target, lin.weight))
                w = w * (1 - (t / ROBUST_PX) ** 2).clamp(min=0) ** 2
                Jw, Jsw = R * w[:, None], Js[k] * w[:, None]
                b = slice(S + k * D, S + (k + 1) * D)
                Hpp = Jw.T @ R
                mu, gp = limit_penalty(theta[k:k + 1], lo, hi, Hpp[None], config.limit_stiffness)
                Rzw, Jzw = Rz[k] * wz[k, :, None], Jz[k] * wz[k, :, None]
                H[b, b] = Hpp + torch.diag(mu[0]) + Rzw.T @ Rz[k]
                if prior is not None:            # the tracker's pose prior (fit.solver.pose_prior), as when tracking
                    pull = prior_pull(prior, Hpp.diagonal())
                    H[b, b] += torch.diag(pull)
                    g[b] -= pull * theta[k]
                H[b, :S] = Jw.T @ Js[k] + Rzw.T @ Jz[k]
                H[:S, b] = H[b, :S].T
                H[:S, :S] += Jsw.T @ Js[k] + Jzw.T @ Jz[k]
                g[b] = Jw.T @ t + gp[0] - Rzw.T @ below[k]
                g[:S] += Jsw.T @ t - Jzw.T @ below[k]
            delta = compute_delta(H[None], g[None], config.damping)[0]
            s = (s + delta[:S]).clamp(-BOUND, BOUND)
            poses[:, dofs] += delta[S:].reshape(K, D).to(dtype=dtype, device=poses.device)
        log.debug("shape fit level %.2f: %s", factor,
                  ", ".join(f"{SHAPE_NAMES[i]} x{float(v.exp()):.3f}" for i, v in zip(indices, s)))
    factors = {SHAPE_NAMES[i]: round(float(v.exp()), 4) for i, v in zip(indices, s)}
    return ShapeFit(apply_shape(base, s, indices), factors, poses)
