"""The fit on silhouettes that our renderer did not make: dev_walk1 of ../shared (another body
shape, another renderer, segmentation artefacts). A bug shared by our renderer and
the tracker cancels on self-rendered masks; here it cannot. Skips when ../shared is absent."""
import math

import pytest

from torchtrack.body.fit import pose_from_joints
from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, JOINT_INDEX
from torchtrack.fit.tracker import Tracker, TrackerConfig
from torchtrack.search.init import from_groundtruth

_LEG_JOINTS = [JOINT_INDEX[n] for n in ("l_knee", "r_knee", "l_ankle", "r_ankle")]


@pytest.mark.parametrize("dof", ["gait_rot", "body"])
@pytest.mark.parametrize("frame", [0, 30, 60, 90])
def test_fit_recovers_a_perturbed_pose_on_independent_masks(dev_seq, frame, dof):
    views = dev_seq.default_views()
    model = from_groundtruth(dev_seq.groundtruth[0]).model                 # the paper's protocol
    truth_joints = dev_seq.groundtruth[frame].float()
    near_truth = pose_from_joints(model, truth_joints[None])
    start = near_truth.clone()
    start[0, DOF_INDEX["r_knee_flex"]] += math.radians(10)
    start[0, DOF_INDEX["l_hip_flex"]] -= math.radians(8)
    start[0, DOF_INDEX["tx"]] += 0.05
    start[0, DOF_INDEX["ty"]] -= 0.03
    masks = dev_seq.masks(frame, views)
    tracker = Tracker(model, dev_seq.cameras.select(views), TrackerConfig(dof=dof), near_truth[0, :3])
    fitted, _ = tracker.fit(start, masks)
    reference, _ = tracker.fit(near_truth, masks)

    def leg_error_mm(pose):                                                 # (4,) knees and ankles
        j = forward_kinematics(model, pose).joints[0, _LEG_JOINTS]
        return (j - truth_joints[_LEG_JOINTS]).norm(dim=-1) * 1000

    assert float(leg_error_mm(start).min()) > 25                           # really off: measured >= 29 mm
    err = leg_error_mm(fitted)
    # measured (frames 0/30/60/90): at most 12 mm, mean at most 10 mm (body: 15 and 13) -- the
    # body is not the renderer's, so the fit's optimum is not the ground truth exactly
    assert float(err.max()) < 25 and float(err.mean()) < 15, err.tolist()
    if dof == "body":   # with arms, head and feet free the optimum is flatter: the check below
        return          # measured up to 8 mm at the knees and 13 cm at a toe (frame 90's ankle flexion)
    # from 10 deg / 6 cm off it lands where a start at the ground truth lands (measured <= 1 mm)
    moved = (forward_kinematics(model, fitted).joints - forward_kinematics(model, reference).joints).norm(dim=-1)
    assert float(moved.max()) < 0.003
