"""Initialization in any posture (``search.posture``): the widened scoring, the search's level,
and postures the standing search cannot reach found from one frame."""
import math

import numpy as np
import pytest
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, JOINT_INDEX, LIMB_JOINTS, BodyModel, default_shape, PART_NAMES
from torchtrack.fit.render import render_silhouettes
from torchtrack.fit.tracker import TrackerConfig
from torchtrack.search import init
from torchtrack.search.posture import SEARCH_PX, inflated, search_factor
from torchtrack.synth.gait import foot_heights
from torchtrack.synth.synthesize import add_noise, mobo_rig, perturbed_shape

VIEWS = "vr03,vr05,vr07,vr13"
LIMBS = [JOINT_INDEX[j] for j in LIMB_JOINTS]


def test_inflated_body_is_thicker_by_the_margin_at_both_ends_of_every_part():
    shape = default_shape(1.7)
    fat = inflated(shape, 0.05)
    for part in ("torso", "upper_arm", "lower_arm", "hand", "thigh", "calf", "foot"):
        for axis in "ab":
            assert fat[f"{part}_{axis}"] == pytest.approx(shape[f"{part}_{axis}"] + 0.05)
        far = lambda s: s[f"{part}_a"] * s[f"{part}_m"]
        assert far(fat) == pytest.approx(far(shape) + 0.05)
    assert [fat[f"head_{k}"] - shape[f"head_{k}"] for k in "abc"] == pytest.approx([0.05] * 3)
    assert all(fat[k] == shape[k] for k in shape if k.endswith("_length"))


def test_search_level_keeps_the_person_tall_enough():
    cams = mobo_rig(VIEWS)
    centre = torch.tensor([0.0, 0.0, 0.9], dtype=torch.float64)
    f = search_factor(cams, centre, 1.7, 0.5)
    tall = cams.pixels_per_metre(centre) * 1.7
    assert tall * f >= SEARCH_PX and (f == 0.5 or tall * f / 2 < SEARCH_PX)
    assert search_factor(cams, centre, 1.7, 0.25) <= 0.25


def _frame(values: dict, heading: float, seed: int):
    """One noisy 4-view frame of a perturbed 1.7 m body in a posture, feet on the floor."""
    rng = np.random.default_rng(seed)
    body = BodyModel(perturbed_shape(rng, default_shape(1.7), lengths=0.03, girths=0.06), dtype=torch.float64)
    pose = body.rest_pose(1)
    pose[0, 0], pose[0, 1], pose[0, DOF_INDEX["rz"]] = 0.1, -0.1, heading
    for k, v in values.items():
        pose[0, DOF_INDEX[k]] = v
    pose[0, 2] = 1.0 - float(foot_heights(body, pose).min())
    cams = mobo_rig(VIEWS)
    true = render_silhouettes(body, pose, cams, list(range(len(PART_NAMES))))[0].numpy()
    masks = torch.from_numpy(np.stack([add_noise(m, 1.0, rng) for m in true])).float()
    return cams, masks, forward_kinematics(body, pose).joints[0, LIMBS]


def _error_mm(start, joints) -> float:
    got = forward_kinematics(start.model, start.pose.to(start.model.dtype)).joints[0, LIMBS].double()
    return float((got - joints).norm(dim=-1).mean()) * 1000


ARMS_RAISED = {"l_shoulder_flex": 2.7, "r_shoulder_flex": 2.7, "l_elbow_flex": 0.3, "r_elbow_flex": 0.3}
LEANING = {"ry": 0.9, "l_hip_flex": 0.8, "r_hip_flex": 0.8, "l_shoulder_flex": 0.9, "r_shoulder_flex": 0.9}


def test_arms_raised_are_found_where_the_standing_search_fails(monkeypatch):
    # the raised arms also put the silhouettes' top 0.35 m above the head: the standing search's height is wrong
    cams, masks, joints = _frame(ARMS_RAISED, -0.35, seed=11)
    assert _error_mm(init.automatic(cams, masks, TrackerConfig()), joints) < 40
    monkeypatch.setattr(init, "any_posture", lambda standing, *args: (standing, None))    # the standing search alone
    assert _error_mm(init.automatic(cams, masks, TrackerConfig()), joints) > 150


def test_trunk_leaning_far_forward_is_found():
    cams, masks, joints = _frame(LEANING, 2.97, seed=12)
    assert _error_mm(init.automatic(cams, masks, TrackerConfig()), joints) < 50


@pytest.mark.fused_only
def test_the_posture_search_also_returns_its_best_pose_facing_the_other_way():
    """``any_posture``'s second result is its best fit facing away from the standing start (a body
    facing backwards outlines much the same, and ``automatic`` tracks it against the first over
    the next frames), no better than the first."""
    from torchtrack.geometry.triangulation import triangulate_centroid
    cams, masks, _ = _frame(LEANING, 2.97, seed=12)
    standing = init.automatic(cams, masks, TrackerConfig())
    posed, backwards = init.any_posture(standing, cams, masks, TrackerConfig(), triangulate_centroid(cams, masks))
    heading = lambda found: float(found.pose[0, DOF_INDEX["rz"]])
    assert math.cos(heading(backwards) - heading(standing)) < 0 and backwards.es >= posed.es


def test_a_lost_arm_is_found_again_with_the_trunk_kept():
    from torchtrack.fit.tracker import Tracker
    from torchtrack.search.posture import replaced_limbs
    body = BodyModel(default_shape(1.7))
    cams = mobo_rig(VIEWS, dtype=torch.float32)
    true = body.rest_pose(1)
    true[0, 0], true[0, DOF_INDEX["rz"]] = 0.1, 0.4
    true[0, DOF_INDEX["l_shoulder_abd"]], true[0, DOF_INDEX["l_elbow_flex"]] = 1.3, 0.4   # the arm out to the side
    true[0, 2] = 1.0 - float(foot_heights(body, true).min())
    masks = render_silhouettes(body, true, cams, list(range(len(PART_NAMES))))[0].float()
    lost = true.clone()
    lost[0, DOF_INDEX["l_shoulder_abd"]], lost[0, DOF_INDEX["l_elbow_flex"]] = 0.0, 0.0   # tracked hanging by the torso
    tracker = Tracker(body, cams, TrackerConfig(), true[0, :3])
    wrist = JOINT_INDEX["l_wrist"]
    at = lambda p: forward_kinematics(body, p).joints[0, wrist]
    assert float((at(tracker.fit(lost, masks)[0]) - at(true)).norm()) > 0.2        # the fit alone does not find it
    found = replaced_limbs(tracker, lost, masks)
    assert float((at(found) - at(true)).norm()) < 0.05
    assert torch.allclose(found[0, :6], true[0, :6], atol=0.03)                    # the trunk stays where it was
