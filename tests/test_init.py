"""Initialization: the paper's ground-truth protocol and automatic hypothesis testing."""
import pytest
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import JOINT_INDEX
from torchtrack.data.sequence import Sequence
from torchtrack.data.synth import synthesize
from torchtrack.init import automatic, from_groundtruth, triangulate_centroid
from torchtrack.pipeline import track_sequence
from torchtrack.tracker import TrackerConfig

VIEWS = ["vr03", "vr05", "vr07", "vr13"]


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return Sequence.open(synthesize(tmp_path_factory.mktemp("walk"), frames=3, views=VIEWS, noise=1.0, seed=5))


def test_triangulated_centroid_is_near_the_pelvis(seq):
    c = triangulate_centroid(seq.cameras, seq.masks(0))
    pelvis = seq.groundtruth[0, JOINT_INDEX["pelvis"]].double()
    assert float((c[:2] - pelvis[:2]).norm()) < 0.1 and abs(float(c[2] - pelvis[2])) < 0.25


def test_groundtruth_init_reproduces_the_joints(seq):
    start = from_groundtruth(seq.groundtruth[0])
    joints = forward_kinematics(start.model, start.pose).joints[0]
    limb = [JOINT_INDEX[n] for n in ("l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle")]
    assert float((joints[limb] - seq.groundtruth[0, limb]).norm(dim=-1).max()) < 0.01


def test_automatic_init_finds_the_legs_without_ground_truth(seq):
    start = automatic(seq.cameras, seq.masks(0), TrackerConfig())
    joints = forward_kinematics(start.model, start.pose).joints[0]
    truth = seq.groundtruth[0]
    for side in ("l", "r"):
        for j in ("knee", "ankle"):
            i = JOINT_INDEX[f"{side}_{j}"]
            assert float((joints[i] - truth[i]).norm()) < 0.06, f"{side}_{j}"
    assert 1.5 <= start.model.shape["height"] <= 1.95
    assert start.es < 0.45


def test_multi_hypothesis_tracking_runs_and_keeps_one_pose_per_frame(seq):
    track = track_sequence(seq, VIEWS[:2], TrackerConfig(hypotheses=3), init="groundtruth")
    assert track.poses.shape == (3, 29) and torch.isfinite(track.poses).all()
    err = (track.joints[:, JOINT_INDEX["l_ankle"]] - seq.groundtruth[:, JOINT_INDEX["l_ankle"]].double()).norm(dim=-1)
    assert float(err.max()) < 0.05
