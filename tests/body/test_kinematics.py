"""Forward kinematics against pytorch-kinematics (through the URDF export), the analytic point
Jacobian against autograd, DOF sets, limits and sign conventions."""
import math

import pytest
import pytorch_kinematics as pk
import torch

from torchtrack.body.kinematics import forward_kinematics, point_jacobian
from torchtrack.body.model import (DOF_INDEX, DOF_NAMES, DOF_SETS, GIRDLE_DOFS, JOINT_INDEX, JOINTS, LUMBAR_DOFS,
                                   NUM_DOFS, PART_INDEX, PART_NAMES, MODELS, BodyModel, DofSet, default_shape,
                                   initialization_model)
from torchtrack.body.urdf import to_urdf


def random_poses(model: BodyModel, B: int, seed: int) -> torch.Tensor:
    """B poses uniformly inside the limits; the root (no limits) within 2 m and a full turn."""
    gen = torch.Generator().manual_seed(seed)
    lo, hi = model.lower.double().clone(), model.upper.double().clone()
    lo[:3], hi[:3] = -2.0, 2.0
    lo[3:6], hi[3:6] = -math.pi, math.pi
    return (lo + (hi - lo) * torch.rand(B, NUM_DOFS, generator=gen, dtype=torch.float64)).to(model.dtype)


def _odd_shape():
    shape = default_shape(1.62)
    shape.update(thigh_length=0.41, upper_arm_length=0.27, shoulder_drop=0.03, hip_half_width=0.1)
    return shape


def test_fk_matches_pytorch_kinematics():
    model = BodyModel(_odd_shape(), dtype=torch.float64)
    chain = pk.build_chain_from_urdf(to_urdf(model).encode()).to(dtype=torch.float64)
    assert sorted(chain.get_joint_parameter_names()) == sorted(DOF_NAMES)
    pose = random_poses(model, 64, seed=0)
    links = chain.forward_kinematics({n: pose[:, i] for i, n in enumerate(DOF_NAMES)})
    kin = forward_kinematics(model, pose)
    for p, part in enumerate(PART_NAMES):
        joint = next(j for j in JOINTS if j.part == part)
        q = torch.tensor(model.rest_points[joint.at], dtype=torch.float64)
        translation = torch.eye(4, dtype=torch.float64)
        translation[:3, 3] = q
        ours = kin.motions[:, p] @ translation                            # (B, 4, 4)
        theirs = links[part].get_matrix()
        pos_err = (ours[:, :3, 3] - theirs[:, :3, 3]).norm(dim=-1).max()
        assert pos_err < 1e-5, f"{part}: link position differs by {float(pos_err):.2e} m"
        torch.testing.assert_close(ours[:, :3, :3], theirs[:, :3, :3], atol=1e-9, rtol=0)


def test_urdf_limits_and_names():
    model = BodyModel(dtype=torch.float64)
    chain = pk.build_chain_from_urdf(to_urdf(model).encode())
    lo, hi = chain.get_joint_limits()
    names = chain.get_joint_parameter_names()
    for n, a, b in zip(names, lo, hi):
        k = DOF_INDEX[n]
        if math.isfinite(float(model.lower[k])):
            assert a == pytest.approx(float(model.lower[k])) and b == pytest.approx(float(model.upper[k]))
        else:
            assert a <= -1e5 and b >= 1e5
    assert set(PART_NAMES) <= set(chain.get_link_names())


def test_batched_fk_equals_one_pose_at_a_time():
    model = BodyModel(dtype=torch.float64)
    pose = random_poses(model, 5, seed=1)
    kin = forward_kinematics(model, pose)
    for b in range(5):
        one = forward_kinematics(model, pose[b:b + 1])
        torch.testing.assert_close(one.frames[0], kin.frames[b])
        torch.testing.assert_close(one.joints[0], kin.joints[b])
        torch.testing.assert_close(one.twists[0], kin.twists[b])


def test_rest_pose_places_the_model_standing():
    model = BodyModel(dtype=torch.float64)
    kin = forward_kinematics(model, model.rest_pose(2))
    lift = torch.tensor([0.0, 0.0, model.shape["pelvis_height"]], dtype=torch.float64)
    torch.testing.assert_close(kin.joints, (model.rest_joints + lift).expand(2, -1, -1))
    eye = torch.eye(3, dtype=torch.float64).expand(2, len(PART_NAMES), 3, 3)
    torch.testing.assert_close(kin.motions[..., :3, :3], eye)
    assert 0.0 <= float(kin.joints[0, :, 2].min()) < 0.06    # the toes touch the floor
    assert float(kin.joints[0, JOINT_INDEX["l_hip"], 1]) > 0  # the subject's left is +y


@pytest.mark.parametrize("dof, joint, axis, sign", [
    ("l_hip_flex", "l_knee", 0, +1),       # flexion brings the thigh forward (+x)
    ("l_knee_flex", "l_ankle", 0, -1),     # knee flexion takes the ankle backward
    ("l_ankle_flex", "l_toe", 2, +1),      # ankle flexion lifts the toes
    ("l_hip_abd", "l_ankle", 1, +1),       # abduction away from the midline (left = +y)
    ("r_hip_abd", "r_ankle", 1, -1),
    ("l_shoulder_flex", "l_wrist", 0, +1),
    ("l_shoulder_abd", "l_wrist", 1, +1),
    ("r_shoulder_abd", "r_wrist", 1, -1),
    ("l_hip_rot", "l_toe", 1, -1),         # internal rotation turns the left toes towards -y
    ("r_hip_rot", "r_toe", 1, +1),
    ("neck_flex", "head", 0, +1),
])
def test_sign_conventions(dof, joint, axis, sign):
    model = BodyModel(dtype=torch.float64)
    pose = model.rest_pose(1)
    before = forward_kinematics(model, pose).joints[0, JOINT_INDEX[joint], axis]
    pose[0, DOF_INDEX[dof]] = 0.4
    after = forward_kinematics(model, pose).joints[0, JOINT_INDEX[joint], axis]
    assert sign * float(after - before) > 0.01


def test_point_jacobian_matches_autograd(dtype):
    model = BodyModel(_odd_shape(), dtype=dtype)
    pose = random_poses(model, 3, seed=2)
    kin = forward_kinematics(model, pose)
    J = point_jacobian(kin, model, kin.joints, model.joint_part)         # (B, 17, 3, 36)
    full = torch.autograd.functional.jacobian(lambda p: forward_kinematics(model, p).joints, pose)
    ref = torch.stack([full[b, :, :, b] for b in range(3)])              # (B, 17, 3, 36)
    tol = dict(atol=1e-4, rtol=1e-4) if dtype == torch.float32 else dict(atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(J, ref, **tol)
    # a DOF subset selects columns; per-batch part indices give the same as shared ones
    walk = DofSet.named("walk").indices
    torch.testing.assert_close(point_jacobian(kin, model, kin.joints, model.joint_part, walk), J[..., walk])
    torch.testing.assert_close(point_jacobian(kin, model, kin.joints, model.joint_part.expand(3, -1)), J)


def test_point_jacobian_of_surface_points_matches_finite_differences():
    """Points fixed on the parts (not only joints): moving with a part's motion."""
    model = BodyModel(dtype=torch.float64)
    pose = random_poses(model, 2, seed=3)
    gen = torch.Generator().manual_seed(4)
    parts = torch.arange(len(PART_NAMES)).repeat(3)
    local = torch.randn(len(parts), 3, generator=gen, dtype=torch.float64) * 0.1

    def world(p):
        m = forward_kinematics(model, p).frames[:, parts]                  # (B, N, 4, 4)
        return (m[..., :3, :3] @ local[..., None])[..., 0] + m[..., :3, 3]

    kin = forward_kinematics(model, pose)
    J = point_jacobian(kin, model, world(pose), parts)
    eps = 1e-6
    for k in range(NUM_DOFS):
        d = torch.zeros(NUM_DOFS, dtype=torch.float64)
        d[k] = eps
        fd = (world(pose + d) - world(pose - d)) / (2 * eps)
        torch.testing.assert_close(J[..., k], fd, atol=1e-7, rtol=1e-6, msg=f"DOF {DOF_NAMES[k]}")


def test_dof_sets_and_limits():
    walk = DofSet.named("walk")
    assert len(walk.indices) == 7 and len(walk.part_indices) == 7                  # the trunk is two parts
    assert set(walk.dofs) == {"tx", "ty", "tz", "l_hip_flex", "r_hip_flex", "l_knee_flex", "r_knee_flex"}
    full = DofSet.named("full", "articulated")
    assert full.indices == list(range(NUM_DOFS)) and full.part_indices == list(range(len(PART_NAMES)))
    with pytest.raises(ValueError):
        DofSet.named("dance")
    with pytest.raises(ValueError, match="body model"):
        DofSet.named("body", "stiff")


def test_only_the_bodies_that_bend_free_the_lumbar_and_clavicle_angles():
    """The paper's body: no DOF set frees the lumbar or clavicle angles (its torso and shoulders
    stay rigid); the bending body frees the lumbar angles with the trunk (``body``'s first
    stage) and in ``full``, the articulated body those and the clavicles with the arms
    (``body``'s second stage) and in ``full``, and nowhere else."""
    lumbar, girdle = set(LUMBAR_DOFS), set(GIRDLE_DOFS)
    for name in DOF_SETS:
        paper = DofSet.named(name, "paper")
        for model, free in (("paper", set()), ("bending", lumbar), ("articulated", lumbar | girdle)):
            dofs = DofSet.named(name, model)
            assert not (lumbar | girdle) - free & set(dofs.dofs), (name, model)
            assert (free <= set(dofs.dofs)) == (name in ("body", "full") or not free), (name, model)
            assert set(dofs.dofs) - free == set(paper.dofs) and dofs.parts == paper.parts, (name, model)
    for model in ("bending", "articulated"):
        trunk, ends = DofSet.named("body", model).stages
        assert lumbar <= set(trunk.dofs) and not lumbar & set(ends.dofs) and not girdle & set(trunk.dofs)
    assert girdle <= set(DofSet.named("body", "articulated").stages[1].dofs)
    # the articulated body is initialized with its clavicles at rest, as the bending body
    assert [initialization_model(m) for m in MODELS] == ["paper", "bending", "bending"]
    assert DofSet.named("full").indices == [i for i, n in enumerate(DOF_NAMES) if n not in lumbar | girdle]


def test_the_two_trunk_parts_are_the_paper_torso_cut_in_two():
    """Pelvis and chest: one frustum cut at the lumbar joint, so that with the lumbar angles at 0
    their union is the paper's torso (girth continuous at the cut, the same cone above and below)."""
    model = BodyModel(_odd_shape(), dtype=torch.float64)
    s = model.shape
    (h0, a0, b0, m0), (h1, a1, b1, m1) = model.part_params[[PART_INDEX["pelvis"], PART_INDEX["chest"]]].tolist()
    z0 = float(model.rest_frames[PART_INDEX["pelvis"], 2, 3])
    z1 = float(model.rest_frames[PART_INDEX["chest"], 2, 3])
    assert z0 + h0 == pytest.approx(z1) == pytest.approx(model.rest_points["lumbar"][2])
    assert (a1, b1) == pytest.approx((a0 * m0, b0 * m0))                         # continuous girth at the cut
    assert (a0, b0) == pytest.approx((s["torso_a"], s["torso_b"]))
    assert z1 + h1 == pytest.approx(s["torso_length"] + s["torso_top"])          # the top above the neck
    assert (m1 - 1) / h1 * m0 == pytest.approx((m0 - 1) / h0)                   # one cone: the same taper
    # the paper's torso widened from torso_a at its bottom to torso_m times that at the neck
    neck = s["torso_length"]
    assert m0 * (1 + (m1 - 1) * (neck - z1) / h1) == pytest.approx(s["torso_m"])


def test_directional_jacobian_matches_autograd(dtype):
    """a . d(x)/d(theta) for points fixed on the parts and arbitrary directions a, against
    autograd of the points' world positions (not against point_jacobian, which shares its twists)."""
    from torchtrack.body.kinematics import directional_jacobian
    model = BodyModel(_odd_shape(), dtype=dtype)
    pose = random_poses(model, 2, seed=5)
    gen = torch.Generator().manual_seed(6)
    parts = torch.arange(14).repeat(2)
    local = (torch.randn(len(parts), 3, generator=gen, dtype=torch.float64) * 0.1).to(dtype)
    dirs = torch.randn(2, len(parts), 3, generator=gen, dtype=torch.float64).to(dtype)

    def world(p):                                                          # (B, N, 3)
        m = forward_kinematics(model, p).frames[:, parts]
        return (m[..., :3, :3] @ local[..., None])[..., 0] + m[..., :3, 3]

    kin = forward_kinematics(model, pose)
    dofs = DofSet.named("full").indices[::2]                               # a subset, out of the identity order
    rows = directional_jacobian(kin, model, world(pose), dirs, parts, dofs)   # (B, N, D)
    full = torch.autograd.functional.jacobian(world, pose)                 # (B, N, 3, B, 36)
    ref = torch.stack([torch.einsum("nc,ncd->nd", dirs[b], full[b, :, :, b][..., dofs]) for b in range(2)])
    tol = dict(atol=1e-4, rtol=1e-4) if dtype == torch.float32 else dict(atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(rows, ref, **tol)
    assert float(ref[..., 3:].abs().max()) > 0.1                          # rotations contribute


def test_forward_kinematics_names_a_badly_shaped_pose():
    with pytest.raises(ValueError, match=r"^pose: expected shape \('B', 36\), got \(2, 5\)$"):
        forward_kinematics(BodyModel(), torch.zeros(2, 5))
