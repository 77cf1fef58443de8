"""Sizing the model and setting its pose from the 17 named joints (``--init groundtruth``,
the paper's protocol of §4.6: limb lengths and first pose fitted to the first frame)."""
from __future__ import annotations

import torch

from torchtrack.body.kinematics import forward_kinematics, point_jacobian
from torchtrack.body.model import (DEFAULT_MODEL, DOF_INDEX, DOF_NAMES, GIRDLE_DOFS, JOINT_INDEX, BodyModel, DofSet,
                                   default_shape, height_from_legs, standing_pelvis_height)
from torchtrack.checks import check_shape
from torchtrack.fit.solver import damped_step, normal_equations

#: A weak pull of the clavicle angles towards 0 when posing from joints (m^2 of squared joint
#: error per rad^2): a twist of the chest (lumbar rotation) and the two shoulders' opposite
#: protraction place the 17 joints alike; the pull gives the twist to the chest, and costs a
#: shoulder left 1 mm off about as much as 0.03 rad of clavicle angle (a raised shoulder keeps 96 %).
GIRDLE_JOINT_PRIOR = 1e-3


def _dist(j: torch.Tensor, a: str, b: str) -> torch.Tensor:
    return (j[..., JOINT_INDEX[a], :] - j[..., JOINT_INDEX[b], :]).norm(dim=-1)


def _mean(*values: torch.Tensor) -> float:
    v = torch.cat([x.reshape(-1) for x in values]).double()
    v = v[torch.isfinite(v)]
    if v.numel() == 0:
        raise ValueError("no finite joint positions to size the model from")
    return float(v.mean())


def model_pelvis(joints: torch.Tensor) -> torch.Tensor:
    """The joints with ``pelvis`` moved to the midpoint of the hips where both are known: the
    model's pelvis lies between its hips (``torchtrack.body.model``), while some skeletons put their root joint
    above them (CMU's by about 10 cm). joints: (..., 17, 3) -> (..., 17, 3)"""
    mid = 0.5 * (joints[..., JOINT_INDEX["l_hip"], :] + joints[..., JOINT_INDEX["r_hip"], :])
    out = joints.clone()
    out[..., JOINT_INDEX["pelvis"], :] = torch.where(torch.isfinite(mid), mid, joints[..., JOINT_INDEX["pelvis"], :])
    return out


def shape_from_joints(joints: torch.Tensor) -> dict[str, float]:
    """Segment dimensions from joint positions averaged over frames (NaN = unknown).

    joints: (17, 3) or (F, 17, 3) world metres -> shape dictionary (see ``default_shape``);
    girths and head size scale with the height implied by the leg length. The torso runs from
    the midpoint of the hips to the neck (``model_pelvis``)."""
    if joints.dim() == 2:
        joints = joints[None]
    check_shape(joints, ("F", 17, 3), "joints")
    j = model_pelvis(joints.double())
    lengths = {
        "thigh_length": _mean(_dist(j, "l_hip", "l_knee"), _dist(j, "r_hip", "r_knee")),
        "calf_length": _mean(_dist(j, "l_knee", "l_ankle"), _dist(j, "r_knee", "r_ankle")),
        "upper_arm_length": _mean(_dist(j, "l_shoulder", "l_elbow"), _dist(j, "r_shoulder", "r_elbow")),
        "lower_arm_length": _mean(_dist(j, "l_elbow", "l_wrist"), _dist(j, "r_elbow", "r_wrist")),
        "ankle_to_toe": _mean(_dist(j, "l_ankle", "l_toe"), _dist(j, "r_ankle", "r_toe")),
        "hip_half_width": 0.5 * _mean(_dist(j, "l_hip", "r_hip")),
        "shoulder_half_width": 0.5 * _mean(_dist(j, "l_shoulder", "r_shoulder")),
        "neck_to_head": _mean(_dist(j, "neck", "head")),
    }
    pelvis, neck = j[:, JOINT_INDEX["pelvis"]], j[:, JOINT_INDEX["neck"]]
    mid_sh = 0.5 * (j[:, JOINT_INDEX["l_shoulder"]] + j[:, JOINT_INDEX["r_shoulder"]])
    torso = neck - pelvis
    lengths["torso_length"] = _mean(torso.norm(dim=-1))
    axis = torso / torso.norm(dim=-1, keepdim=True)
    lengths["shoulder_drop"] = _mean(((neck - mid_sh) * axis).sum(-1))
    shape = default_shape(height_from_legs(lengths["thigh_length"], lengths["calf_length"]))
    shape.update(lengths)
    shape["pelvis_height"] = standing_pelvis_height(shape)
    return shape


def pose_from_joints(model: BodyModel, joints: torch.Tensor, iterations: int = 60,
                     body_model: str = DEFAULT_MODEL) -> torch.Tensor:
    """The full pose of the body ``body_model`` (``MODELS``: the paper's keeps the lumbar and
    clavicle angles at 0) whose joints best fit the given ones (damped Gauss-Newton, joint
    limits, the clavicles pulled weakly towards 0: ``GIRDLE_JOINT_PRIOR``), the pelvis taken
    between the hips (``model_pelvis``).

    joints: (B, 17, 3) world metres, NaN where unknown -> pose (B, 36)"""
    check_shape(joints, ("B", 17, 3), "joints")
    joints = model_pelvis(joints.to(device=model.device, dtype=model.dtype))
    B = joints.shape[0]
    known = torch.isfinite(joints).all(-1)                                     # (B, 17)
    target = torch.nan_to_num(joints)
    pose = model.rest_pose(B)
    pelvis = target[:, JOINT_INDEX["pelvis"]]
    pose[:, :3] = torch.where(known[:, JOINT_INDEX["pelvis"], None], pelvis, pose[:, :3])
    left = target[:, JOINT_INDEX["l_hip"]] - target[:, JOINT_INDEX["r_hip"]]
    has_hips = known[:, JOINT_INDEX["l_hip"]] & known[:, JOINT_INDEX["r_hip"]]
    pose[:, DOF_INDEX["rz"]] = torch.where(has_hips, torch.atan2(-left[:, 0], left[:, 1]), pose[:, DOF_INDEX["rz"]])
    # start knees and elbows slightly bent: on their 0 limit the fit can get stuck there
    for name in ("l_knee_flex", "r_knee_flex", "l_elbow_flex", "r_elbow_flex"):
        pose[:, DOF_INDEX[name]] = 0.2
    w = known.to(model.dtype)[:, :, None].expand(-1, -1, 3).reshape(B, -1)
    free = DofSet.named("full", body_model).indices
    girdle = torch.tensor([i for i, d in enumerate(free) if DOF_NAMES[d] in GIRDLE_DOFS], dtype=torch.long)
    tol = 1e-7 if model.dtype == torch.float64 else 1e-5
    for _ in range(iterations):
        kin = forward_kinematics(model, pose)
        J = point_jacobian(kin, model, kin.joints, model.joint_part, free).reshape(B, -1, len(free))
        d = (target - kin.joints).reshape(B, -1)
        H, g = normal_equations(J, d, w)
        H[:, girdle, girdle] += GIRDLE_JOINT_PRIOR
        g[:, girdle] -= GIRDLE_JOINT_PRIOR * pose[:, free][:, girdle]
        step = damped_step(H, g, pose[:, free], model.lower[free], model.upper[free], stiffness=10.0, damping=1e-3)
        pose[:, free] += step
        if float(step.abs().max()) < tol:
            break
    pose = model.clamp_to_limits(pose)
    pose[:, 3:6] = torch.atan2(torch.sin(pose[:, 3:6]), torch.cos(pose[:, 3:6]))
    return pose
