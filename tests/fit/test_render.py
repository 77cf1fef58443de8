"""Model silhouettes and the silhouette error E_S."""
import numpy as np
import pytest
import torch

from torchtrack.body.fit import pose_from_joints, shape_from_joints
from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, JOINT_INDEX, PART_NAMES, BodyModel, default_shape, NUM_DOFS
from torchtrack.fit.render import render_silhouettes, silhouette_error

ALL = list(range(len(PART_NAMES)))


def _pose(model, B=1):
    pose = model.rest_pose(B)
    pose[:, DOF_INDEX["l_hip_flex"]] = 0.4
    pose[:, DOF_INDEX["r_knee_flex"]] = 0.5
    pose[:, DOF_INDEX["l_shoulder_abd"]] = 0.3
    return pose


@pytest.fixture
def cams(make_cameras, dtype):
    # two side views (along -y and +y), an oblique and a frontal one; 100 px per metre
    return make_cameras(azimuths_deg=(90.0, -90.0, 30.0, 0.0), focal=400.0, size=(240, 320),
                        dist=(-0.1, 0.01, 0.0, 0.0, 0.0), dtype=dtype)


def test_own_rendering_scores_zero(cams, dtype):
    model = BodyModel(dtype=dtype)
    pose = _pose(model)
    masks = render_silhouettes(model, pose, cams, ALL)
    assert masks.shape == (1, 4, 240, 320) and masks.dtype == torch.uint8
    assert set(masks.unique().tolist()) == {0, 1}
    area = masks.flatten(2).sum(-1).double()
    assert bool((area > 500).all() and (area < 0.2 * 240 * 320).all())
    es = silhouette_error(masks, masks[0])
    assert es.shape == (1, 4) and es.dtype == torch.float64
    assert float(es.abs().max()) == 0.0
    # E_S counts the XOR over the observed area: 40 pixels of view 0 dropped from the observed
    # silhouette and 60 added outside it in view 2 cost 40 / (area - 40) and 60 / (area + 60)
    observed = masks[0].clone()
    ys, xs = torch.nonzero(observed[0], as_tuple=True)
    observed[0, ys[:40], xs[:40]] = 0
    ys, xs = torch.nonzero(observed[2] == 0, as_tuple=True)
    observed[2, ys[:60], xs[:60]] = 1
    es = silhouette_error(masks, observed)[0]
    assert float(es[0]) == pytest.approx(40 / (float(area[0, 0]) - 40))
    assert float(es[2]) == pytest.approx(60 / (float(area[0, 2]) + 60))
    assert float(es[1]) == 0.0 and float(es[3]) == 0.0


def test_shifted_pose_scores_worse(cams, dtype):
    model = BodyModel(dtype=dtype)
    pose = _pose(model)
    observed = render_silhouettes(model, pose, cams, ALL)[0]
    up = pose.clone()
    up[0, DOF_INDEX["tz"]] += 0.05
    assert bool((silhouette_error(render_silhouettes(model, up, cams, ALL), observed) > 0.05).all())
    forward = pose.clone()
    forward[0, DOF_INDEX["tx"]] += 0.05
    es = silhouette_error(render_silhouettes(model, forward, cams, ALL), observed)[0]
    assert bool((es[:3] > 0.05).all())           # across the side and oblique views
    assert float(es[3]) < float(es[:2].min())    # the frontal view barely sees a step towards it


def test_rendering_is_where_the_model_projects(cams):
    model = BodyModel(dtype=cams.K.dtype)
    pose = _pose(model)
    masks = render_silhouettes(model, pose, cams, ALL)[0]
    joints = forward_kinematics(model, pose).joints[0]
    uv = cams.project(joints[None]).round().long()                         # (V, 17, 2)
    for name in ("pelvis", "l_knee", "r_knee", "neck", "head"):
        for v in range(len(cams)):
            u, w = uv[v, JOINT_INDEX[name]].tolist()
            assert masks[v, w, u] == 1, f"{name} is not inside the silhouette in view {v}"
    # the silhouette spans the body's height: from the head's top to the soles (~1.75 m = 175 px)
    rows = masks[0].any(-1).nonzero()[:, 0]
    assert 160 < int(rows.max() - rows.min()) < 190


def test_batch_equals_one_at_a_time(cams):
    model = BodyModel(dtype=cams.K.dtype)
    pose = _pose(model, 3)
    pose[1, DOF_INDEX["tx"]] = 0.3
    pose[2, DOF_INDEX["rz"]] = 1.0
    pose[2, DOF_INDEX["r_elbow_flex"]] = 1.2
    batch = render_silhouettes(model, pose, cams, ALL)
    for b in range(3):
        assert torch.equal(batch[b], render_silhouettes(model, pose[b:b + 1], cams, ALL)[0])
    assert not torch.equal(batch[0], batch[1]) and not torch.equal(batch[0], batch[2])
    # a part subset renders a subset of the pixels
    legs = [PART_NAMES.index(p) for p in ("l_thigh", "r_thigh", "l_calf", "r_calf")]
    sub = render_silhouettes(model, pose, cams, legs)
    assert bool((sub <= batch).all()) and int(sub.sum()) < int(batch.sum())
    # at another size
    assert render_silhouettes(model, pose[:1], cams.scaled(0.5), ALL, size=(120, 160)).shape == (1, 4, 120, 160)


def test_silhouette_error_by_hand():
    observed = torch.tensor([[[1, 1], [0, 0]], [[0, 0], [0, 0]]], dtype=torch.uint8)   # (V=2, 2, 2)
    model = torch.tensor([[[[1, 0], [1, 0]], [[1, 1], [1, 0]]],
                          [[[1, 1], [0, 0]], [[0, 0], [0, 0]]]], dtype=torch.uint8)    # (B=2, V=2, 2, 2)
    es = silhouette_error(model, observed)
    # view 0: XOR of {(0,0),(0,1)} and {(0,0),(1,0)} is 2 pixels over an area of 2;
    # view 1: empty observation, the model's 3 pixels count over one pixel
    torch.testing.assert_close(es, torch.tensor([[1.0, 3.0], [0.0, 0.0]], dtype=torch.float64))


def test_dev_walk1_ground_truth_pose_fits(dev_seq):
    gt = dev_seq.groundtruth[0]
    model = BodyModel(shape_from_joints(gt), dtype=torch.float64)
    pose = pose_from_joints(model, gt[None].double())
    cams = dev_seq.cameras.to(dtype=torch.float64)
    masks = render_silhouettes(model, pose, cams, ALL)
    es = silhouette_error(masks, dev_seq.masks(0))[0]
    for view, e in zip(dev_seq.views, es.tolist()):
        assert e < 0.35, f"E_S {e:.1%} in view {view}"
    # a pose 20 cm off is clearly worse everywhere
    off = pose.clone()
    off[0, DOF_INDEX["ty"]] += 0.14
    off[0, DOF_INDEX["tx"]] += 0.14
    assert bool((silhouette_error(render_silhouettes(model, off, cams, ALL), dev_seq.masks(0))[0] > es).all())


def test_error_at_equals_rendered_masks_xor(cams, dtype):
    """silhouette_error_at (drawn box by box, never holding B masks) equals rendering the
    masks and xor-ing them, at full size and at a pyramid level, for batched sequences too."""
    from torchtrack.fit.render import silhouette_error_at
    from torchtrack.geometry.pyramid import mask_pyramid
    model = BodyModel(dtype=dtype)
    g = torch.Generator().manual_seed(1)
    pose = model.rest_pose(6)
    pose[:, :3] += torch.randn(6, 3, generator=g, dtype=dtype) * 0.3
    pose[:, 3:] += torch.randn(6, NUM_DOFS - 3, generator=g, dtype=dtype) * 0.2
    pose[5, 0] = 50.0                                                       # out of every view
    observed = render_silhouettes(model, pose[:2] + 0.02, cams, ALL)          # (2, V, H, W): two sequences
    ref = torch.cat([silhouette_error(render_silhouettes(model, pose[3 * s:3 * s + 3], cams, ALL), observed[s])
                     for s in range(2)])
    assert torch.equal(silhouette_error_at(model, pose, cams, ALL, observed), ref)
    half = mask_pyramid(observed[0], [0.5])[0] > 0.5
    ref_half = silhouette_error(render_silhouettes(model, pose, cams.scaled(0.5), ALL, size=half.shape[-2:]), half)
    assert torch.equal(silhouette_error_at(model, pose, cams, ALL, observed[0], 0.5), ref_half)


def test_product_of_leg_alternatives_equals_scoring_every_pose(cams, dtype):
    """silhouette_error_product (each leg drawn once per alternative) gives exactly the E_S of
    every combined pose, at full size and at a pyramid level, for one, two and three groups; a part
    moved by two groups is refused."""
    import itertools

    from torchtrack.fit.render import silhouette_error_at, silhouette_error_product
    model = BodyModel(dtype=dtype)
    g = torch.Generator().manual_seed(2)
    base = model.rest_pose(1)[0]
    base[3:] += torch.randn(NUM_DOFS - 3, generator=g, dtype=dtype) * 0.1
    observed = render_silhouettes(model, (base + 0.03)[None], cams, ALL)[0]
    left = [DOF_INDEX["l_hip_flex"], DOF_INDEX["l_knee_flex"]]
    right = [DOF_INDEX["r_hip_flex"], DOF_INDEX["r_knee_flex"], DOF_INDEX["r_ankle_flex"]]
    lv = torch.tensor(list(itertools.product((-0.4, 0.1, 0.5), (0.1, 0.8))), dtype=dtype)          # (6, 2)
    rv = torch.tensor([(0.2, 0.3, 0.0), (-0.3, 1.0, 0.2)], dtype=dtype)                           # (2, 3)
    poses = base.repeat(12, 1)
    poses[:, left] = lv.repeat_interleave(2, 0)
    poses[:, right] = rv.repeat(6, 1)
    for factor in (1.0, 0.5):
        ref = silhouette_error_at(model, poses, cams, ALL, observed, factor).reshape(6, 2, -1)
        got = silhouette_error_product(model, base, [(left, lv), (right, rv)], cams, ALL, observed, factor)
        assert got.shape == ref.shape
        assert torch.equal(got, ref)
        assert float(ref.std()) > 0.01                      # the alternatives do differ
    arm = [DOF_INDEX["l_shoulder_flex"], DOF_INDEX["l_elbow_flex"]]
    av = torch.tensor([(0.0, 0.2), (0.9, 1.4), (-0.5, 0.0)], dtype=dtype)                          # (3, 2)
    three = poses.repeat_interleave(3, 0)                                 # (left, right, arm) order
    three[:, arm] = av.repeat(12, 1)
    ref = silhouette_error_at(model, three, cams, ALL, observed).reshape(6, 2, 3, -1)
    assert torch.equal(silhouette_error_product(model, base, [(left, lv), (right, rv), (arm, av)], cams, ALL,
                                                observed), ref)
    one = base.repeat(6, 1)
    one[:, left] = lv
    assert torch.equal(silhouette_error_product(model, base, [(left, lv)], cams, ALL, observed),
                       silhouette_error_at(model, one, cams, ALL, observed))
    with pytest.raises(ValueError, match="two groups"):
        silhouette_error_product(model, base, [(left, lv), ([DOF_INDEX["l_knee_flex"]], lv[:, :1])], cams, ALL,
                                 observed)


def test_torso_reaches_above_the_neck_and_keeps_its_outline_below():
    """``torso_top``: the trunk's upper frustum (the chest) ends that far above the neck joint,
    widening at the rate of one ending at the neck (same outline below it); a body saved
    without the key (older tracks) ends at the neck as before."""
    shape = default_shape(1.75)
    old = {k: v for k, v in shape.items() if k != "torso_top"}
    new, before = BodyModel(shape, dtype=torch.float64), BodyModel(old, dtype=torch.float64)
    t = PART_NAMES.index("chest")
    (h, a, b, m), (h0, a0, b0, m0) = new.part_params[t].tolist(), before.part_params[t].tolist()
    assert shape["torso_top"] > 0.03 and h == pytest.approx(h0 + shape["torso_top"])
    assert (a, b) == (a0, b0) and b0 * m0 == pytest.approx(shape["torso_b"] * shape["torso_m"])
    assert b * (1 + (m - 1) * h0 / h) == pytest.approx(b0 * m0)             # the same width at the neck
    kin = forward_kinematics(new, new.rest_pose(1))
    neck = kin.joints[0, JOINT_INDEX["neck"], 2]
    top = kin.frames[0, t, 2, 3] + h                                          # the shape frame's z is up
    assert float(top - neck) == pytest.approx(shape["torso_top"])


def test_shoulders_and_hands_explain_dev_walk1_better(dev_seq):
    """At the ground-truth poses (model sized from the joints) the independent renderer's
    silhouettes are explained better in every view by the torso reaching above the neck joint
    (``torso_top``) and by hands of 0.063 H rather than 0.09 H (relaxed, fingers curled)."""
    frames = [0, 60, 120]
    joints = dev_seq.groundtruth[frames].double()
    shape = shape_from_joints(dev_seq.groundtruth[0])
    no_top = {k: v for k, v in shape.items() if k != "torso_top"}
    long_hands = dict(shape, hand_length=shape["hand_length"] * 0.09 / 0.063)
    cams = dev_seq.cameras.to(dtype=torch.float64)
    es = []
    for s in (shape, no_top, long_hands):
        model = BodyModel(s, dtype=torch.float64)
        pose = pose_from_joints(model, joints)
        es.append(torch.stack([silhouette_error(render_silhouettes(model, pose[i:i + 1], cams, ALL),
                                                dev_seq.masks(f))[0] for i, f in enumerate(frames)]).mean(0))
    assert bool((es[0] < es[1]).all()) and bool((es[0] < es[2]).all()), es


def test_the_trunk_is_drawn_as_the_papers_torso_straight_and_as_its_parts_bent(cams):
    """Lumbar angles 0: the trunk is the one hull of the pelvis's lower and the chest's upper end
    (the paper's torso, pixel for pixel). Bent: it holds both parts' own outlines, and that hull
    besides (the bend's inner wedge)."""
    from torchtrack.fit import render
    from torchtrack.fit.contour import outline_points
    model = BodyModel(dtype=torch.float64)
    cams = cams.to(dtype=torch.float64)
    pelvis, chest = PART_NAMES.index("pelvis"), PART_NAMES.index("chest")
    pose = _pose(model)
    pose[0, DOF_INDEX["ry"]] = 0.3
    uv = outline_points(model, forward_kinematics(model, pose), cams, [pelvis, chest])       # (1, V, 2, 48, 2)
    whole = torch.cat([uv[0, :, 0, :24], uv[0, :, 1, 24:]], -2)                              # (V, 48, 2)
    pts = np.round(whole.numpy() * 16).astype(np.int32)[:, None]                             # (V, 1, 48, 2)
    H, W = (int(x) for x in cams.sizes[0])
    layers = np.zeros((len(cams), 1 if render._exact() else 4, H, W), np.uint8)
    render._draw(layers, pts, (0, 0))
    straight = render_silhouettes(model, pose, cams, [pelvis, chest])[0].numpy()
    assert straight.sum() > 1000 and np.array_equal(straight, np.bitwise_and.reduce(layers, axis=1))
    pose[0, DOF_INDEX["lumbar_flex"]] = 0.6
    bent = render_silhouettes(model, pose, cams, [pelvis, chest])[0].numpy()
    own = [render_silhouettes(model, pose, cams, [p])[0].numpy() for p in (pelvis, chest)]
    assert all(bool((o <= bent).all()) for o in own)
    assert int((bent & ~(own[0] | own[1])).sum()) > 20                                      # the inner wedge
