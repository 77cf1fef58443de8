"""Forearms and hands of their own in the shape fit (torchtrack.body.shape: ARM_DETAIL,
arm_clearance, clearest_frames)."""
import math

import pytest
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, BodyModel, DofSet, default_shape
from torchtrack.body.shape import ARM_DETAIL, SHAPE_NAMES, apply_shape, arm_clearance, clearest_frames, parameters_for


def test_the_forearm_and_hand_factors_are_fitted_only_when_asked_for():
    full = DofSet.named("full").part_indices
    plain = {SHAPE_NAMES[i] for i in parameters_for(full, girths=True)}
    detail = {SHAPE_NAMES[i] for i in parameters_for(full, girths=True, arms=True)}
    assert not plain & ARM_DETAIL and detail - plain == ARM_DETAIL
    legs = {SHAPE_NAMES[i] for i in parameters_for(DofSet.named("gait").part_indices, girths=True, arms=True)}
    assert not legs & ARM_DETAIL                                          # no arms tracked: no arm factors


def test_the_forearm_and_hand_factors_scale_their_own_segments():
    base = default_shape(1.75)
    idx = [SHAPE_NAMES.index(n) for n in ("forearm_ratio", "forearm_girth", "hand_girth")]
    shape = apply_shape(base, torch.tensor([math.log(1.1), math.log(0.9), math.log(1.2)]), idx)
    assert shape["upper_arm_length"] == pytest.approx(base["upper_arm_length"] * 1.1)
    assert shape["lower_arm_length"] == pytest.approx(base["lower_arm_length"] / 1.1)
    assert shape["lower_arm_a"] == pytest.approx(base["lower_arm_a"] * 0.9)
    assert shape["upper_arm_a"] == pytest.approx(base["upper_arm_a"])     # the upper arm's girth is arm_girth's
    for key in ("hand_a", "hand_b"):
        assert shape[key] == pytest.approx(base[key] * 1.2), key
    assert shape["hand_length"] == pytest.approx(base["hand_length"])     # no factor trades it for the forearm's
    assert shape["height"] == pytest.approx(base["height"])               # the legs set the height


def test_no_arm_factor_moves_the_hands_length_off_the_height():
    """Silhouettes show forearm and hand as one limb: a longer forearm with a shorter hand
    outlines it alike and puts the wrist down the arm. So the hand's length follows the height
    the legs imply whatever the arm factors, and only the forearm's length is fitted."""
    base = default_shape(1.75)
    names = ("leg_length", "arm_length", "forearm_ratio", "forearm_girth", "hand_girth")
    idx = [SHAPE_NAMES.index(n) for n in names]
    shape = apply_shape(base, torch.tensor([math.log(1.1), math.log(1.2), math.log(0.8), 0.0, math.log(0.8)]), idx)
    assert shape["height"] == pytest.approx(base["height"] * 1.1)
    assert shape["hand_length"] == pytest.approx(base["hand_length"] * 1.1)
    assert shape["lower_arm_length"] == pytest.approx(base["lower_arm_length"] * 1.2 / 0.8)


def test_arms_raised_or_swung_are_clearer_of_the_trunk_than_hanging_ones(make_cameras):
    """Front and side views: arms hanging at the sides cover the trunk's outline in the side
    view and lie at its edge in the front one; raised sideways they are clear in the front view,
    swung forwards in the side view."""
    cams = make_cameras((0.0, 90.0))
    model = BodyModel(dtype=torch.float64)
    pose = model.rest_pose(3)
    for s in "lr":
        pose[1, DOF_INDEX[f"{s}_shoulder_abd"]] = 1.4
        pose[2, DOF_INDEX[f"{s}_shoulder_flex"]] = 1.0
    clear = arm_clearance(forward_kinematics(model, pose).joints, cams, model.shape["torso_b"])
    assert clear.shape == (3,)
    assert float(clear[0]) < 0.3 and float(clear[1]) > 1.0 and float(clear[2]) > float(clear[0]) + 0.3


def test_clearest_frames_adds_the_clearest_apart_from_the_chosen():
    clearance = torch.tensor([0.0, 0.1, 2.0, 1.9, 0.0, 1.5, float("nan"), 0.2, 0.0, 0.0])
    assert clearest_frames(clearance, 2, [0, 9]) == [0, 3, 9]     # 2 is too near 0, 5 to 3, 7 to 9, 1 to 0
    assert clearest_frames(clearance, 2, [0, 9], apart=1) == [0, 2, 3, 9]
    assert clearest_frames(torch.zeros(10), 2, [0, 9]) == [0, 9]          # no frame clears the arms
