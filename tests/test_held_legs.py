"""The legs' DOFs a set does not track are held at rest, not at the first frame's values
(torchtrack.pipeline.legs_at_rest, applied by ``initialize``)."""
import pytest
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, JOINT_INDEX, NUM_DOFS, BodyModel
from torchtrack.fit.tracker import TrackerConfig
from torchtrack.io.sequence import Sequence
from torchtrack.pipeline import initialize, legs_at_rest
from torchtrack.synth.synthesize import synthesize


def _start() -> torch.Tensor:
    """A first frame with the left leg rotated and abducted (a swing leg's moment)."""
    pose = torch.zeros(1, NUM_DOFS)
    pose[0, DOF_INDEX["tz"]] = 0.9
    for name, value in (("l_hip_rot", -0.3), ("l_hip_abd", 0.1), ("l_ankle_flex", 0.2), ("r_hip_rot", 0.2)):
        pose[0, DOF_INDEX[name]] = value
    return pose


def _ankle_off_the_hip(model: BodyModel, pose: torch.Tensor) -> float:
    """Sideways distance (m) of the left ankle from the left hip once that leg is flexed at hip
    and knee as a walker's is (the ``walk`` set's DOFs only)."""
    bent = pose.clone()
    bent[0, DOF_INDEX["l_hip_flex"]], bent[0, DOF_INDEX["l_knee_flex"]] = 0.5, 1.2
    joints = forward_kinematics(model, bent).joints[0]
    return float((joints[JOINT_INDEX["l_ankle"], 1] - joints[JOINT_INDEX["l_hip"], 1]).abs())


def test_the_walk_set_bends_its_legs_in_their_sagittal_planes():
    """Held at the first frame's rotation, every later knee bend of the 7-DOF ``walk`` set swings
    the ankle sideways (what views from the front see and the set cannot correct); held at rest,
    hip flexion and knee flexion keep the ankle in line with the hip."""
    model, pose = BodyModel(), _start()
    assert _ankle_off_the_hip(model, pose) > 0.04
    rest = legs_at_rest(pose, "walk")
    assert _ankle_off_the_hip(model, rest) < 1e-4
    for name in ("l_hip_rot", "l_hip_abd", "l_ankle_flex", "r_hip_rot"):
        assert float(rest[0, DOF_INDEX[name]]) == 0.0
    assert torch.equal(rest[0, :DOF_INDEX["rz"] + 1], pose[0, :DOF_INDEX["rz"] + 1])   # the root kept


def test_sets_that_track_every_leg_dof_keep_the_start():
    """``body`` and ``legs`` track hip rotation, abduction and the ankles: nothing is held, the
    start is returned as it is (the default tracks are those of before)."""
    pose = _start()
    assert legs_at_rest(pose, "body") is pose and legs_at_rest(pose, "legs") is pose
    assert float(legs_at_rest(pose, "gait_feet")[0, DOF_INDEX["l_ankle_flex"]]) == pytest.approx(0.2)   # tracked
    assert float(legs_at_rest(pose, "gait_feet")[0, DOF_INDEX["l_hip_rot"]]) == 0.0       # not tracked


def test_a_ground_truth_start_of_the_walk_set_holds_its_legs_at_rest(tmp_path):
    """``initialize`` applies it: the paper's protocol (``--init groundtruth``) with ``--dof walk``
    starts with the first frame's tracked DOFs and the rest of the legs at rest; the whole body
    keeps every DOF of the first frame."""
    seq = Sequence.open(synthesize(tmp_path / "w", frames=2, views=["vr03", "vr13"], noise=0.0, seed=5))
    first = seq.masks(0, ["vr03", "vr13"])
    walk = initialize(seq, ["vr03", "vr13"], TrackerConfig(dof="walk"), "groundtruth", range(2), first).pose
    body = initialize(seq, ["vr03", "vr13"], TrackerConfig(dof="body"), "groundtruth", range(2), first).pose
    legs = [DOF_INDEX[f"{s}_{d}"] for s in "lr" for d in ("hip_abd", "hip_rot", "ankle_flex")]
    assert bool((body[0, legs] != 0).any())                              # the frame's own leg rotations
    assert bool((walk[0, legs] == 0).all())
    kept = [i for i in range(29) if i not in legs]
    assert torch.equal(walk[0, kept], body[0, kept])
