"""Frame health and recovery after loss (torchtrack.search.recovery) in the tracking loop."""
import json

import cv2
import numpy as np
import pytest
import torch

from torchtrack.body.fit import pose_from_joints, shape_from_joints
from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, BodyModel, PART_NAMES
from torchtrack.fit.render import render_silhouettes
from torchtrack.fit.tracker import TrackerConfig
from torchtrack.io.sequence import Sequence
from torchtrack.metrics import ankle_errors
from torchtrack.pipeline import track_sequence
from torchtrack.search.recovery import JUMP, JUMP_POINTS, HealthMonitor, is_blank
from torchtrack.synth.synthesize import synthesize

VIEWS = ["vr03", "vr05", "vr13"]


def test_health_judges_jumps_against_the_recent_healthy_median():
    monitor = HealthMonitor()
    for es in (0.30, 0.32, 0.31):
        h = monitor.judge(es)
        assert h.healthy
        monitor.accept(h)
    assert monitor.judge(0.31 * (JUMP - 0.05)).healthy
    bad = monitor.judge(0.31 * (JUMP + 0.05))
    assert not bad.healthy and bad.ratio > JUMP
    monitor.accept(bad)                       # an unhealthy frame does not move the reference
    assert monitor.recent == [0.30, 0.32, 0.31]


def test_health_of_a_well_explained_body_judges_points_above_the_median():
    """Where the model explains most of the silhouette (E_S ~22 %), a ratio above ``JUMP`` that
    is within ``JUMP_POINTS`` is a pose's variation, not a loss."""
    monitor = HealthMonitor(recent=[0.21, 0.22, 0.23])
    wide = monitor.judge(0.22 + JUMP_POINTS - 0.005)
    assert wide.healthy and wide.ratio > JUMP
    assert not monitor.judge(0.22 + JUMP_POINTS + 0.005).healthy


def test_blank_frames():
    masks = torch.zeros(3, 40, 50)
    assert is_blank(masks)
    masks[0, 10:30, 10:30] = 1
    assert is_blank(masks)                    # one view alone does not make a subject
    masks[1, 10:30, 10:30] = 1
    assert not is_blank(masks)


@pytest.fixture(scope="module")
def gap(tmp_path_factory):
    """A walk whose frames 8-27 are blank in every view (the subject left, or the cameras), and
    which comes back 0.4 m to its left: frames 28-44 are the model re-rendered from the
    ground truth moved by 0.4 m along y, further than the tracker's search reaches."""
    path = synthesize(tmp_path_factory.mktemp("gap"), frames=45, views=VIEWS, noise=0.5, seed=2)
    seq = Sequence.open(path)
    model = BodyModel(shape_from_joints(seq.groundtruth), dtype=torch.float64)
    back = pose_from_joints(model, seq.groundtruth[28:].double())
    back[:, DOF_INDEX["ty"]] += 0.4
    sil = render_silhouettes(model, back, seq.cameras.select(VIEWS).to(dtype=torch.float64),
                             list(range(len(PART_NAMES))))
    for i, v in enumerate(VIEWS):
        folder = path / "masks" / v
        blank = np.zeros_like(cv2.imread(str(folder / "000000.png"), cv2.IMREAD_GRAYSCALE))
        for f in range(8, 28):
            cv2.imwrite(str(folder / f"{f:06d}.png"), blank)
        for k, f in enumerate(range(28, 45)):
            cv2.imwrite(str(folder / f"{f:06d}.png"), sil[k, i].numpy() * 255)
    gt = json.loads((path / "groundtruth.json").read_text())
    gt["joints3d"] = gt["joints3d"][:28] + forward_kinematics(model, back).joints.tolist()
    (path / "groundtruth.json").write_text(json.dumps(gt))
    return Sequence.open(path)


def test_the_subject_is_found_again_after_20_blank_frames(gap):
    track = track_sequence(gap, VIEWS, TrackerConfig(), init="groundtruth")
    assert set(range(8, 28)) <= set(track.lost)
    err = ankle_errors(gap.cameras.select(VIEWS).to(dtype=torch.float64), track.joints, gap.groundtruth.double())
    per_frame = err.nanmean(dim=(1, 2))
    assert float(per_frame[:8].max()) < 5
    assert float(per_frame[38:].max()) < 5, per_frame[28:].tolist()   # within 10 frames of reappearing
    assert not set(range(38, 45)) & set(track.lost)


def test_recovery_hypotheses_are_scored_as_each_pose_alone(gap):
    """The recovery's leg grids, scored a leg at a time, score what each pose scores alone
    (``CoarseScorer``), all within the joint limits; here the centroid moved (frame 30, the pose
    0.4 m away), so the standing grid is among them."""
    from torchtrack.fit.tracker import Tracker
    from torchtrack.search.recovery import recovery_hypotheses
    from torchtrack.search.scoring import CoarseScorer
    model = BodyModel(shape_from_joints(gap.groundtruth[0]))
    pose = pose_from_joints(model, gap.groundtruth[:1])
    pose[0, DOF_INDEX["l_knee_flex"]] = -0.2                    # outside its limit: clamped in every hypothesis
    cams = gap.cameras.select(VIEWS)
    tracker = Tracker(model, cams, TrackerConfig(dof="body"), pose[0, :3])
    masks = gap.masks(30, VIEWS)
    hyps, scores = recovery_hypotheses(tracker, pose, pose, masks)
    assert len(hyps) > 2 + 2 * 24                               # the standing grid is in
    assert torch.equal(hyps, model.clamp_to_limits(hyps))
    alone = CoarseScorer(cams, masks, tracker.config, model.dtype, model.device)(model, hyps)
    assert torch.equal(scores, alone)


def test_a_body_turned_away_is_placed_again_facing_the_right_way(tmp_path):
    """Two views, a walker's pose turned by 1.7 rad about the vertical (beyond the posture
    search's turns around one heading and its opposite): ``replaced`` places the whole body
    again, its heading back within 0.1 rad of the truth and its E_S under 6 %, far lower than the
    turned pose's (the posture search facing the turned way alone: 0.21 rad off, 8.4 %)."""
    from torchtrack.fit.tracker import Tracker
    from torchtrack.search.recovery import replaced
    views = ["vr03", "vr13"]
    seq = Sequence.open(synthesize(tmp_path / "s", frames=1, views=views, noise=0.0, seed=3))
    model = BodyModel(shape_from_joints(seq.groundtruth[0]))
    truth = pose_from_joints(model, seq.groundtruth[:1])
    turned = truth.clone()
    turned[0, DOF_INDEX["rz"]] += 1.7
    cams, masks = seq.cameras.select(views), seq.masks(0, views)
    tracker = Tracker(model, cams, TrackerConfig(dof="body"), truth[0, :3])
    found = replaced(tracker, turned, masks)
    rz = DOF_INDEX["rz"]
    off = float(torch.remainder(found[0, rz] - truth[0, rz] + torch.pi, 2 * torch.pi) - torch.pi)
    assert abs(off) < 0.1 and float(tracker.score(found, masks)[0]) < 0.06
    assert float(tracker.score(tracker.fit(turned, masks)[0], masks)[0]) > 0.3
