"""Sizing the model and setting its pose from the 17 named joints (``--init groundtruth``)."""
import math

import torch

from torchtrack.body.fit import pose_from_joints, shape_from_joints
from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import (DOF_INDEX, GIRDLE_DOFS, JOINT_INDEX, LIMB_JOINTS, LUMBAR_DOFS, NUM_DOFS, BodyModel,
                                   default_shape)

LIMB = [JOINT_INDEX[n] for n in LIMB_JOINTS]
LENGTHS = ["thigh_length", "calf_length", "upper_arm_length", "lower_arm_length", "ankle_to_toe",
           "hip_half_width", "shoulder_half_width", "neck_to_head", "torso_length", "shoulder_drop"]


def _subject():
    shape = default_shape(1.68)
    shape.update(thigh_length=0.43, calf_length=0.40, upper_arm_length=0.27, shoulder_drop=0.02,
                 hip_half_width=0.095, shoulder_half_width=0.19)
    return shape


def _poses(model, B, seed, bend=False, girdle=False):
    """B poses inside the limits: every angle within 0.5 rad of rest, knees and elbows clearly
    bent (0.2..1.2 rad), any heading, tilts within 0.3 rad; the trunk rigid (the lumbar angles
    0) unless ``bend``, the clavicles at rest unless ``girdle``."""
    gen = torch.Generator().manual_seed(seed)
    lo = model.lower.double().clamp(min=-0.5)
    hi = model.upper.double().clamp(max=0.5)
    for n in ("l_knee_flex", "r_knee_flex", "l_elbow_flex", "r_elbow_flex"):
        lo[DOF_INDEX[n]], hi[DOF_INDEX[n]] = 0.2, 1.2
    lo[:6] = torch.tensor([-1.0, -1.0, 0.8, -math.pi, -0.3, -0.3], dtype=torch.float64)
    hi[:6] = torch.tensor([1.0, 1.0, 1.0, math.pi, 0.3, 0.3], dtype=torch.float64)
    for n in (() if bend else LUMBAR_DOFS) + (() if girdle else GIRDLE_DOFS):
        lo[DOF_INDEX[n]] = hi[DOF_INDEX[n]] = 0.0
    pose = lo + (hi - lo) * torch.rand(B, NUM_DOFS, generator=gen, dtype=torch.float64)
    assert bool((pose >= model.lower.double()).all() and (pose <= model.upper.double()).all())
    return pose.to(model.dtype)


def test_shape_from_joints_recovers_segment_lengths():
    truth = BodyModel(_subject(), dtype=torch.float64)
    joints = forward_kinematics(truth, _poses(truth, 10, seed=0)).joints
    joints[3, JOINT_INDEX["l_knee"]] = float("nan")                    # unknown joints are skipped
    shape = shape_from_joints(joints)
    for k in LENGTHS:
        assert abs(shape[k] - truth.shape[k]) < 1e-6, k
    single = shape_from_joints(joints[0])                               # (17, 3) works too
    assert abs(single["thigh_length"] - truth.shape["thigh_length"]) < 1e-6


def test_pose_from_joints_recovers_limb_joints(dtype):
    truth = BodyModel(_subject(), dtype=dtype)
    pose = _poses(truth, 32, seed=1)
    joints = forward_kinematics(truth, pose).joints
    model = BodyModel(shape_from_joints(joints), dtype=dtype)
    fitted = pose_from_joints(model, joints)
    assert fitted.shape == (32, NUM_DOFS) and fitted.dtype == dtype
    assert bool(torch.isfinite(fitted).all())
    assert bool((fitted >= model.lower).all() and (fitted <= model.upper).all())
    err = (forward_kinematics(model, fitted).joints - joints).norm(dim=-1)   # (B, 17) metres
    worst = float(err[:, LIMB].max())
    assert worst < 5e-3, f"limb joint error up to {worst * 1000:.1f} mm"


def test_pose_from_joints_with_unknown_joints():
    truth = BodyModel(_subject(), dtype=torch.float64)
    pose = _poses(truth, 4, seed=2)
    joints = forward_kinematics(truth, pose).joints
    partial = joints.clone()
    partial[:, JOINT_INDEX["head"]] = float("nan")
    partial[1, JOINT_INDEX["pelvis"]] = float("nan")
    model = BodyModel(shape_from_joints(joints), dtype=torch.float64)
    fitted = pose_from_joints(model, partial)
    assert bool(torch.isfinite(fitted).all())
    err = (forward_kinematics(model, fitted).joints - joints).norm(dim=-1)
    assert float(err[:, LIMB].max()) < 5e-3


def test_pose_from_joints_bends_the_trunk_only_for_the_bodies_that_bend():
    """A trunk bent at the lumbar joint: the articulated body's fit finds the lumbar bend and
    twist with its clavicles near rest, but not the flexion: the chest's pitch about the shoulders'
    line moves the 17 joints hardly at all (the neck lies 2 cm above it, and the clavicles take
    up that), and the pelvis's pitch none (its hips lie on the axis); the paper's keeps the
    lumbar angles at 0 and misses the shoulders."""
    model = BodyModel(_subject(), dtype=torch.float64)
    pose = _poses(model, 6, seed=3, bend=True)
    lumbar = [DOF_INDEX[n] for n in LUMBAR_DOFS]
    assert float(pose[:, lumbar].abs().max()) > 0.3
    joints = forward_kinematics(model, pose).joints
    bending = pose_from_joints(model, joints, body_model="articulated")
    err = (forward_kinematics(model, bending).joints - joints).norm(dim=-1)
    assert float(err.max()) < 5e-3
    lat_rot = [DOF_INDEX[n] for n in ("lumbar_lat", "lumbar_rot")]
    torch.testing.assert_close(bending[:, lat_rot], pose[:, lat_rot], atol=0.03, rtol=0)      # measured 0.005
    girdle = [DOF_INDEX[n] for n in GIRDLE_DOFS]
    assert float(bending[:, girdle].abs().max()) < 0.03                                        # measured 0.009
    paper = pose_from_joints(model, joints)
    assert bool((paper[:, lumbar] == 0).all())
    shoulders = [JOINT_INDEX["l_shoulder"], JOINT_INDEX["r_shoulder"]]
    assert float((forward_kinematics(model, paper).joints - joints)[:, shoulders].norm(dim=-1).max()) > 0.02


def test_pose_from_joints_raises_the_articulated_bodys_shoulders():
    """Shoulders raised or lowered at the clavicles: the articulated body's fit finds their
    elevation (no other DOF raises both shoulders under a fixed neck) and places the joints; the
    bending body, its clavicles at rest, misses the shoulders."""
    model = BodyModel(_subject(), dtype=torch.float64)
    pose = _poses(model, 6, seed=4, girdle=True)
    elevation = [DOF_INDEX[f"{s}_clavicle_elev"] for s in "lr"]
    assert float(pose[:, elevation].abs().max()) > 0.2
    joints = forward_kinematics(model, pose).joints
    fitted = pose_from_joints(model, joints, body_model="articulated")
    assert float((forward_kinematics(model, fitted).joints - joints).norm(dim=-1).max()) < 5e-3
    torch.testing.assert_close(fitted[:, elevation], pose[:, elevation], atol=0.05, rtol=0)
    bending = pose_from_joints(model, joints, body_model="bending")
    assert bool((bending[:, [DOF_INDEX[n] for n in GIRDLE_DOFS]] == 0).all())
    shoulders = [JOINT_INDEX["l_shoulder"], JOINT_INDEX["r_shoulder"]]
    assert float((forward_kinematics(model, bending).joints - joints)[:, shoulders].norm(dim=-1).max()) > 0.02


def test_a_knee_raised_to_a_bent_trunk_is_within_the_limits():
    """The paper's torso is one rigid part, so the hip's flexion is the thigh's angle to the whole
    trunk, lumbar flexion included: a knee raised to the chest with the trunk bent forwards
    (hip flexion 2.3 rad) lies within the limits, and its joints are fitted exactly."""
    model = BodyModel(dtype=torch.float64)
    pose = model.rest_pose(1)
    for name, value in (("ry", 0.5), ("r_hip_flex", 2.3), ("r_knee_flex", 2.2), ("l_hip_flex", 0.4),
                        ("l_knee_flex", 0.9)):
        pose[0, DOF_INDEX[name]] = value
    assert torch.equal(model.clamp_to_limits(pose), pose)
    joints = forward_kinematics(model, pose).joints
    fitted = forward_kinematics(model, pose_from_joints(model, joints)).joints
    assert float((fitted - joints).norm(dim=-1).max()) < 0.005
