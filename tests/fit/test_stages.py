"""The staged fit of the whole body (``--dof body``, ``torchtrack.fit.stages``) on model-rendered
masks: the arms' and feet's DOFs recover a perturbation, and the arm stage leaves the legs
where the trunk stage alone puts them."""
import math

import pytest
import torch

from torchtrack.body.model import DOF_INDEX, PART_NAMES, BodyModel, DofSet
from torchtrack.fit.render import render_silhouettes
from torchtrack.fit.tracker import Tracker, TrackerConfig

ARMS = ("l_shoulder_flex", "r_shoulder_flex", "l_shoulder_abd", "r_shoulder_abd", "l_elbow_flex", "r_elbow_flex")
LEGS = ("l_hip_flex", "r_hip_flex", "l_knee_flex", "r_knee_flex", "l_hip_abd", "r_hip_abd")


@pytest.fixture(scope="module")
def scene(make_cameras):
    """A default body mid-stride, arms swinging and bent, seen by four cameras (side, front
    oblique, front, rear oblique); its silhouettes rendered with all 15 parts."""
    cams = make_cameras(azimuths_deg=(-90.0, -45.0, 0.0, -135.0), distance=5.0, focal=1000.0, size=(486, 640),
                        dist=(-0.12, 0.05, 0.0, 0.0, 0.0), dtype=torch.float32)
    model = BodyModel(dtype=torch.float64)
    truth = model.rest_pose(1)
    for name, value in (("l_hip_flex", 0.35), ("r_hip_flex", -0.2), ("l_knee_flex", 0.3), ("r_knee_flex", 0.6),
                        ("l_hip_abd", 0.05), ("l_shoulder_flex", -0.35), ("r_shoulder_flex", 0.4),
                        ("l_shoulder_abd", 0.12), ("r_shoulder_abd", 0.15), ("l_elbow_flex", 0.3),
                        ("r_elbow_flex", 0.7), ("l_ankle_flex", 0.15), ("r_ankle_flex", -0.2)):
        truth[0, DOF_INDEX[name]] = value
    masks = render_silhouettes(model, truth, cams.to(dtype=torch.float64), list(range(len(PART_NAMES))))[0]
    return cams, truth.float(), masks


def _staged(scene) -> Tracker:
    cams, truth, _ = scene
    tracker = Tracker(BodyModel(dtype=torch.float32), cams, TrackerConfig(dof="body"), truth[0, :3])
    assert len(tracker.blocks) == 2
    return tracker


def _degrees(pose, truth, names):
    return [abs(math.degrees(float((pose - truth)[0, DOF_INDEX[n]]))) for n in names]


def test_arm_and_ankle_dofs_recover_a_perturbation(scene):
    _, truth, masks = scene
    start = truth.clone()
    for name, deg in (("l_shoulder_flex", 12), ("r_shoulder_flex", -10), ("l_shoulder_abd", 8),
                      ("r_elbow_flex", -15), ("l_elbow_flex", 12), ("r_ankle_flex", 10)):
        start[0, DOF_INDEX[name]] += math.radians(deg)
    fitted, _ = _staged(scene).fit(start, masks)
    assert max(_degrees(fitted, truth, ARMS + ("r_ankle_flex",))) < 3.0
    assert max(_degrees(fitted, truth, LEGS)) < 1.5
    assert float((fitted - truth)[0, :3].norm()) < 0.01
    assert max(_degrees(start, truth, ARMS)) > 14                       # the start was really off


def test_arm_stage_leaves_the_legs_unchanged(scene):
    """Arms already right, legs perturbed: the arm stage alone changes no trunk or leg DOF
    and keeps the arms; with the trunk stage before it the legs are recovered."""
    _, truth, masks = scene
    start = truth.clone()
    for name, deg in (("r_knee_flex", 8), ("l_hip_flex", -6)):
        start[0, DOF_INDEX[name]] += math.radians(deg)
    staged = _staged(scene)
    fitted, _ = staged.fit(start, masks)
    assert max(_degrees(fitted, truth, LEGS)) < 1.0
    assert max(_degrees(fitted, truth, ARMS)) < 1.0
    assert max(_degrees(start, truth, LEGS)) > 7
    trunk, ends = staged.blocks
    staged.restrict_stages([1])                                         # the arm stage alone
    arms_only, _ = staged.fit(start, masks)
    kept = [i for i in range(start.shape[1]) if i not in set(staged.dofs[ends[0]].tolist())]
    assert torch.equal(arms_only[0, kept], start[0, kept])
    assert max(_degrees(arms_only, truth, ARMS)) < 1.0


def test_body_stages_split_its_dofs_and_cover_every_part():
    body = DofSet.named("body")
    trunk, ends = body.stages
    assert sorted(trunk.dofs + ends.dofs) == sorted(body.dofs) and not set(trunk.dofs) & set(ends.dofs)
    assert set(trunk.parts) | set(ends.parts) == set(PART_NAMES) == set(body.parts)
    root = {"tx", "ty", "tz", "rz", "ry", "rx"}
    assert not [d for d in ends.dofs if d in root or "hip" in d or "knee" in d]
    assert {"rz", "ry", "rx", "l_hip_rot", "r_knee_flex"} <= set(trunk.dofs)
    assert {"l_shoulder_rot", "r_elbow_flex", "l_ankle_flex", "neck_flex"} <= set(ends.dofs)


@pytest.mark.parametrize("residual", ["line", "point"])
def test_stage_rows_are_the_rows_of_each_stages_parts(scene, residual):
    """``stage_rows``: each stage's indices pick exactly the residual rows (V views, twice for
    the two-row form, each a run over the level's samples) whose sample lies on its parts."""
    cams, truth, masks = scene
    tracker = Tracker(BodyModel(dtype=torch.float32), cams, TrackerConfig(dof="body", residual=residual), truth[0, :3])
    level = tracker.levels[-1]
    lin = tracker.linearize(truth, masks, level)
    part = level.samples.part.repeat(lin.rows.shape[1] // len(level.samples.part))       # (M,) per row
    assert lin.rows.shape[1] == len(level.samples.part) * len(cams) * (2 if residual == "point" else 1)
    for stage, index in zip(DofSet.named("body").stages, level.stage_rows):
        wanted = torch.isin(part, torch.tensor(stage.part_indices)).nonzero()[:, 0]
        assert torch.equal(index, wanted)
