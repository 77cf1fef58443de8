"""Forearms and hands of their own in the shape fit (torchtrack.body.shape: ARM_DETAIL)."""
import math

import pytest
import torch

from torchtrack.body.model import DofSet, default_shape
from torchtrack.body.shape import ARM_DETAIL, SHAPE_NAMES, apply_shape, parameters_for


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
