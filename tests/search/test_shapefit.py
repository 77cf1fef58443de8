"""Body dimensions from the silhouettes (torchtrack.body.shape, torchtrack.search.shapefit,
torchtrack.search.init.fit_body)."""
import math

import pytest
import torch

import torchtrack.search.init as init_module
from torchtrack.body.fit import shape_from_joints
from torchtrack.body.kinematics import forward_kinematics, sole_points
from torchtrack.body.model import DOF_INDEX, JOINT_INDEX, BodyModel, DofSet, default_shape
from torchtrack.body.shape import ARM_DETAIL, SHAPE_NAMES, apply_shape, drop_shoulders, parameters_for, split_legs
from torchtrack.fit.contour import occluding_contours
from torchtrack.fit.tracker import Tracker, TrackerConfig
from torchtrack.io.sequence import Sequence
from torchtrack.search.init import FIT_WORSE, automatic, fit_bodies, fit_body, from_groundtruth, split_start
from torchtrack.search.shapefit import ShapeFit, _shape_rows, select_frames
from torchtrack.synth.synthesize import synthesize

VIEWS = ["vr03", "vr05", "vr07", "vr13"]


def test_apply_shape_scales_the_named_keys_and_the_girths_follow_the_legs():
    base = default_shape(1.75)
    idx = [SHAPE_NAMES.index("leg_length"), SHAPE_NAMES.index("thigh_calf_ratio")]
    s = torch.tensor([math.log(1.1), math.log(1.05)])
    shape = apply_shape(base, s, idx)
    assert shape["thigh_length"] == pytest.approx(base["thigh_length"] * 1.1 * 1.05)
    assert shape["calf_length"] == pytest.approx(base["calf_length"] * 1.1 / 1.05)
    ratio = shape["height"] / base["height"]
    assert ratio > 1.05
    assert shape["thigh_a"] == pytest.approx(base["thigh_a"] * ratio)
    assert shape["ankle_height"] == pytest.approx(base["ankle_height"] * ratio)
    assert shape["torso_length"] == base["torso_length"]
    assert apply_shape(base, torch.zeros(2), idx) == pytest.approx(base)


def test_split_legs_keeps_the_head_top_girths_and_arms_and_its_height_is_the_legs():
    base = default_shape(1.75)
    top = lambda m: float(forward_kinematics(m, m.rest_pose()).joints[0, 10, 2]) + m.shape["head_c"]   # head
    for factor in (0.96, 1.04):
        shape = split_legs(base, factor)
        assert shape["thigh_length"] == pytest.approx(factor * base["thigh_length"])
        assert shape["calf_length"] == pytest.approx(factor * base["calf_length"])
        assert (shape["torso_length"] < base["torso_length"]) == (factor > 1)
        shrink = shape["torso_length"] / base["torso_length"]
        assert shape["neck_to_head"] / base["neck_to_head"] == pytest.approx(shrink)
        assert top(BodyModel(shape)) == pytest.approx(top(BodyModel(base)), abs=1e-6)
        assert shape["height"] == pytest.approx(factor * 1.75)
        for key in ("thigh_a", "torso_b", "head_c", "upper_arm_length", "ankle_height", "shoulder_half_width"):
            assert shape[key] == base[key], key
        assert apply_shape(shape, torch.zeros(2), [0, 1]) == pytest.approx(shape)   # s = 0 is that body


def test_dropped_shoulders_hang_the_arms_lower_by_as_much_and_move_nothing_else():
    base, dropped = BodyModel(default_shape(1.75)), BodyModel(drop_shoulders(default_shape(1.75), 0.03))
    lower = base.rest_joints[:, 2] - dropped.rest_joints[:, 2]
    arm = [JOINT_INDEX[f"{s}_{j}"] for s in "lr" for j in ("shoulder", "elbow", "wrist")]
    assert torch.allclose(lower[arm], torch.full((6,), 0.03 * 1.75), atol=1e-6)
    assert float(lower[[i for i in range(len(lower)) if i not in arm]].abs().max()) == 0
    assert torch.equal(base.part_params, dropped.part_params)


def test_parameters_for_the_parts_tracked():
    legs_only = [SHAPE_NAMES[i] for i in parameters_for(DofSet.named("gait").part_indices)]
    assert "leg_length" in legs_only and "arm_length" not in legs_only and "torso_girth" not in legs_only
    full = [SHAPE_NAMES[i] for i in parameters_for(DofSet.named("full").part_indices, girths=True)]
    assert "arm_length" in full and "torso_girth" in full


def test_select_frames_spreads_over_the_window():
    assert select_frames(30, 6) == [0, 6, 12, 17, 23, 29]
    assert select_frames(4, 6) == [0, 1, 2, 3]
    assert select_frames(1, 6) == [0]


def test_soles_rest_on_the_floor_when_standing():
    m = BodyModel(default_shape(1.8))
    z = sole_points(m, forward_kinematics(m, m.rest_pose()))[0, :, 2]
    assert float(z.abs().max()) < 0.012


def test_shape_rows_match_a_direct_difference(make_cameras):
    """The finite-difference shape column is how far each sample moves along its normal."""
    cams = make_cameras(dtype=torch.float64)
    base = default_shape(1.75)
    model = BodyModel(base, dtype=torch.float64)
    pose = model.rest_pose(2)
    pose[1, 3 + 2] = 0.2
    idx = [SHAPE_NAMES.index("leg_length")]
    tracker = Tracker(model, cams, TrackerConfig(dof="gait"), pose[0, :3])
    level = tracker.levels[-1]
    c = occluding_contours(model, forward_kinematics(model, pose), level.cams, level.samples)
    rows, zrows = _shape_rows(base, torch.zeros(1, dtype=torch.float64), idx, model, pose, level, c.normals)
    big = BodyModel(apply_shape(base, torch.tensor([0.05]), idx), dtype=torch.float64)
    moved = occluding_contours(big, forward_kinematics(big, pose), level.cams, level.samples, normals=False).uv
    along = ((moved - c.uv) * c.normals).sum(-1).flatten(1)
    ok = torch.isfinite(along) & c.valid.flatten(1)
    assert torch.allclose((rows[..., 0] * 0.05)[ok], along[ok], atol=0.05 * float(along[ok].abs().max()))
    leg = base["thigh_length"] + base["calf_length"] + base["ankle_height"]   # at rest, all of it below the hip
    assert torch.allclose(zrows[0, :, 0], torch.full((4,), -leg, dtype=torch.float64), atol=0.015)


def test_shape_rows_of_a_factor_move_only_its_parts_and_a_factor_at_its_bound_none(make_cameras):
    """A head factor's column is zero on every leg sample (only the parts a factor changes are
    evaluated again) and equals the difference of whole contours; a factor at its bound moves
    nothing: its column is zero, without error."""
    from torchtrack.body.model import PART_INDEX
    from torchtrack.body.shape import BOUND
    cams = make_cameras(dtype=torch.float64)
    base = default_shape(1.75)
    idx = [SHAPE_NAMES.index("head_size"), SHAPE_NAMES.index("calf_girth")]
    s = torch.tensor([0.0, BOUND], dtype=torch.float64)                 # the calf girth at its bound
    model = BodyModel(apply_shape(base, s, idx), dtype=torch.float64)
    pose = model.rest_pose(1)
    tracker = Tracker(model, cams, TrackerConfig(dof="body"), pose[0, :3])
    level = tracker.levels[-1]
    c = occluding_contours(model, forward_kinematics(model, pose), level.cams, level.samples)
    rows, _ = _shape_rows(base, s, idx, model, pose, level, c.normals)
    head = (level.samples.part == PART_INDEX["head"]).repeat(len(cams))   # (V N,)
    finite = torch.isfinite(rows[0, :, 0])
    assert bool((rows[0, ~head, 0] == 0).all()) and float(rows[0, head & finite, 0].abs().max()) > 1
    sj = s.clone()
    sj[0] += 1e-2
    bigger = BodyModel(apply_shape(base, sj, idx), dtype=torch.float64)
    uv = occluding_contours(bigger, forward_kinematics(bigger, pose), level.cams, level.samples, normals=False).uv
    whole = ((uv - c.uv) * c.normals).sum(-1).flatten(1)[0] / 1e-2
    assert torch.allclose(rows[0, finite, 0], whole[finite], atol=1e-6)
    assert bool((rows[0, :, 1] == 0).all())


@pytest.fixture(scope="module")
def long_legged(tmp_path_factory):
    """A walk of a long-legged, short-torso body unlike the anthropometric one."""
    return Sequence.open(synthesize(tmp_path_factory.mktemp("long"), frames=30, views=VIEWS, noise=1.0, seed=3,
                                    build="long-legged"))


def test_fitted_lengths_come_within_3_cm_of_the_truth(long_legged):
    seq = long_legged
    cams, cfg = seq.cameras.select(VIEWS), TrackerConfig()
    frame_masks = lambda i: seq.masks(i, VIEWS)
    start = automatic(cams, frame_masks(0), cfg, frame_masks=frame_masks, num_frames=seq.num_frames)  # as `track` does
    fitted = fit_body(start, cams, frame_masks, seq.num_frames, cfg)
    truth = shape_from_joints(seq.groundtruth)
    for key in ("thigh_length", "calf_length", "torso_length"):
        assert abs(fitted.model.shape[key] - truth[key]) < 0.03, key
    before = sum(abs(start.model.shape[k] - truth[k]) for k in ("thigh_length", "calf_length", "torso_length"))
    after = sum(abs(fitted.model.shape[k] - truth[k]) for k in ("thigh_length", "calf_length", "torso_length"))
    assert after < 0.5 * before          # measured: 9.5 -> 3.1 cm summed over the three
    assert set(fitted.body_factors) >= {"leg_length", "torso_length"}
    assert fitted.es <= start.es + FIT_WORSE


def test_bodies_fitted_from_other_splits_find_a_long_legged_body_the_start_misses(long_legged):
    """From the anthropometric split the fit leaves a long-legged body's legs short; fitted from
    longer legs too, the body whose fitted frames are explained best is the longer-legged one."""
    seq = long_legged
    cams, cfg = seq.cameras.select(VIEWS), TrackerConfig()
    frame_masks = lambda i: seq.masks(i, VIEWS)
    start = automatic(cams, frame_masks(0), cfg, frame_masks=frame_masks, num_frames=seq.num_frames)
    truth = shape_from_joints(seq.groundtruth)
    legs = lambda s: s["thigh_length"] + s["calf_length"]
    one = fit_body(start, cams, frame_masks, seq.num_frames, cfg)
    best = fit_bodies(start, cams, frame_masks, seq.num_frames, cfg)
    assert legs(one.model.shape) < legs(truth) - 0.015                # measured: 2.0 cm short
    assert abs(legs(best.model.shape) - legs(truth)) < 0.6 * (legs(truth) - legs(one.model.shape))   # 0.9 cm
    assert best.frames_es < one.frames_es
    moved = split_start(start, 1.04)
    assert float(moved.pose[0, DOF_INDEX["tz"]] - start.pose[0, DOF_INDEX["tz"]]) == pytest.approx(
        moved.model.shape["pelvis_height"] - start.model.shape["pelvis_height"])


def test_a_body_fit_that_explains_frame_0_worse_is_rejected(long_legged, monkeypatch):
    """A fit whose poses come out tipped over (as one did with two views and the feet tracked)
    explains frame 0 far worse than the start: fit_body hands back the start unchanged."""
    seq = long_legged
    cams, cfg = seq.cameras.select(VIEWS), TrackerConfig()
    start = automatic(cams, seq.masks(0, VIEWS), cfg)

    def tipped(base, cams, masks, poses, *args, **kwargs):
        poses = poses.clone()
        poses[:, DOF_INDEX["ry"]] += 2.3
        return ShapeFit(dict(base), {"leg_length": 1.0}, poses)

    monkeypatch.setattr(init_module, "fit_shape", tipped)
    assert fit_body(start, cams, lambda i: seq.masks(i, VIEWS), 5, cfg) is start


def test_the_articulated_body_fit_adds_arm_factors_on_the_same_frames(long_legged, monkeypatch):
    """``--model articulated``: the body fit frees the forearm and hand factors and fits them
    with the same evenly spread frames, its clavicles at rest (it runs as the bending body);
    the paper's body fits no arm factors."""
    seq = long_legged
    cams = seq.cameras.select(VIEWS)
    seen = {}

    def recording(base, cams, masks, poses, config, indices, *args, **kwargs):
        seen[body_model] = (len(masks), {SHAPE_NAMES[i] for i in indices}, config.body_model)
        return ShapeFit(dict(base), {}, poses)

    monkeypatch.setattr(init_module, "fit_shape", recording)
    for body_model in ("paper", "articulated"):
        cfg = TrackerConfig(body_model=body_model)
        start = from_groundtruth(seq.groundtruth[0])
        fit_body(start, cams, lambda i: seq.masks(i, VIEWS), seq.num_frames, cfg, first=30, frames=4)
    assert seen["paper"][0] == 4 and not seen["paper"][1] & ARM_DETAIL and seen["paper"][2] == "paper"
    assert seen["articulated"][0] == 4 and seen["articulated"][1] >= ARM_DETAIL
    assert seen["articulated"][2] == "bending"
